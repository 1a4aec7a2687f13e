"""Scene geometry on python-fcl: obstacles, component capsules, nearest points.

A :class:`Scene` is a list of convex obstacles (box, sphere, cylinder, capsule or
convex mesh) posed in the arm's base frame, read from a JSON or TOML file. A
:class:`CollisionWorld` puts them in FCL's broad phase and answers, per tick,
which (component, obstacle) pairs are within reach, with nearest points and
signed distances (MODEL.md section 3). All lengths are metres, all points and
directions are in the base frame.

Scene file format (JSON; TOML has the same keys)::

    {
      "name": "demo",
      "description": "optional free text",
      "sigma_default_m": 0.03,
      "obstacles": [
        {"name": "block", "shape": {"type": "box", "size": [0.1, 0.1, 0.2]},
         "position": [0.2, 0.0, 0.1], "rpy_deg": [0, 0, 30], "sigma_m": 0.02},
        {"name": "ball", "shape": {"type": "sphere", "radius": 0.04},
         "position": [0.1, 0.2, 0.05]},
        {"name": "post", "shape": {"type": "cylinder", "radius": 0.02, "length": 0.3},
         "position": [0.0, -0.2, 0.15], "quat_wxyz": [1, 0, 0, 0]},
        {"name": "bar", "shape": {"type": "capsule", "radius": 0.01, "length": 0.2},
         "position": [0.2, 0.2, 0.2]},
        {"name": "rock", "shape": {"type": "mesh", "path": "meshes/rock.stl",
         "scale": 0.001, "convex_hull": true}, "position": [0.25, -0.1, 0.0]}
      ],
      "task": {"centerline": [[...], ...], "areas": {"A": [x, y, z]}, "workspace": {...}}
    }

Cylinders and capsules are centred on their pose with their length along local
z. ``rpy_deg`` is roll about x, pitch about y, yaw about z, applied in that
order about the fixed base axes (``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, the
URDF convention). Mesh paths are relative to the scene file.
"""

from __future__ import annotations

import copy
import json
import math
import struct
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, TypeAlias

import fcl
import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray

from core.jit import compile_kernel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# Below this |signed distance| counts as contact: FCL's GJK/EPA results are good to
# ~1e-7 m, so a separation this short carries no reliable direction and the
# normal comes from the capsule's own geometry instead (see contact_normal).
CONTACT_EPS_M = 1e-6

_ROTATION_TOL = 1e-6
_QUAT_NORM_TOL = 1e-3


class SceneError(ValueError):
    """A scene (file or dict) is invalid; the message starts with the field path."""

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}" if path else reason)


# --------------------------------------------------------------------------- shapes


@dataclass(frozen=True)
class Box:
    """Axis-aligned (in its local frame) box centred on its pose.

    Attributes:
        size_m: (x, y, z) full edge lengths, metres, > 0.
    """

    size_m: tuple[float, float, float]


@dataclass(frozen=True)
class Sphere:
    """Sphere centred on its pose. Attributes: ``radius_m`` (metres, > 0)."""

    radius_m: float


@dataclass(frozen=True)
class Cylinder:
    """Cylinder centred on its pose, axis along local z.

    Attributes:
        radius_m: metres, > 0.
        length_m: full length along local z, metres, > 0.
    """

    radius_m: float
    length_m: float


@dataclass(frozen=True)
class Capsule:
    """Capsule centred on its pose, axis along local z.

    Attributes:
        radius_m: metres, > 0.
        length_m: distance between the two cap centres, metres, >= 0.
    """

    radius_m: float
    length_m: float


@dataclass(frozen=True, eq=False)
class MeshShape:
    """A convex triangle mesh, in its local frame, already scaled.

    Attributes:
        path: the file path as written in the scene (relative to the scene file).
        scale: (3,) per-axis scale applied to the file's vertices.
        convex_hull: whether the file asked for the convex hull of a non-convex mesh.
        vertices_m: (V, 3) vertices in the local frame, metres.
        faces: (F, 3) vertex indices, counter-clockwise seen from outside.
    """

    path: str
    scale: tuple[float, float, float]
    convex_hull: bool
    vertices_m: FloatArray = field(repr=False)
    faces: IntArray = field(repr=False)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MeshShape):
            return NotImplemented
        return (
            self.path == other.path
            and self.scale == other.scale
            and self.convex_hull == other.convex_hull
            and np.array_equal(self.vertices_m, other.vertices_m)
            and np.array_equal(self.faces, other.faces)
        )

    __hash__ = None  # type: ignore[assignment]

    @staticmethod
    def from_file(
        file_path: str | Path,
        scale: float | Sequence[float] = 1.0,
        convex_hull: bool = False,
        source: str | None = None,
        field_path: str = "path",
    ) -> MeshShape:
        """Load an STL/OBJ/PLY file with trimesh as a convex shape.

        Args:
            file_path: the file to read.
            scale: one factor or (3,) per-axis factors, > 0.
            convex_hull: take the hull of a non-convex mesh instead of refusing it.
            source: the path to record (as written in the scene); default ``file_path``.
            field_path: the field path used in error messages.

        Raises:
            SceneError: unreadable, empty, non-finite or (without ``convex_hull``)
                non-convex mesh.
        """
        p = Path(file_path)
        if not p.is_file():
            raise SceneError(field_path, f"mesh file not found: {p}")
        try:
            loaded = trimesh.load(str(p), force="mesh", process=True)
        except Exception as exc:  # trimesh raises many types for bad files
            raise SceneError(field_path, f"cannot read mesh file {p}: {exc}") from exc
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
            raise SceneError(field_path, f"mesh file {p} holds no triangles")
        scale3 = _scale3(scale, field_path.rsplit(".", 1)[0] + ".scale")
        mesh = trimesh.Trimesh(
            vertices=np.asarray(loaded.vertices, dtype=np.float64) * np.asarray(scale3),
            faces=np.asarray(loaded.faces, dtype=np.int64),
            process=True,
        )
        if not np.all(np.isfinite(mesh.vertices)):
            raise SceneError(field_path, f"mesh file {p} has non-finite vertices")
        if not mesh.is_convex:
            if not convex_hull:
                raise SceneError(
                    field_path,
                    f"mesh {p} is not convex; split it into convex parts (one obstacle "
                    'each) or set "convex_hull": true to use its convex hull',
                )
            mesh = mesh.convex_hull
        return MeshShape(
            path=str(file_path) if source is None else source,
            scale=scale3,
            convex_hull=convex_hull,
            vertices_m=_frozen(np.asarray(mesh.vertices, dtype=np.float64)),
            faces=_frozen(np.asarray(mesh.faces, dtype=np.int64)),
        )


