"""The 3D view (viser): arm, ghost, obstacles and their fields, spreads and forces.

Everything is drawn in the arm's base frame (z up, metres). Static parts are built
once at start-up (and the field shells again when δF changes); a daemon thread
redraws the live parts from the loop's latest snapshot at ``scene_hz`` (~30 Hz).
The loop itself runs in another process, so nothing here can slow it down; the
thread only reads a dict and pushes a few small updates per frame.

What is shown:

* the arm from its URDF (generated from the arm geometry, so it matches the
  kinematics), posed with the **measured** joint angles, and a faint ghost posed
  with the **predicted** t+1 angles;
* each obstacle as its mesh, with its Gaussian field drawn as a translucent shell
  at the threshold distance ``tau = sigma * sqrt(-2 ln dF)`` (eq. 2), the same in
  every axis (obstacle fields are isotropic);
* each component's field: an ellipsoid at the component centre whose per-axis
  radii are the threshold distances of its current spreads, coloured green (far)
  to red (touching) by the smallest per-axis distance to an obstacle field;
* force arrows per component (eq. 5) and the total force (eq. 6) at the tip;
* the task's centre line and area markers when the scene has them.

Scene editing: each obstacle is a frame (``/obstacles/<name>``, its mesh and field
shell as children) with, while moving obstacles is on, a transform gizmo of its own
(``/gizmos/<name>``). Dragging one moves the obstacle in the page at once and sends
the edited scene to the loop (its ``set_scene`` command, at most :data:`EDIT_HZ` times
a second, the latest pose winning); the loop swaps its collision world between two
ticks and never stops. A scene set from elsewhere (the API, another page) is redrawn
when the snapshot's ``scene_version`` moves: every node of the old scene (obstacles,
shells, gizmos, centre line, area markers and labels) goes and the new scene's are
drawn.
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import threading
import time
from typing import Any

import numpy as np
import viser

from app.assemble import load_scene_spec
from app.console.loop import LoopProcess, LoopUnavailableError
from app.console.loop.engine import validate_scene
from app.console.settings import Settings
from app.console.viser_gate import ViserGate
from core.fields import threshold
from core.geometry import Scene, field_shell, matrix_to_quat_wxyz, obstacle_mesh
from core.kinematics import ArmGeometry, to_urdf

FloatArray = np.ndarray

# Arrow length per unit of dimensionless force, metres (forces are O(0.1..1)).
FORCE_ARROW_M_PER_UNIT = 0.08
# An area label sits this far above its marker (in the marker's frame), metres.
LABEL_OFFSET_M = (0.0, 0.0, 0.02)
# Live parts move less than this between frames are not sent again (metres, or
# metres of radius for the field ellipsoids).
SEND_TOLERANCE_M = 2e-4
_OBSTACLE_RGB = (150, 150, 160)
# Most scene edits a gizmo drag sends to the loop per second (the latest pose wins).
EDIT_HZ = 20.0
# The gizmo's size, metres (its arrows' length).
GIZMO_SCALE_M = 0.08
_FIELD_RGB = (255, 170, 60)
_GHOST_RGBA = (0.55, 0.7, 1.0, 0.25)


def closeness_rgb(distance_m: float, d_max_m: float) -> tuple[int, int, int]:
    """Red when touching an obstacle field, through yellow, to green at ``d_max_m`` or beyond."""
    x = 1.0 if d_max_m <= 0 else min(max(distance_m / d_max_m, 0.0), 1.0)
    if x < 0.5:
        return (230, int(60 + 340 * x), 60)
    return (int(230 - 360 * (x - 0.5)), 230, 60)


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product of two wxyz quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


class ArmPoser:
    """Poses a :class:`viser.extras.ViserUrdf` of a revolute-joint arm cheaply.

    ``ViserUrdf.update_cfg`` runs yourdfpy's forward kinematics and re-sends every
    joint frame (about 15 ms a frame under load here, two arms at 30 Hz). The arm's
    revolute joints only turn about a fixed axis, so each joint frame's orientation is
    ``origin rotation * rotation(axis, q)`` and its position never changes: this sends
    only the orientation of the joints whose angle moved.

    Args:
        urdf: the viser URDF, already posed once (positions and fixed joints in place).
    """

    def __init__(self, urdf: Any) -> None:
        import viser.transforms as tf

        self._urdf = urdf
        names = list(urdf._urdf.actuated_joint_names)
        self._joints: list[tuple[Any, int, FloatArray, FloatArray]] = []
        for joint, frame in zip(urdf._joint_map_values, urdf._joint_frames, strict=True):
            if joint.type not in ("revolute", "continuous") or joint.name not in names:
                continue
            origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin)
            q_origin = tf.SO3.from_matrix(origin[:3, :3]).wxyz
            axis = np.asarray(joint.axis, dtype=np.float64)
            axis = axis / np.linalg.norm(axis)
            self._joints.append((frame, names.index(joint.name), q_origin, axis))
        self._sent_rad: dict[int, float] = {}

    def update(self, q_rad: FloatArray, tol_rad: float = 0.0) -> None:
        """Turn each revolute joint to ``q_rad[k]`` (rad, the URDF's actuated-joint order).

        A joint within ``tol_rad`` of the angle it was last sent is not sent again (one
        message a joint: an arm that moves only its wrist sends one).
        """
        for j, (frame, k, q_origin, axis) in enumerate(self._joints):
            q = float(q_rad[k])
            if abs(q - self._sent_rad.get(j, math.inf)) <= tol_rad:
                continue
            half = 0.5 * q
            turn = np.array([math.cos(half), *(math.sin(half) * axis)])
            frame.wxyz = _quat_mul(q_origin, turn)
            self._sent_rad[j] = q


class Scene3D:
    """The viser server and the thread that keeps it in step with the loop.

    Use :meth:`start`; :attr:`port` is viser's actual port (it moves up if taken).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        loop: LoopProcess,
        scene: Scene,
        arm: ArmGeometry,
        hz: float,
    ) -> None:
        self.server = server
        self.loop = loop
        self.scene = scene
        self.arm = arm
        self.period_s = 1.0 / hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scene3d", daemon=True)
        self._last_t = -1.0
        self._delta_f = math.nan
        self._shells: list[Any] = []
        self.frames = 0
        self.gate: ViserGate | None = None
        """Admits only the console's relay to viser's port (set by :meth:`start`)."""
        self._sent: dict[Any, Any] = {}
        self.scene_version = -1
        # The scene (its file form) the obstacles and task are drawn from: a swap to the
        # same content is not drawn again (that would remove a gizmo mid-drag).
        self._drawn: dict[str, Any] = scene.to_dict()
        self._own_versions: set[int] = set()
        self._edits: dict[str, tuple[FloatArray, FloatArray]] = {}
        self._edit_lock = threading.Lock()
        self._edit_wake = threading.Event()
        self.edits_sent = 0
        self._in_flight = False
        self.editing = False
        # Obstacle nodes are rebuilt by the redraw thread and gizmos toggled from viser's
        # callbacks: one at a time.
        self._build_lock = threading.RLock()
        self.last_edit_error = ""
        self._editor = threading.Thread(target=self._edit_run, name="scene3d-edit", daemon=True)
        self._build_static()

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @classmethod
    def start(cls, loop: LoopProcess, settings: Settings) -> Scene3D:
        """Start viser on loopback at ``settings.viser_port`` and the update thread."""
        # viser prints a banner with its own URLs; the console prints the one URL to
        # open (viser is reached through /viser/ on the console's port).
        with contextlib.redirect_stdout(io.StringIO()):
            server = viser.ViserServer(host="127.0.0.1", port=settings.viser_port, verbose=False)
        # Before any of the scene exists: only the console's relay may connect.
        gate = ViserGate.install(server)
        scene = load_scene_spec(settings.scene)
        with contextlib.suppress(LoopUnavailableError, KeyError):
            current = loop.scene()
            if current:
                from core.geometry import Scene as _Scene

                scene = _Scene.from_dict(current)
        self = cls(server, loop, scene, ArmGeometry.default(), settings.scene_hz)
        with contextlib.suppress(LoopUnavailableError, KeyError):
            self.scene_version = int(loop.snapshot().get("scene_version", -1))
        self.gate = gate
        self._thread.start()
        self._editor.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._edit_wake.set()
        self._thread.join(2.0)
        if self._editor.is_alive():
            self._editor.join(2.0)
        with contextlib.suppress(Exception), contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()

    # ------------------------------------------------------------ static parts

    def _build_static(self) -> None:
        import yourdfpy  # type: ignore[import-untyped]
        from viser.extras import ViserUrdf

        s = self.server.scene
        s.set_up_direction("+z")
        # Looking at the work area from the front left, a little above (base frame).
        self.server.initial_camera.position = (0.55, 0.45, 0.40)
        self.server.initial_camera.look_at = (0.15, 0.0, 0.08)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        # The console has its own controls; keep viser's panel out of the way.
        self.server.gui.configure_theme(control_width="small", show_share_button=False)
        self.server.gui.main_panel.minimize()
        moving = self.server.gui.add_checkbox(
            "Move obstacles", initial_value=False, hint="drag an obstacle's gizmo to move it"
        )
        moving.on_update(lambda event: self.set_editing(bool(event.target.value)))
        self.moving_checkbox = moving
        s.add_grid("/grid", width=0.8, height=0.8, cell_size=0.05, position=(0.15, 0.0, 0.0))
        urdf_text = to_urdf(self.arm)
        self.urdf = ViserUrdf(
            self.server, yourdfpy.URDF.load(io.BytesIO(urdf_text.encode())), root_node_name="/arm"
        )
        self.ghost = ViserUrdf(
            self.server,
            yourdfpy.URDF.load(io.BytesIO(urdf_text.encode())),
            root_node_name="/ghost",
            mesh_color_override=_GHOST_RGBA,
        )
        q0 = np.asarray(self.arm.q_home, dtype=np.float64)
        self.urdf.update_cfg(q0)
        self.ghost.update_cfg(q0)
        self.arm_poser = ArmPoser(self.urdf)
        self.ghost_poser = ArmPoser(self.ghost)
        self._build_scene()
        # The components' field ellipsoids: one batched mesh (a unit sphere per component,
        # scaled per axis), so a frame sends at most its positions, radii and colours.
        import trimesh

        n = len(self.arm.components)
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        self.fields = s.add_batched_meshes_simple(
            "/fields",
            np.asarray(sphere.vertices, dtype=np.float32),
            np.asarray(sphere.faces, dtype=np.uint32),
            batched_wxyzs=np.tile(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (n, 1)),
            batched_positions=np.zeros((n, 3), dtype=np.float32),
            batched_scales=np.full((n, 3), 0.01, dtype=np.float32),
            batched_colors=np.tile(np.array([60, 230, 60], dtype=np.uint8), (n, 1)),
            opacity=0.25,
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
        )
        self.arrows = self._add_arrows("/forces/components", n, (255, 80, 200), 0.003, 0.007, 0.012)
        self.total_arrow = self._add_arrows("/forces/total", 1, (255, 40, 40), 0.005, 0.011, 0.02)

    def _add_arrows(
        self,
        path: str,
        n: int,
        rgb: tuple[int, int, int],
        shaft_m: float,
        head_radius_m: float,
        head_length_m: float,
    ) -> Any:
        """``n`` force arrows starting as zero-length stubs (viser needs a direction)."""
        stubs = np.zeros((n, 2, 3))
        stubs[:, 1, 2] = 1e-6
        return self.server.scene.add_arrows(
            path,
            stubs,
            colors=rgb,
            shaft_radius=shaft_m,
            head_radius=head_radius_m,
            head_length=head_length_m,
        )

    def _build_scene(self) -> None:
        """Draw :attr:`scene` (obstacles, field shells at the next frame, task), in place
        of whatever scene was drawn before: all of the old one's nodes go."""
        self._build_obstacles()
        self._build_task()

    def _build_task(self) -> None:
        """The task's centre line and area markers (each label its marker's child)."""
        s = self.server.scene
        s.remove_by_name("/task")  # the old scene's, children and all
        task = self.scene.task or {}
        line = task.get("centerline")
        if line is not None and len(line) >= 2:
            pts = np.asarray(line, dtype=np.float64)
            segs = np.stack([pts[:-1], pts[1:]], axis=1)
            s.add_line_segments(
                "/task/centerline",
                segs,
                colors=(40, 120, 255),
                thickness=3.0,
                thickness_units="screen",
            )
        for name, p in (task.get("areas") or {}).items():
            pos = np.asarray(p, dtype=np.float64)
            s.add_icosphere(f"/task/areas/{name}", radius=0.008, color=(40, 120, 255), position=pos)
            # The label is the marker's child: its position is relative to the marker.
            s.add_label(f"/task/areas/{name}/label", str(name), position=LABEL_OFFSET_M)

    def _build_obstacles(self) -> None:
        """Each obstacle: a frame at its pose, its mesh (local frame) as the frame's child
        (and its gizmo, a separate node, while obstacles can be moved)."""
        import dataclasses

        s = self.server.scene
        # The old scene's frames, meshes and field shells, including any of an obstacle
        # the new scene does not have.
        s.remove_by_name("/obstacles")
        self._remove_gizmos()
        self._frames: dict[str, tuple[Any, dict[str, Any]]] = {}
        self._shells = []
        self._local_meshes = []
        for o in self.scene.obstacles:
            local = dataclasses.replace(
                o, position_m=np.zeros(3), rotation=np.eye(3), rotation_spec=None
            )
            mesh = obstacle_mesh(local)
            pose = {
                "position": tuple(float(v) for v in o.position_m),
                "wxyz": tuple(float(v) for v in matrix_to_quat_wxyz(o.rotation)),
            }
            frame = s.add_frame(f"/obstacles/{o.name}", show_axes=False, **pose)
            self._frames[o.name] = (frame, pose)
            s.add_mesh_simple(
                f"/obstacles/{o.name}/mesh",
                np.asarray(mesh.vertices, dtype=np.float32),
                np.asarray(mesh.faces, dtype=np.uint32),
                color=_OBSTACLE_RGB,
            )
            self._local_meshes.append(mesh)
        if self.editing:
            self._add_gizmos()
        self._delta_f = math.nan  # the shells are drawn for the current δF at the next frame

    def _rebuild_shells(self, delta_f: float) -> None:
        s = self.server.scene
        for h in self._shells:
            h.remove()
        self._shells = []
        for o, mesh in zip(self.scene.obstacles, self._local_meshes, strict=True):
            tau = float(threshold(o.sigma_m, delta_f))
            shell = field_shell(mesh, tau)
            self._shells.append(
                s.add_mesh_simple(
                    f"/obstacles/{o.name}/field",
                    np.asarray(shell.vertices, dtype=np.float32),
                    np.asarray(shell.faces, dtype=np.uint32),
                    color=_FIELD_RGB,
                    opacity=0.12,
                    cast_shadow=False,
                    receive_shadow=False,
                )
            )
        self._delta_f = delta_f

    # ------------------------------------------------------------ scene editing

    def set_editing(self, on: bool) -> None:
        """Show (or remove) the obstacles' transform gizmos.

        They exist only while moving obstacles is on: a software-rendered client pays
        for every gizmo in every frame.
        """
        with self._build_lock, self.server.atomic():
            self.editing = bool(on)
            if self.editing:
                self._add_gizmos()
            else:
                self._remove_gizmos()

    def _add_gizmos(self) -> None:
        s = self.server.scene
        self._remove_gizmos()
        for o in self.scene.obstacles:
            frame, _ = self._frames[o.name]
            # A separate node: dragging it moves the obstacle's frame (and the loop's scene).
            gizmo = s.add_transform_controls(
                f"/gizmos/{o.name}",
                scale=GIZMO_SCALE_M,
                depth_test=False,
                position=tuple(float(v) for v in frame.position),
                wxyz=tuple(float(v) for v in frame.wxyz),
            )
            gizmo.on_update(self._on_gizmo(o.name, frame))
            self._gizmos[o.name] = gizmo

    def _remove_gizmos(self) -> None:
        for g in getattr(self, "_gizmos", {}).values():
            with contextlib.suppress(Exception):
                g.remove()
        self._gizmos: dict[str, Any] = {}

    def _on_gizmo(self, name: str, frame: Any) -> Any:
        """The callback of a gizmo's drag (its start, every pose, its end).

        viser runs a plain callback in a thread pool, so the callbacks of one drag may
        run out of order and side by side; viser sets the handle's pose before it hands
        on each. Each callback takes the handle's pose as it is when it holds the lock
        and moves the frame and queues the pose under that lock: whichever runs last
        applies the drag's latest pose, not the one of the update that called it.
        """

        def moved(event: Any) -> None:
            h = event.target
            with self._edit_lock:
                pose = (
                    np.array(h.position, dtype=np.float64),
                    np.array(h.wxyz, dtype=np.float64),
                )
                frame.position = tuple(float(v) for v in pose[0])
                frame.wxyz = tuple(float(v) for v in pose[1])
                self._edits[name] = pose
            self._edit_wake.set()

        return moved

    def move_obstacle(self, name: str, position_m: Any, wxyz: Any = (1.0, 0.0, 0.0, 0.0)) -> None:
        """Queue an obstacle's new pose, as a gizmo drag does (base frame, metres)."""
        with self._edit_lock:
            self._edits[name] = (
                np.asarray(position_m, dtype=np.float64),
                np.asarray(wxyz, dtype=np.float64),
            )
        self._edit_wake.set()

    def _edit_run(self) -> None:
        """Send the latest gizmo poses to the loop, at most :data:`EDIT_HZ` times a second."""
        period = 1.0 / EDIT_HZ
        while not self._stop.is_set():
            self._edit_wake.wait()
            self._edit_wake.clear()
            if self._stop.is_set():
                return
            with self._edit_lock:
                edits, self._edits = self._edits, {}
            if not edits:
                continue
            started = time.monotonic()
            self._send_edits(edits)
            rest = period - (time.monotonic() - started)
            if rest > 0 and self._stop.wait(rest):
                return

    def _send_edits(self, edits: dict[str, tuple[FloatArray, FloatArray]]) -> None:
        """The loop's scene with these obstacles' poses (name: position, wxyz), swapped in.

        The swap's own version is the one the loop acknowledges (a snapshot read after
        it may already show a swap from elsewhere, which must still be drawn).
        """
        from core.geometry import Scene as _Scene

        try:
            data = copy.deepcopy(self.loop.scene())
            for obs in data.get("obstacles", []):
                if obs.get("name") in edits:
                    p, q = edits[obs["name"]]
                    q = q / (np.linalg.norm(q) or 1.0)
                    obs["position"] = [float(v) for v in p]
                    obs.pop("rpy_deg", None)
                    obs["quat_wxyz"] = [float(v) for v in q]
            self._in_flight = True
            validate_scene(data)  # named-field errors here, as LoopProcess.set_scene does
            done = self.loop.command("set_scene", data)
            version = int(done["scene_version"])
            self._own_versions.add(version)
            # What was sent, not the loop's scene now: a swap from elsewhere may be in
            # already, and it is drawn when its version is seen.
            self.scene = _Scene.from_dict(data)
            self._drawn = data  # the frames show it already (the gizmo moved them)
            self.scene_version = max(self.scene_version, version)
            self.edits_sent += 1
            self.last_edit_error = ""
        except Exception as exc:  # a refused pose leaves the loop's scene as it was
            self.last_edit_error = str(exc)
        finally:
            self._in_flight = False

    def _follow_scene(self, version: int) -> None:
        """A scene set elsewhere (API, another page): redraw it.

        The loop's snapshot that shows a swap's ``scene_version`` arrives a moment
        before the swapped-in scene (which comes with the swap's acknowledgement), so
        the scene is read after a round trip to the loop (a ping, acknowledged after
        the swap was): it is that version's or a newer one, never the one it replaced.
        The version counts as drawn only once its scene was read; a failed read is
        tried again at the next frame. A scene the same as the one drawn is not drawn
        again: the read for one version may already give the next one's scene.
        """
        from core.geometry import Scene as _Scene

        if self._in_flight:
            return  # our own edit's answer is on its way; decide when it is in
        if version in self._own_versions:
            self.scene_version = version
            return
        try:
            self.loop.command("ping")
            data = self.loop.scene()
            scene = _Scene.from_dict(data)
        except (LoopUnavailableError, KeyError, ValueError):
            return
        self.scene_version = version
        if data == self._drawn:
            return  # drawn already (the read after an earlier version's ping was this one)
        with self._build_lock, self.server.atomic():
            self.scene = scene
            self._drawn = data
            self._build_scene()

    # ------------------------------------------------------------ live parts

    def _run(self) -> None:
        """Redraw on a fixed schedule (deadlines, not sleeps after the work).

        A frame that ends past its deadline starts the next at once; more than one
        period behind, the schedule restarts from now rather than bursting.
        """
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay < -self.period_s:
                next_t = time.monotonic()
            elif delay > 0 and self._stop.wait(delay):
                return
            try:
                snap = self.loop.snapshot()
            except LoopUnavailableError:
                continue
            with contextlib.suppress(Exception):  # a bad frame must not end the view
                self.update(snap)

    def update(self, snap: dict[str, Any]) -> None:
        """Redraw the live parts from one snapshot (see :mod:`app.console.loop.engine`).

        One atomic batch per frame; a part is sent only when it changed by more than
        :data:`SEND_TOLERANCE_M` (joint angles by 1e-4 rad); meshes never change here.
        """
        if snap.get("t_s") == self._last_t or not snap.get("components"):
            return
        self._last_t = snap["t_s"]
        version = int(snap.get("scene_version", self.scene_version))
        if version != self.scene_version:
            self._follow_scene(version)
        params = snap["params"]
        delta_f = float(params["delta_f"])
        if delta_f != self._delta_f:
            self._rebuild_shells(delta_f)
        d_max = float(snap.get("d_max_m", 0.1))
        comps = snap["components"]
        sent = self._sent
        with self.server.atomic():
            q = np.asarray(snap["q_measured"], dtype=np.float64)
            if _moved(sent.get("q"), q, 1e-4):
                self.arm_poser.update(q, 1e-4)
                sent["q"] = q
            if snap.get("q_predicted"):
                qp = np.asarray(snap["q_predicted"], dtype=np.float64)
                if _moved(sent.get("qp"), qp, 1e-4):
                    self.ghost_poser.update(qp, 1e-4)
                    sent["qp"] = qp
            positions = np.array([c["position"] for c in comps], dtype=np.float64)
            spreads = np.array([c["spread"] for c in comps], dtype=np.float64)
            radii = np.maximum(threshold(spreads, delta_f), 1e-4)
            if _moved(sent.get("pos"), positions, SEND_TOLERANCE_M):
                self.fields.batched_positions = positions.astype(np.float32)
                sent["pos"] = positions
            if _moved(sent.get("scale"), radii, SEND_TOLERANCE_M):
                self.fields.batched_scales = radii.astype(np.float32)
                sent["scale"] = radii
            rgb = np.array([closeness_rgb(min(c["distance"]), d_max) for c in comps], np.uint8)
            if _moved(sent.get("rgb"), rgb, 0.0):
                self.fields.batched_colors = rgb
                sent["rgb"] = rgb
            arrows = np.zeros((len(comps), 2, 3), dtype=np.float32)
            for i, c in enumerate(comps):
                p = positions[i]
                arrows[i, 0] = p
                arrows[i, 1] = p + FORCE_ARROW_M_PER_UNIT * np.asarray(c["force"]) + [0, 0, 1e-6]
            if _moved(sent.get("arrows"), arrows, SEND_TOLERANCE_M):
                self.arrows.points = arrows
                sent["arrows"] = arrows
            f = np.asarray(snap.get("force_in_base") or [0.0, 0.0, 0.0])
            tip = np.asarray(comps[-1]["segment"][1])
            total = np.array([[tip, tip + FORCE_ARROW_M_PER_UNIT * f + 1e-6]], dtype=np.float32)
            if _moved(sent.get("total"), total, SEND_TOLERANCE_M):
                self.total_arrow.points = total
                sent["total"] = total
        self.frames += 1


def _moved(before: Any, now: FloatArray, tol: float) -> bool:
    """True when ``now`` differs from what was last sent (``before``; None: never sent)."""
    if before is None or np.shape(before) != np.shape(now):
        return True
    return bool(np.max(np.abs(np.asarray(before) - now)) > tol)