Shape: TypeAlias = Box | Sphere | Cylinder | Capsule | MeshShape
RotationSpec: TypeAlias = tuple[Literal["rpy_deg", "quat_wxyz"], tuple[float, ...]]


# --------------------------------------------------------------------------- rotations


def rpy_to_matrix(rpy_rad: ArrayLike) -> FloatArray:
    """Rotation matrix (3, 3) from roll, pitch, yaw (radians), ``Rz @ Ry @ Rx``."""
    roll, pitch, yaw = (float(a) for a in np.asarray(rpy_rad, dtype=np.float64))
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=np.float64,
    )


def quat_wxyz_to_matrix(quat_wxyz: ArrayLike) -> FloatArray:
    """Rotation matrix (3, 3) from a quaternion (w, x, y, z); normalised first."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ],
        dtype=np.float64,
    )


def matrix_to_quat_wxyz(rotation: ArrayLike) -> FloatArray:
    """Quaternion (4,) (w, x, y, z), w >= 0, from a rotation matrix (3, 3)."""
    R = np.asarray(rotation, dtype=np.float64)
    # Shepperd's method: branch on the largest of the four squared components
    # so the division is always by a well-conditioned number.
    tr = float(np.trace(R))
    diag = np.diag(R)
    i = int(np.argmax(diag))
    if tr >= diag[i]:
        w = 0.5 * math.sqrt(1.0 + tr)
        q = [
            w,
            (R[2, 1] - R[1, 2]) / (4 * w),
            (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w),
        ]
    else:
        j, k = (i + 1) % 3, (i + 2) % 3
        v = 0.5 * math.sqrt(max(0.0, 1.0 + R[i, i] - R[j, j] - R[k, k]))
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[k, j] - R[j, k]) / (4 * v)
        q[1 + i] = v
        q[1 + j] = (R[j, i] + R[i, j]) / (4 * v)
        q[1 + k] = (R[k, i] + R[i, k]) / (4 * v)
    out = np.asarray(q, dtype=np.float64)
    out /= np.linalg.norm(out)
    return out if out[0] >= 0 else -out


def segment_rotation(axis: ArrayLike) -> FloatArray:
    """A rotation (3, 3) whose third column (local z) is the unit vector ``axis``.

    The rotation about the axis is arbitrary (capsules are symmetric); a zero
    axis gives the identity.
    """
    ux, uy, uz = (float(v) for v in np.asarray(axis, dtype=np.float64).reshape(3))
    xx, xy, xz, yx, yy, yz, ux, uy, uz = _segment_frame(ux, uy, uz)
    return np.array([[xx, yx, ux], [xy, yy, uy], [xz, yz, uz]], dtype=np.float64)


def _segment_frame_py(
    ux: float, uy: float, uz: float
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """The columns x, y, z (9 floats) of :func:`segment_rotation` for the axis (ux, uy, uz)."""
    # Scalar maths: this runs per component per query, where numpy's per-call
    # overhead on 3-vectors (cross, norm) costs more than the arithmetic. Compiled
    # below (bit-identical: no fastmath), so the query kernel can call it.
    n = math.sqrt(ux * ux + uy * uy + uz * uz)
    if n < 1e-12:
        return (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    ux, uy, uz = ux / n, uy / n, uz / n
    # x: the base axis least aligned with u, made orthogonal to it (well conditioned).
    if abs(ux) < 0.9:
        xx, xy, xz = 1.0 - ux * ux, -ux * uy, -ux * uz
    else:
        xx, xy, xz = -uy * ux, 1.0 - uy * uy, -uy * uz
    m = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / m, xy / m, xz / m
    yx, yy, yz = uy * xz - uz * xy, uz * xx - ux * xz, ux * xy - uy * xx
    return (xx, xy, xz, yx, yy, yz, ux, uy, uz)


_segment_frame = compile_kernel(_segment_frame_py)


def segment_quat_wxyz(ux: float, uy: float, uz: float) -> tuple[float, float, float, float]:
    """:func:`segment_rotation` of the axis (ux, uy, uz) as a unit quaternion (w, x, y, z).

    The same rotation (same twist about the axis), so FCL sees the very capsule the
    matrix would pose; a quaternion because python-fcl sets one ~10x faster than a
    matrix or a new ``fcl.Transform``.
    """
    xx, xy, xz, yx, yy, yz, zx, zy, zz = _segment_frame(ux, uy, uz)
    # Shepperd's method on R = [[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]] (columns x, y, z).
    tr = xx + yy + zz
    if tr >= xx and tr >= yy and tr >= zz:
        w = 0.5 * math.sqrt(1.0 + tr)
        f = 0.25 / w
        q = (w, (yz - zy) * f, (zx - xz) * f, (xy - yx) * f)
    elif xx >= yy and xx >= zz:
        x = 0.5 * math.sqrt(max(0.0, 1.0 + xx - yy - zz))
        f = 0.25 / x
        q = ((yz - zy) * f, x, (yx + xy) * f, (zx + xz) * f)
    elif yy >= zz:
        y = 0.5 * math.sqrt(max(0.0, 1.0 + yy - xx - zz))
        f = 0.25 / y
        q = ((zx - xz) * f, (yx + xy) * f, y, (zy + yz) * f)
    else:
        z = 0.5 * math.sqrt(max(0.0, 1.0 + zz - xx - yy))
        f = 0.25 / z
        q = ((xy - yx) * f, (zx + xz) * f, (zy + yz) * f, z)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


# --------------------------------------------------------------------------- obstacles


@dataclass(frozen=True, eq=False)
class Obstacle:
    """One convex obstacle posed in the base frame.

    Attributes:
        name: unique within the scene.
        shape: the obstacle's shape in its local frame.
        position_m: (3,) origin of the local frame in the base frame, metres.
        rotation: (3, 3) rotation to the base frame from the local frame.
        sigma_m: spread of the obstacle's static force field, metres, > 0.
        rotation_spec: how the rotation was written (``("rpy_deg", (r, p, y))`` or
            ``("quat_wxyz", (w, x, y, z))``), kept so ``to_dict`` writes it back
            unchanged; ``None`` writes a quaternion if the rotation is not identity.
    """

    name: str
    shape: Shape
    position_m: FloatArray
    rotation: FloatArray
    sigma_m: float
    rotation_spec: RotationSpec | None = None

    def __post_init__(self) -> None:
        p = np.array(self.position_m, dtype=np.float64)
        R = np.array(self.rotation, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise SceneError("position_m", f"must be 3 finite numbers, got {self.position_m!r}")
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise SceneError("rotation", "must be a finite (3, 3) matrix")
        if not np.allclose(R.T @ R, np.eye(3), atol=_ROTATION_TOL) or np.linalg.det(R) < 0:
            raise SceneError("rotation", "must be a proper rotation (orthonormal, det +1)")
        if not (isinstance(self.sigma_m, int | float) and math.isfinite(self.sigma_m)):
            raise SceneError("sigma_m", "must be a finite number")
        if self.sigma_m <= 0:
            raise SceneError("sigma_m", f"must be > 0, got {self.sigma_m}")
        object.__setattr__(self, "position_m", _frozen(p))
        object.__setattr__(self, "rotation", _frozen(R))
        object.__setattr__(self, "sigma_m", float(self.sigma_m))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Obstacle):
            return NotImplemented
        return (
            self.name == other.name
            and self.shape == other.shape
            and np.array_equal(self.position_m, other.position_m)
            and np.array_equal(self.rotation, other.rotation)
            and self.sigma_m == other.sigma_m
        )

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self) -> dict[str, Any]:
        """The obstacle as a scene-file entry (see the module docstring)."""
        d: dict[str, Any] = {
            "name": self.name,
            "shape": _shape_to_dict(self.shape),
            "position": [float(v) for v in self.position_m],
        }
        if self.rotation_spec is not None:
            d[self.rotation_spec[0]] = list(self.rotation_spec[1])
        elif not np.array_equal(self.rotation, np.eye(3)):
            d["quat_wxyz"] = [float(v) for v in matrix_to_quat_wxyz(self.rotation)]
        d["sigma_m"] = self.sigma_m
        return d


# --------------------------------------------------------------------------- scene

_SCENE_KEYS = {"name", "description", "sigma_default_m", "obstacles", "task"}
_OBSTACLE_KEYS = {"name", "shape", "position", "rpy_deg", "quat_wxyz", "sigma_m"}
_SHAPE_KEYS: dict[str, set[str]] = {
    "box": {"type", "size"},
    "sphere": {"type", "radius"},
    "cylinder": {"type", "radius", "length"},
    "capsule": {"type", "radius", "length"},
    "mesh": {"type", "path", "scale", "convex_hull"},
}


@dataclass(frozen=True)
class Scene:
    """Obstacles in the base frame, plus optional task data for experiments.

    Attributes:
        name: the scene's name.
        obstacles: the obstacles, in file order (their index is the obstacle index
            in :class:`Proximity`).
        sigma_default_m: spread given to obstacles without their own, metres, > 0.
        task: optional free-form data; known keys are checked: ``centerline``
            (N >= 2 points [x, y, z], metres), ``areas`` (name -> [x, y, z]) and
            ``workspace`` (name -> number or list of numbers). Treat as read-only.
        description: optional free text.
    """

    name: str
    obstacles: tuple[Obstacle, ...]
    sigma_default_m: float
    task: dict[str, Any] | None = None
    description: str = ""

    @property
    def sigma_obstacle_m(self) -> FloatArray:
        """(K,) the obstacles' spreads, metres, in obstacle order."""
        return np.array([o.sigma_m for o in self.obstacles], dtype=np.float64)

    @property
    def names(self) -> tuple[str, ...]:
        """(K,) the obstacles' names, in obstacle order."""
        return tuple(o.name for o in self.obstacles)

    @staticmethod
    def from_dict(d: Mapping[str, Any], base_dir: str | Path | None = None) -> Scene:
        """Build and validate a scene from a parsed scene file.

        Args:
            d: the parsed file (see the module docstring).
            base_dir: directory that relative mesh paths are resolved against;
                ``None`` means the current directory.

        Raises:
            SceneError: naming the offending field, e.g.
                ``obstacles[2].shape.size: must be 3 positive numbers``.
        """
        if not isinstance(d, Mapping):
            raise SceneError("", f"a scene must be a mapping, got {type(d).__name__}")
        _check_keys(d, _SCENE_KEYS, "")
        name = _req_str(d, "name", "")
        description = d.get("description", "")
        if not isinstance(description, str):
            raise SceneError("description", "must be a string")
        sigma_default = _positive(d.get("sigma_default_m"), "sigma_default_m")
        raw_obstacles = d.get("obstacles", [])
        if not isinstance(raw_obstacles, list):
            raise SceneError("obstacles", "must be a list")
        base = Path.cwd() if base_dir is None else Path(base_dir)
        obstacles: list[Obstacle] = []
        seen: dict[str, int] = {}
        for i, raw in enumerate(raw_obstacles):
            path = f"obstacles[{i}]"
            obs = _obstacle_from_dict(raw, path, sigma_default, base)
            if obs.name in seen:
                raise SceneError(
                    f"{path}.name",
                    f"duplicate name {obs.name!r} (also obstacles[{seen[obs.name]}])",
                )
            seen[obs.name] = i
            obstacles.append(obs)
        task = d.get("task")
        if task is not None:
            task = _check_task(task, "task")
        return Scene(name, tuple(obstacles), sigma_default, task, description)

    def to_dict(self) -> dict[str, Any]:
        """The scene as a plain dict that :meth:`from_dict` reads back (JSON-ready)."""
        d: dict[str, Any] = {"name": self.name}
        if self.description:
            d["description"] = self.description
        d["sigma_default_m"] = self.sigma_default_m
        d["obstacles"] = [o.to_dict() for o in self.obstacles]
        if self.task is not None:
            d["task"] = copy.deepcopy(self.task)
        return d

    @staticmethod
    def builtin(name: str) -> Scene:
        """Load ``core/data/scenes/<name>.json`` shipped with the package.

        Raises:
            SceneError: no such built-in scene, or it is invalid.
        """
        if not name or not all(c.isalnum() or c in "_-" for c in name):
            raise SceneError("name", f"not a built-in scene name: {name!r}")
        root = resources.files("core.data.scenes")
        entry = root.joinpath(f"{name}.json")
        if not entry.is_file():
            available = sorted(
                e.name.removesuffix(".json") for e in root.iterdir() if e.name.endswith(".json")
            )
            raise SceneError("name", f"no built-in scene {name!r}; available: {available}")
        with resources.as_file(entry) as path:
            return load_scene(path)


def load_scene(path: str | Path) -> Scene:
    """Read a scene from a ``.json`` or ``.toml`` file; mesh paths are relative to it.

    Raises:
        SceneError: unreadable file, unknown suffix, bad syntax or invalid content
            (the message names the file and the field).
    """
    p = Path(path)
    suffix = p.suffix.lower()
    try:
        if suffix == ".json":
            data = json.loads(p.read_text(encoding="utf-8"))
        elif suffix == ".toml":
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        else:
            raise SceneError("", f"{p}: scene files must end in .json or .toml")
    except OSError as exc:
        raise SceneError("", f"{p}: cannot read: {exc}") from exc
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SceneError("", f"{p}: bad {suffix[1:].upper()} syntax: {exc}") from exc
    try:
        return Scene.from_dict(data, base_dir=p.parent)
    except SceneError as exc:
        raise SceneError(exc.path, f"{exc.reason} (in {p})") from exc


def random_scene(
    n_obstacles: int,
    seed: int,
    extent_m: float = 2.0,
    centre_m: ArrayLike = (0.0, 0.0, 0.0),
    size_range_m: tuple[float, float] = (0.01, 0.05),
    sigma_m: float = 0.03,
) -> Scene:
    """Small boxes and spheres scattered uniformly in a cube, for tests and benchmarks.

    Args:
        n_obstacles: how many, >= 0.
        seed: seed of the ``numpy.random.Generator``; same seed, same scene.
        extent_m: edge length of the cube, metres, > 0.
        centre_m: (3,) centre of the cube in the base frame, metres.
        size_range_m: range of box edge lengths and sphere diameters, metres.
        sigma_m: every obstacle's spread, metres.

    Returns:
        A scene named ``random-<n>-<seed>`` with obstacles ``obs0000``, ``obs0001``, ...
    """
    if n_obstacles < 0:
        raise ValueError(f"n_obstacles: must be >= 0, got {n_obstacles}")
    rng = np.random.default_rng(seed)
    c = np.asarray(centre_m, dtype=np.float64)
    lo, hi = size_range_m
    obstacles: list[Obstacle] = []
    for i in range(n_obstacles):
        pos = c + rng.uniform(-0.5 * extent_m, 0.5 * extent_m, size=3)
        shape: Shape
        spec: RotationSpec | None = None
        if rng.random() < 0.5:
            size = rng.uniform(lo, hi, size=3)
            shape = Box((float(size[0]), float(size[1]), float(size[2])))
            rpy = tuple(float(a) for a in np.round(rng.uniform(-180.0, 180.0, size=3), 3))
            spec = ("rpy_deg", rpy)
            rot = rpy_to_matrix(np.radians(rpy))
        else:
            shape = Sphere(float(0.5 * rng.uniform(lo, hi)))
            rot = np.eye(3)
        obstacles.append(Obstacle(f"obs{i:04d}", shape, pos, rot, sigma_m, spec))
    return Scene(f"random-{n_obstacles}-{seed}", tuple(obstacles), sigma_m)


def obstacle_mesh(obstacle: Obstacle, sections: int = 32) -> trimesh.Trimesh:
    """A triangle mesh of the obstacle in the base frame, for rendering.

    Args:
        obstacle: the obstacle.
        sections: facets around round shapes.

    Returns:
        A new ``trimesh.Trimesh`` with vertices in metres, base frame.
    """
    s = obstacle.shape
    mesh: trimesh.Trimesh
    if isinstance(s, Box):
        mesh = trimesh.creation.box(extents=s.size_m)
    elif isinstance(s, Sphere):
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=s.radius_m)
    elif isinstance(s, Cylinder):
        mesh = trimesh.creation.cylinder(radius=s.radius_m, height=s.length_m, sections=sections)
    elif isinstance(s, Capsule):
        mesh = trimesh.creation.capsule(
            height=s.length_m, radius=s.radius_m, count=[sections, sections]
        )
    else:
        mesh = trimesh.Trimesh(vertices=s.vertices_m.copy(), faces=s.faces.copy(), process=False)
    T = np.eye(4)
    T[:3, :3] = obstacle.rotation
    T[:3, 3] = obstacle.position_m
    mesh.apply_transform(T)
    return mesh


# --------------------------------------------------------------------------- proximity


@dataclass(frozen=True)
class Proximity:
    """Nearby (component, obstacle) pairs from one query; P pairs, base frame, metres.

    Attributes:
        component: (P,) index of the component in the arm's component order.
        obstacle: (P,) index of the obstacle in the scene's obstacle order.
        p_component: (P, 3) nearest point on the component.
        p_obstacle: (P, 3) nearest point on the obstacle.
        signed_distance_m: (P,) distance between the shapes, negative when they penetrate.
        separation: (P, 3) ``p_component - p_obstacle``.
        normal: (P, 3) unit vector from the obstacle towards the component, also on
            contact or penetration (then the contact normal, into the component's side).
    """

    component: IntArray
    obstacle: IntArray
    p_component: FloatArray
    p_obstacle: FloatArray
    signed_distance_m: FloatArray
    separation: FloatArray
    normal: FloatArray

    @staticmethod
    def empty() -> Proximity:
        """No pairs: every array has P = 0 (each its own array)."""
        z3 = np.zeros((4, 0, 3), dtype=np.float64)
        zi = np.zeros((2, 0), dtype=np.int64)
        return Proximity._of(zi[0], zi[1], z3[0], z3[1], np.zeros(0), z3[2], z3[3])

    @staticmethod
    def _of(
        component: IntArray,
        obstacle: IntArray,
        p_component: FloatArray,
        p_obstacle: FloatArray,
        signed_distance_m: FloatArray,
        separation: FloatArray,
        normal: FloatArray,
    ) -> Proximity:
        """The record of these (already consistent) arrays, without ``__init__``.

        A frozen dataclass's ``__init__`` sets each field through
        ``object.__setattr__``, which costs more than the rest of a small query's
        bookkeeping; filling the instance dict directly gives the same object.
        """
        prox: Proximity = object.__new__(Proximity)
        prox.__dict__.update(
            component=component,
            obstacle=obstacle,
            p_component=p_component,
            p_obstacle=p_obstacle,
            signed_distance_m=signed_distance_m,
            separation=separation,
            normal=normal,
        )
        return prox

    def __len__(self) -> int:
        return int(self.component.shape[0])


# ------------------------------------------------------------------ query kernels
#
# The per-query work around FCL's calls is a few dozen float operations per
# component and per pair; numpy's per-call overhead on such tiny arrays cost more
# than FCL itself, so it is done by two small compiled kernels instead (no
# fastmath: bit-identical to the numpy expressions they replace).

_segment_quat = compile_kernel(segment_quat_wxyz)

# One narrow-phase hit, as query packs it: component and obstacle index (exact as
# float64), signed distance, p_component (3), p_obstacle (3).
_HIT_FLOATS = 9
_pack_hit_head = struct.Struct("3d").pack


def _capsule_pose_py(
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
    grow_m: float,
    halves_out: FloatArray,
    mid_out: FloatArray,
) -> tuple[float, float, float, float, float]:
    """Broad-phase volume and FCL pose of one capsule component.

    Args:
        ax, ay, az: first end of the capsule axis, base frame, metres.
        bx, by, bz: second end.
        grow_m: radius + reach, metres: how far the volume reaches past the axis.
        halves_out: (3,) written: the query volume's half extents (axis-aligned),
            metres, at least 1e-9.
        mid_out: (3,) written: the axis midpoint, base frame, metres.

    Returns:
        (w, x, y, z, length_m): the capsule's rotation as a unit quaternion
        (:func:`segment_quat_wxyz` of the axis) and its axis length, metres.
    """
    ux, uy, uz = bx - ax, by - ay, bz - az
    # An ellipsoid's AABB with identity rotation is exactly its radii: the volume
    # covers the capsule grown by its reach.
    halves_out[0] = max(0.5 * abs(ux) + grow_m, 1e-9)
    halves_out[1] = max(0.5 * abs(uy) + grow_m, 1e-9)
    halves_out[2] = max(0.5 * abs(uz) + grow_m, 1e-9)
    mid_out[0] = 0.5 * (ax + bx)
    mid_out[1] = 0.5 * (ay + by)
    mid_out[2] = 0.5 * (az + bz)
    qw, qx, qy, qz = _segment_quat(ux, uy, uz)
    return qw, qx, qy, qz, math.sqrt(ux * ux + uy * uy + uz * uz)


def _pairs_from_hits_py(
    hits: FloatArray, points_out: FloatArray, dist_out: FloatArray, index_out: IntArray
) -> int:
    """The :class:`Proximity` arrays of P packed narrow-phase hits, sorted by (c, k).

    Args:
        hits: (P * 9,) rows of (component c, obstacle k, signed distance m,
            p_component (3), p_obstacle (3)), base frame, metres, in any order.
        points_out: (4, P, 3) written: p_component, p_obstacle, separation
            ``p_component - p_obstacle`` and normal, base frame.
        dist_out: (P,) written: signed distance, metres.
        index_out: (3, P) written: component, obstacle, and in its first I entries
            the pairs whose separation or distance is too short to give the normal
            (their normal rows are placeholders; see contact_normal).

    Returns:
        I, the number of such pairs.
    """
    n = hits.shape[0] // _HIT_FLOATS
    # Insertion sort of the rows by (component, obstacle): P is a handful.
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        c_i, k_i = hits[i * _HIT_FLOATS], hits[i * _HIT_FLOATS + 1]
        j = i
        while j > 0:
            prev = order[j - 1] * _HIT_FLOATS
            if hits[prev] < c_i or (hits[prev] == c_i and hits[prev + 1] < k_i):
                break
            order[j] = order[j - 1]
            j -= 1
        order[j] = i
    n_irregular = 0
    for i in range(n):
        row = order[i] * _HIT_FLOATS
        index_out[0, i] = int(hits[row])
        index_out[1, i] = int(hits[row + 1])
        d = hits[row + 2]
        dist_out[i] = d
        for j in range(3):
            points_out[0, i, j] = hits[row + 3 + j]
            points_out[1, i, j] = hits[row + 6 + j]
            points_out[2, i, j] = points_out[0, i, j] - points_out[1, i, j]
        s0, s1, s2 = points_out[2, i, 0], points_out[2, i, 1], points_out[2, i, 2]
        # In the order numpy's SIMD einsum sums three squares, (x^2 + z^2) + y^2, so
        # the normals are bit-identical to the vectorised numpy version this replaced.
        sep_norm = math.sqrt((s0 * s0 + s2 * s2) + s1 * s1)
        # Separated: s/|s|; penetrating: -s/|s| (see contact_normal).
        scale = (1.0 if d > 0 else -1.0) / max(sep_norm, CONTACT_EPS_M)
        for j in range(3):
            points_out[3, i, j] = points_out[2, i, j] * scale
        if sep_norm <= CONTACT_EPS_M or abs(d) <= CONTACT_EPS_M:
            index_out[2, n_irregular] = i
            n_irregular += 1
    return n_irregular


_capsule_pose = compile_kernel(_capsule_pose_py)
_pairs_from_hits = compile_kernel(_pairs_from_hits_py)
_KERNELS_WARM = False


def _warm_kernels() -> None:
    """Compile (or load from the disk cache) every kernel signature the query uses.

    Once per process, from CollisionWorld.__init__: never in the control loop. The
    query passes its own writable (3,) buffers to _capsule_pose and a read-only
    array over bytes to _pairs_from_hits, so one signature each serves every call.
    """
    global _KERNELS_WARM
    if _KERNELS_WARM:
        return
    _segment_frame(0.0, 0.0, 1.0)
    segment_quat_wxyz(0.0, 0.0, 1.0)
    _capsule_pose(0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.1, np.empty(3), np.empty(3))
    hits = np.frombuffer(bytes(8 * _HIT_FLOATS), dtype=np.float64)
    _pairs_from_hits(hits, np.empty((4, 1, 3)), np.empty(1), np.empty((3, 1), dtype=np.int64))
    _KERNELS_WARM = True


class CollisionWorld:
    """FCL objects for a scene's obstacles and the arm's component capsules.

    The obstacles are static and sit in an ``fcl.DynamicAABBTreeCollisionManager``.
    Each :meth:`query` moves one ``fcl.Capsule`` per component to its segment,
    asks the broad phase for obstacles whose bounding boxes come within reach,
    and runs one narrow-phase ``fcl.distance`` per candidate.

    Attributes:
        scene: the scene.
        narrow_phase_calls: ``fcl.distance`` calls made so far (all queries): one per
            broad-phase candidate, two when the pair touches or penetrates.
        last_candidates: broad-phase candidates of the latest query.
    """

    def __init__(self, scene: Scene) -> None:
        _warm_kernels()
        self.scene = scene
        self.narrow_phase_calls = 0
        self.last_candidates = 0
        self._geoms: list[Any] = []
        self._objects: list[Any] = []
        self._index_of_geom: dict[int, int] = {}
        for k, obs in enumerate(scene.obstacles):
            geom = _fcl_geometry(obs.shape)
            obj = fcl.CollisionObject(geom, fcl.Transform(obs.rotation, obs.position_m))
            self._geoms.append(geom)
            self._objects.append(obj)
            self._index_of_geom[id(geom)] = k
        self._manager = fcl.DynamicAABBTreeCollisionManager()
        if self._objects:
            self._manager.registerObjects(self._objects)
        self._manager.setup()
        self._centres = np.array([o.position_m for o in scene.obstacles]).reshape(-1, 3)
        # Component capsules, rebuilt only when a radius or length changes.
        self._components: list[tuple[float, float, Any, Any]] = []
        # One broad-phase query volume per component, resized and moved in place
        # (building fcl objects and transforms costs more than the tree query
        # itself), with its (3,) half-extent and midpoint buffers.
        self._query_volumes: list[tuple[Any, Any, FloatArray, FloatArray]] = []
        # The broad phase's callback only records: the narrow phase runs afterwards
        # with the component's capsule, not with the inflated query volume. No
        # obstacle is an ellipsoid, so the node type tells the query volume apart.
        self._candidates: list[Any] = []
        append = self._candidates.append
        volume_type = fcl.NODE_TYPE.GEOM_ELLIPSOID

        def record(o1: Any, o2: Any, _data: Any) -> bool:
            append(o2 if o1.getNodeType() == volume_type else o1)
            return False

        self._record_candidate = record
        # Requests are only read by fcl.distance, so two shared ones serve every call;
        # results are not (see query).
        self._request = fcl.DistanceRequest(enable_nearest_points=True)
        self._request_signed = fcl.DistanceRequest(
            enable_nearest_points=True, enable_signed_distance=True
        )

    def _component(self, c: int, radius_m: float, length_m: float) -> tuple[Any, Any]:
        while len(self._components) <= c:
            self._components.append((-1.0, -1.0, None, None))
        r_old, l_old, geom, obj = self._components[c]
        if abs(r_old - radius_m) > 1e-12 or abs(l_old - length_m) > 1e-12:
            geom = fcl.Capsule(radius_m, length_m)
            obj = fcl.CollisionObject(geom, fcl.Transform())
            self._components[c] = (radius_m, length_m, geom, obj)
        return geom, obj

    def _query_volume(self, c: int) -> tuple[Any, Any, FloatArray, FloatArray]:
        """Component ``c``'s broad-phase ellipsoid, its object and (3,) radii/centre buffers."""
        while len(self._query_volumes) <= c:
            geom = fcl.Ellipsoid(1.0, 1.0, 1.0)
            obj = fcl.CollisionObject(geom, fcl.Transform())
            self._query_volumes.append((geom, obj, np.empty(3), np.empty(3)))
        return self._query_volumes[c]

    def query(
        self,
        segments_in_base: ArrayLike,
        radii_m: ArrayLike,
        reach_m: float | ArrayLike,
    ) -> Proximity:
        """Every (component, obstacle) pair closer than the component's reach.

        Args:
            segments_in_base: (C, 2, 3) end points of each component's capsule axis,
                base frame, metres.
            radii_m: (C,) capsule radii, metres, >= 0.
            reach_m: a finite float or (C,) per component, metres, >= 0: pairs with
                ``signed distance < reach`` are returned.

        Returns:
            The pairs, sorted by (component, obstacle).

        Raises:
            ValueError: wrong shapes, or negative/non-finite radii or reach.
        """
        seg = np.asarray(segments_in_base, dtype=np.float64)
        if seg.ndim != 3 or seg.shape[1:] != (2, 3):
            raise ValueError(f"segments_in_base: must have shape (C, 2, 3), got {seg.shape}")
        n_c = seg.shape[0]
        radii = np.asarray(radii_m, dtype=np.float64)
        if radii.shape != (n_c,):
            raise ValueError(f"radii_m: must have shape ({n_c},), got {radii.shape}")
        # Plain floats from here on: C is 1 to 3, where numpy's per-call overhead is
        # most of the cost of every reduction and elementwise operation.
        if isinstance(reach_m, float | int):
            reach_l = [float(reach_m)] * n_c
        else:
            reach_l = np.broadcast_to(np.asarray(reach_m, dtype=np.float64), (n_c,)).tolist()
        seg_l: list[list[list[float]]] = seg.tolist()
        radii_l: list[float] = radii.tolist()
        # One sum as the finiteness check: any NaN or inf makes it non-finite.
        total = sum(radii_l)
        for (ax, ay, az), (bx, by, bz) in seg_l:
            total += ax + ay + az + bx + by + bz
        if not math.isfinite(total):
            raise ValueError("segments_in_base, radii_m: must be finite")
        if n_c and (min(radii_l) < 0 or not math.isfinite(sum(reach_l)) or min(reach_l) < 0):
            raise ValueError("radii_m, reach_m: must be finite and >= 0")
        self.last_candidates = 0
        if not self._objects or n_c == 0:
            return Proximity.empty()
        collide = self._manager.collide
        record = self._record_candidate
        candidates = self._candidates
        index_of_geom = self._index_of_geom
        request, request_signed = self._request, self._request_signed
        distance, new_result = fcl.distance, fcl.DistanceResult
        hits: list[Any] = []  # per pair: its (c, k, d) bytes, p_component, p_obstacle
        for c in range(n_c):
            (ax, ay, az), (bx, by, bz) = seg_l[c]
            radius = radii_l[c]
            reach_c = reach_l[c]
            vol_geom, vol_obj, halves, mid = self._query_volume(c)
            qw, qx, qy, qz, length = _capsule_pose(
                ax, ay, az, bx, by, bz, radius + reach_c, halves, mid
            )
            vol_geom.radii = halves
            vol_geom.computeLocalAABB()
            vol_obj.setTranslation(mid)  # also recomputes the world AABB from the new radii
            candidates.clear()
            collide(vol_obj, None, record)
            n_cand = len(candidates)
            self.last_candidates += n_cand
            if not n_cand:
                continue
            # Posed only when needed: far components cost one broad-phase call.
            geom_c, obj_c = self._component(c, radius, length)
            obj_c.setQuatRotation((qw, qx, qy, qz))
            obj_c.setTranslation(mid)
            n_signed = 0
            for cand in candidates:
                # First without signed distance: python-fcl 0.7 then uses FCL's
                # closed-form sphere/capsule routines, exact to 1e-16 m, while the
                # signed path runs GJK and is off by up to ~3e-4 m on those shapes
                # (measured; boxes, cylinders and convex meshes give identical
                # results either way). Only when the shapes touch or overlap (FCL
                # returns -1 or a negative value) is the signed query needed for the
                # penetration depth and the deepest points.
                # A fresh result each time: fcl.distance keeps a result's old
                # minimum, so a reused result would report a stale pair.
                result = new_result()
                d = distance(obj_c, cand, request, result)
                if d <= CONTACT_EPS_M:
                    result = new_result()
                    d = distance(obj_c, cand, request_signed, result)
                    n_signed += 1
                if d < reach_c:
                    # Which side is the obstacle: python-fcl reports the geometries
                    # back; a geometry identity is the only handle the broad-phase
                    # copies keep.
                    k = index_of_geom[id(result.o2 if result.o1 is geom_c else result.o1)]
                    hits.append(_pack_hit_head(c, k, d))
                    # p_component, p_obstacle: new float64 (3,) arrays, joined as bytes.
                    hits.extend(result.nearest_points)
            candidates.clear()
            self.narrow_phase_calls += n_cand + n_signed
        n_hits = len(hits) // 3
        if not n_hits:
            return Proximity.empty()
        # One allocation per kind; the Proximity arrays are C-contiguous views of them.
        # (numpy's default dtype is float64: the keyword alone costs ~0.1 us a call.)
        points = np.empty((4, n_hits, 3))
        dist = np.empty(n_hits)
        index = np.empty((3, n_hits), dtype=np.int64)
        n_irregular = _pairs_from_hits(np.frombuffer(b"".join(hits)), points, dist, index)
        p_comp, p_obst, normal = points[0], points[1], points[3]
        if n_irregular:
            # The rare touching pairs: the capsule's own geometry gives the normal.
            for i in index[2, :n_irregular].tolist():
                c = int(index[0, i])
                normal[i] = contact_normal(
                    p_comp[i],
                    p_obst[i],
                    float(dist[i]),
                    seg[c, 0],
                    seg[c, 1],
                    self._centres[int(index[1, i])],
                )
        return Proximity._of(
            component=index[0],
            obstacle=index[1],
            p_component=p_comp,
            p_obstacle=p_obst,
            signed_distance_m=dist,
            separation=points[2],
            normal=normal,
        )


def closest_point_on_segment(p: ArrayLike, a: ArrayLike, b: ArrayLike) -> FloatArray:
    """The point (3,) of segment ``a``-``b`` nearest to ``p`` (all (3,), same frame)."""
    p_a, a_a, b_a = (np.asarray(v, dtype=np.float64) for v in (p, a, b))
    ab = b_a - a_a
    den = float(ab @ ab)
    t = 0.0 if den < 1e-24 else min(1.0, max(0.0, float((p_a - a_a) @ ab) / den))
    return np.asarray(a_a + t * ab, dtype=np.float64)


def contact_normal(
    p_component: ArrayLike,
    p_obstacle: ArrayLike,
    signed_distance_m: float,
    seg_a: ArrayLike,
    seg_b: ArrayLike,
    obstacle_centre: ArrayLike,
) -> FloatArray:
    """Unit normal (3,) from the obstacle towards a capsule component, base frame.

    Separated: ``s / |s|`` with ``s = p_component - p_obstacle``. Penetrating:
    FCL (libccd EPA, python-fcl 0.7) returns the two deepest points, the
    component's inside the obstacle and the obstacle's inside the component, so
    ``s`` points into the obstacle and the normal is ``-s / |s|``. When ``s`` is
    too short to carry a direction (touching), the capsule's own surface normal
    at the obstacle's point is used (from that point to the capsule axis), then
    the direction from the obstacle's centre to the axis, then +z.

    Args:
        p_component: (3,) nearest point on the component.
        p_obstacle: (3,) nearest point on the obstacle.
        signed_distance_m: the pair's signed distance.
        seg_a: (3,) first end of the component's axis.
        seg_b: (3,) second end.
        obstacle_centre: (3,) origin of the obstacle's frame.
    """
    s = np.asarray(p_component, dtype=np.float64) - np.asarray(p_obstacle, dtype=np.float64)
    n_s = float(np.linalg.norm(s))
    if n_s > CONTACT_EPS_M and abs(signed_distance_m) > CONTACT_EPS_M:
        return s / n_s if signed_distance_m > 0 else -s / n_s
    for origin in (p_obstacle, obstacle_centre):
        o = np.asarray(origin, dtype=np.float64)
        v = closest_point_on_segment(o, seg_a, seg_b) - o
        n_v = float(np.linalg.norm(v))
        if n_v > CONTACT_EPS_M:
            return v / n_v
    return np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------- helpers


def _frozen(a: NDArray[Any]) -> NDArray[Any]:
    a.setflags(write=False)
    return a


def _fcl_geometry(shape: Shape) -> Any:
    if isinstance(shape, Box):
        return fcl.Box(*shape.size_m)
    if isinstance(shape, Sphere):
        return fcl.Sphere(shape.radius_m)
    if isinstance(shape, Cylinder):
        return fcl.Cylinder(shape.radius_m, shape.length_m)
    if isinstance(shape, Capsule):
        return fcl.Capsule(shape.radius_m, shape.length_m)
    # fcl.Convex rather than BVHModel: python-fcl's mesh-vs-shape distance returns
    # -1 on any penetration and swaps the nearest points; GJK/EPA on a Convex gives
    # true signed distances.
    faces = np.column_stack([np.full(len(shape.faces), 3), shape.faces]).ravel()
    return fcl.Convex(shape.vertices_m, len(shape.faces), faces)


def _shape_to_dict(shape: Shape) -> dict[str, Any]:
    if isinstance(shape, Box):
        return {"type": "box", "size": list(shape.size_m)}
    if isinstance(shape, Sphere):
        return {"type": "sphere", "radius": shape.radius_m}
    if isinstance(shape, Cylinder):
        return {"type": "cylinder", "radius": shape.radius_m, "length": shape.length_m}
    if isinstance(shape, Capsule):
        return {"type": "capsule", "radius": shape.radius_m, "length": shape.length_m}
    d: dict[str, Any] = {"type": "mesh", "path": shape.path}
    if shape.scale != (1.0, 1.0, 1.0):
        sx, sy, sz = shape.scale
        d["scale"] = sx if sx == sy == sz else [sx, sy, sz]
    if shape.convex_hull:
        d["convex_hull"] = True
    return d


def _check_keys(d: Mapping[str, Any], allowed: set[str], path: str) -> None:
    for key in d:
        if key not in allowed:
            where = f"{path}.{key}" if path else str(key)
            raise SceneError(where, f"unknown key; expected one of {sorted(allowed)}")


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _req_str(d: Mapping[str, Any], key: str, path: str) -> str:
    where = _join(path, key)
    if key not in d:
        raise SceneError(where, "missing")
    v = d[key]
    if not isinstance(v, str) or not v.strip():
        raise SceneError(where, "must be a non-empty string")
    return v


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _finite(v: object, path: str) -> float:
    if not _is_number(v):
        raise SceneError(path, f"must be a number, got {v!r}")
    f = float(v)  # type: ignore[arg-type]
    if not math.isfinite(f):
        raise SceneError(path, f"must be finite, got {f}")
    return f


def _positive(v: object, path: str, allow_zero: bool = False) -> float:
    if v is None:
        raise SceneError(path, "missing")
    f = _finite(v, path)
    if f < 0 or (f == 0 and not allow_zero):
        raise SceneError(path, f"must be {'>= 0' if allow_zero else '> 0'}, got {f}")
    return f


def _vector(v: object, path: str, n: int, what: str = "finite numbers") -> list[float]:
    if not isinstance(v, list | tuple) or len(v) != n or not all(_is_number(x) for x in v):
        raise SceneError(path, f"must be {n} {what}, got {v!r}")
    out = [float(x) for x in v]
    if not all(math.isfinite(x) for x in out):
        raise SceneError(path, f"must be {n} {what} (no NaN or inf), got {v!r}")
    return out


def _scale3(v: object, path: str) -> tuple[float, float, float]:
    if _is_number(v):
        f = _positive(v, path)
        return (f, f, f)
    s = _vector(v, path, 3, "positive numbers")
    if min(s) <= 0:
        raise SceneError(path, f"must be a positive number or 3 positive numbers, got {v!r}")
    return (s[0], s[1], s[2])


def _shape_from_dict(raw: object, path: str, base: Path) -> Shape:
    if not isinstance(raw, Mapping):
        raise SceneError(path, "must be a mapping with a 'type'")
    kind = raw.get("type")
    if kind not in _SHAPE_KEYS:
        raise SceneError(
            f"{path}.type", f"unknown shape type {kind!r}; expected one of {sorted(_SHAPE_KEYS)}"
        )
    _check_keys(raw, _SHAPE_KEYS[kind], path)
    if kind == "box":
        size = _vector(raw.get("size"), f"{path}.size", 3, "positive numbers")
        if min(size) <= 0:
            raise SceneError(f"{path}.size", f"must be 3 positive numbers, got {raw.get('size')!r}")
        return Box((size[0], size[1], size[2]))
    if kind == "sphere":
        return Sphere(_positive(raw.get("radius"), f"{path}.radius"))
    if kind == "cylinder":
        return Cylinder(
            _positive(raw.get("radius"), f"{path}.radius"),
            _positive(raw.get("length"), f"{path}.length"),
        )
    if kind == "capsule":
        return Capsule(
            _positive(raw.get("radius"), f"{path}.radius"),
            _positive(raw.get("length"), f"{path}.length", allow_zero=True),
        )
    rel = _req_str(raw, "path", path)
    convex_hull = raw.get("convex_hull", False)
    if not isinstance(convex_hull, bool):
        raise SceneError(f"{path}.convex_hull", "must be true or false")
    scale = _scale3(raw.get("scale", 1.0), f"{path}.scale")
    file_path = Path(rel) if Path(rel).is_absolute() else base / rel
    return MeshShape.from_file(file_path, scale, convex_hull, source=rel, field_path=f"{path}.path")


def _obstacle_from_dict(raw: object, path: str, sigma_default: float, base: Path) -> Obstacle:
    if not isinstance(raw, Mapping):
        raise SceneError(path, "must be a mapping")
    _check_keys(raw, _OBSTACLE_KEYS, path)
    name = _req_str(raw, "name", path)
    if "shape" not in raw:
        raise SceneError(f"{path}.shape", "missing")
    shape = _shape_from_dict(raw["shape"], f"{path}.shape", base)
    if "position" not in raw:
        raise SceneError(f"{path}.position", "missing")
    position = _vector(raw["position"], f"{path}.position", 3)
    if "rpy_deg" in raw and "quat_wxyz" in raw:
        raise SceneError(f"{path}.quat_wxyz", "give either rpy_deg or quat_wxyz, not both")
    spec: RotationSpec | None = None
    rotation = np.eye(3)
    if "rpy_deg" in raw:
        rpy = _vector(raw["rpy_deg"], f"{path}.rpy_deg", 3)
        spec = ("rpy_deg", tuple(rpy))
        rotation = rpy_to_matrix(np.radians(rpy))
    elif "quat_wxyz" in raw:
        q = _vector(raw["quat_wxyz"], f"{path}.quat_wxyz", 4)
        norm = math.sqrt(sum(x * x for x in q))
        if abs(norm - 1.0) > _QUAT_NORM_TOL:
            raise SceneError(f"{path}.quat_wxyz", f"must be a unit quaternion, norm is {norm:.6g}")
        spec = ("quat_wxyz", tuple(q))
        rotation = quat_wxyz_to_matrix(q)
    sigma = sigma_default
    if "sigma_m" in raw:
        sigma = _positive(raw["sigma_m"], f"{path}.sigma_m")
    return Obstacle(name, shape, np.asarray(position), rotation, sigma, spec)


def _points(v: object, path: str, min_count: int) -> list[list[float]]:
    if not isinstance(v, list) or len(v) < min_count:
        raise SceneError(path, f"must be a list of at least {min_count} points [x, y, z]")
    return [_vector(p, f"{path}[{i}]", 3) for i, p in enumerate(v)]


def _json_like(v: object, path: str) -> object:
    if isinstance(v, Mapping):
        out: dict[str, object] = {}
        for key, val in v.items():
            if not isinstance(key, str):
                raise SceneError(path, f"keys must be strings, got {key!r}")
            out[key] = _json_like(val, _join(path, key))
        return out
    if isinstance(v, list | tuple):
        return [_json_like(x, f"{path}[{i}]") for i, x in enumerate(v)]
    if isinstance(v, bool | str) or v is None:
        return v
    if _is_number(v):
        if not math.isfinite(float(v)):  # type: ignore[arg-type]
            raise SceneError(path, f"must be finite, got {v}")
        return v
    raise SceneError(path, f"unsupported value {v!r}")


def _check_task(raw: object, path: str) -> dict[str, Any]:
    if not isinstance(raw, Mapping):
        raise SceneError(path, "must be a mapping")
    task = _json_like(raw, path)
    assert isinstance(task, dict)
    if "centerline" in task:
        task["centerline"] = _points(task["centerline"], f"{path}.centerline", 2)
    if "areas" in task:
        areas = task["areas"]
        if not isinstance(areas, dict):
            raise SceneError(f"{path}.areas", "must be a mapping of name -> [x, y, z]")
        task["areas"] = {k: _vector(p, f"{path}.areas.{k}", 3) for k, p in areas.items()}
    if "workspace" in task:
        ws = task["workspace"]
        if not isinstance(ws, dict):
            raise SceneError(f"{path}.workspace", "must be a mapping")
        for k, val in ws.items():
            ok = _is_number(val) or (
                isinstance(val, list) and len(val) > 0 and all(_is_number(x) for x in val)
            )
            if not ok:
                raise SceneError(f"{path}.workspace.{k}", "must be a number or a list of numbers")
    return task
