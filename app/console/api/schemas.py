"""Request (``*In``) and response (``*Out``) bodies of the API; SI units throughout.

The request bodies are the contract: every bound and enum a single field has is in
its model (and so in ``/openapi.json``), and the models are strict (no string to
number coercion, no unknown keys), so a body the schema refuses is refused here
with a 422 naming the field (see :mod:`app.console.api.errors`). What JSON Schema
cannot say (a universe's ``min < max``, each mean inside its universe, every rule
naming defined terms, the evaluation-cost budget) is checked after, by the same
validators the loop uses, with the same 422 and field.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    StringConstraints,
    Tag,
    model_validator,
)

from app.console.api.limits import MAX_EVAL_COST, MAX_OVERRIDES
from app.console.loop.engine import MAX_SCENE_OBSTACLES, PARAM_RANGES
from core.fuzzy import MAX_MAGNITUDE, MAX_POINTS, MAX_TERMS, MIN_SIGMA

_STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

Name = Annotated[str, StringConstraints(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")]
"""A term or component name: an identifier."""

OverrideKey = Annotated[str, StringConstraints(pattern=r"^[A-Za-z_][A-Za-z0-9_]*\.[xyz]$")]
"""``<component>.<axis>``, axis x, y or z."""

# A dict keyed by pattern-checked names admits no other key (pydantic refuses them).
_ONLY_NAMED = {"additionalProperties": False}


def _integral(value: Any) -> Any:
    """A JSON number with no fraction is an integer (JSON Schema's ``integer``: 2.0 is one)."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


Integer = Annotated[int, BeforeValidator(_integral)]
"""An integer as JSON Schema counts them (``2`` and ``2.0``); booleans and strings are not."""


class TermIn(BaseModel):
    """One Gaussian membership function."""

    model_config = _STRICT

    mean: float = Field(
        ge=-MAX_MAGNITUDE,
        le=MAX_MAGNITUDE,
        description="centre, in the variable's unit; inside [min, max]",
    )
    sigma: float = Field(
        ge=MIN_SIGMA, le=MAX_MAGNITUDE, description="standard deviation, in the variable's unit"
    )


class VariableIn(BaseModel):
    """A linguistic variable: its universe and its terms."""

    model_config = _STRICT

    min: float = Field(
        ge=-MAX_MAGNITUDE, le=MAX_MAGNITUDE, description="universe lower end (< max); m, m/s or m"
    )
    max: float = Field(ge=-MAX_MAGNITUDE, le=MAX_MAGNITUDE, description="universe upper end")
    points: Integer = Field(
        ge=2,
        le=MAX_POINTS,
        description=(
            "universe samples; the spread's points x rules must also stay within "
            f"the evaluation cost {MAX_EVAL_COST}"
        ),
    )
    terms: dict[Name, TermIn] = Field(
        min_length=1,
        max_length=MAX_TERMS,
        json_schema_extra=_ONLY_NAMED,
        description="term name -> membership function, in order",
    )


class RuleBaseIn(BaseModel):
    """One fuzzy system: Table I and its membership functions (``core.fuzzy``'s JSON form)."""

    model_config = _STRICT

    distance: VariableIn = Field(description="input: distance to the nearest field, m")
    velocity: VariableIn = Field(description="input: speed along the axis, m/s")
    spread: VariableIn = Field(description="output: the spread of the component's field, m")
    rules: dict[Name, dict[Name, Name]] = Field(
        json_schema_extra=_ONLY_NAMED,
        description=(
            "distance term -> velocity term -> spread term; one cell for every "
            "(distance, velocity) pair, naming terms defined above"
        ),
    )

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


class RulesIn(RuleBaseIn):
    """The shared system, optionally with per-(component, axis) overrides."""

    overrides: dict[OverrideKey, RuleBaseIn] | None = Field(
        None,
        max_length=MAX_OVERRIDES,
        json_schema_extra=_ONLY_NAMED,
        description="'<component>.<axis>' -> the system used there instead of the shared one",
    )


# ------------------------------------------------------------------ scenes

_SHAPE_TAGS = ("box", "sphere", "cylinder", "capsule")
_OBSTACLE_TAGS = ("one_shape", "parts")
UNION_TAGS = frozenset((*_SHAPE_TAGS, *_OBSTACLE_TAGS))
"""The union members' tags pydantic puts in an error's location (not JSON keys)."""

Length = Annotated[float, Field(gt=0.0)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Size3 = Annotated[list[Length], Field(min_length=3, max_length=3)]
NonBlank = Annotated[str, StringConstraints(pattern=r"\S")]
"""A string with at least one character that is not white space."""


class BoxIn(BaseModel):
    model_config = _STRICT
    type: Literal["box"]
    size: Size3 = Field(description="edge lengths along local x, y, z, m")


class SphereIn(BaseModel):
    model_config = _STRICT
    type: Literal["sphere"]
    radius: float = Field(gt=0.0, description="m")


class CylinderIn(BaseModel):
    model_config = _STRICT
    type: Literal["cylinder"]
    radius: float = Field(gt=0.0, description="m")
    length: float = Field(gt=0.0, description="along local z, centred on the pose, m")


class CapsuleIn(BaseModel):
    model_config = _STRICT
    type: Literal["capsule"]
    radius: float = Field(gt=0.0, description="m")
    length: float = Field(ge=0.0, description="of the segment along local z (0: a sphere), m")


ShapeIn = Annotated[
    BoxIn | SphereIn | CylinderIn | CapsuleIn,
    Field(discriminator="type", description="a convex primitive (mesh files are not accepted)"),
]

# With rpy_deg, no quat_wxyz (and so the other way round).
_ONE_ROTATION = {"dependentSchemas": {"rpy_deg": {"properties": {"quat_wxyz": False}}}}
_NONZERO = {"anyOf": [{"exclusiveMinimum": 0}, {"exclusiveMaximum": 0}]}
# At least one of the four components is not zero.
_NOT_ZERO_QUAT = {"anyOf": [{"prefixItems": [{}] * k + [_NONZERO]} for k in range(4)]}


# Optional fields below default to None but do not accept null (the scene format has no
# nulls): absent means absent, and the schema says so.


class _Posed(BaseModel):
    """A pose in the base frame: a position and at most one of ``rpy_deg``, ``quat_wxyz``."""

    model_config = ConfigDict(**{**_STRICT, "json_schema_extra": _ONE_ROTATION})

    position: Vec3 = Field(description="m, base frame")
    rpy_deg: Vec3 = Field(
        None, description="roll, pitch, yaw about the fixed base x, y, z axes, degrees"
    )
    quat_wxyz: Annotated[
        list[float], Field(min_length=4, max_length=4, json_schema_extra=_NOT_ZERO_QUAT)
    ] = Field(None, description="orientation quaternion w, x, y, z; any length but zero")

    @model_validator(mode="after")
    def _one_rotation(self) -> _Posed:
        if self.rpy_deg is not None and self.quat_wxyz is not None:
            raise ValueError("give either rpy_deg or quat_wxyz, not both")
        if self.quat_wxyz is not None:
            big = max(abs(x) for x in self.quat_wxyz)
            if big == 0.0:
                raise ValueError("quat_wxyz: must not be all zero")
            q = [x / big for x in self.quat_wxyz]  # scaled first: no underflow
            norm = math.sqrt(sum(x * x for x in q))
            self.quat_wxyz = [x / norm for x in q]
        return self


class PartIn(_Posed):
    """One convex part of a compound obstacle."""

    shape: ShapeIn


class OneShapeObstacleIn(_Posed):
    """An obstacle of one convex shape."""

    name: NonBlank = Field(description="unique in the scene")
    shape: ShapeIn
    sigma_m: float = Field(None, gt=0.0, description="its field's spread, m")


class PartsObstacleIn(BaseModel):
    """A compound obstacle: the union of its convex parts (one force for the object)."""

    model_config = _STRICT

    name: NonBlank = Field(description="unique in the scene")
    parts: list[PartIn] = Field(min_length=1)
    sigma_m: float = Field(None, gt=0.0, description="its field's spread, m")


def _obstacle_kind(value: Any) -> str:
    if isinstance(value, dict):
        return "parts" if "parts" in value else "one_shape"
    return "one_shape" if isinstance(value, OneShapeObstacleIn) else "parts"


ObstacleIn = Annotated[
    Annotated[OneShapeObstacleIn, Tag("one_shape")] | Annotated[PartsObstacleIn, Tag("parts")],
    Discriminator(_obstacle_kind),
]


class WorkspaceIn(BaseModel):
    """The arm guard's box, when the scene gives one (both ends, each coordinate lo < hi)."""

    model_config = ConfigDict(**{**_STRICT, "extra": "allow"})
    __pydantic_extra__: dict[str, float | Annotated[list[float], Field(min_length=1)]]

    lo_m: Vec3 = Field(None, description="lower corner, m, base frame")
    hi_m: Vec3 = Field(None, description="upper corner, m, base frame")


class TaskIn(BaseModel):
    """What the scene's task gives the console and the experiment (other keys kept as is)."""

    model_config = ConfigDict(**{**_STRICT, "extra": "allow"})

    centerline: list[Vec3] = Field(None, min_length=2, description="task path, m")
    areas: dict[str, Vec3] = Field(None, description="area name -> marker position, m")
    workspace: WorkspaceIn = Field(None)


class SceneIn(BaseModel):
    """A scene file's content (:mod:`core.geometry.scene`, JSON form), without meshes.

    Beyond the schema: obstacle names are unique. A quaternion is taken for its
    direction (scaled to unit length).
    """

    model_config = ConfigDict(
        **{**_STRICT},
        json_schema_extra={
            "examples": [
                {
                    "name": "one block",
                    "sigma_default_m": 0.01,
                    "obstacles": [
                        {
                            "name": "block",
                            "shape": {"type": "box", "size": [0.05, 0.05, 0.05]},
                            "position": [0.2, 0.0, 0.025],
                        }
                    ],
                }
            ]
        },
    )

    name: NonBlank
    description: str = Field(None, description="free text")
    sigma_default_m: float = Field(gt=0.0, description="spread of an obstacle's field, m")
    obstacles: list[ObstacleIn] = Field(
        default_factory=list, max_length=MAX_SCENE_OBSTACLES, description="obstacles, in order"
    )
    task: TaskIn = Field(None, description="the task's path, areas and workspace box")

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


class ErrorOut(BaseModel):
    """Why an edit was refused (nothing changed)."""

    field: str = Field(description="the JSON path or parameter name that was wrong")
    reason: str


class RefusedOut(BaseModel):
    detail: ErrorOut


class LoopStatsOut(BaseModel):
    rate_hz: float = Field(description="ticks per second over the last second")
    step_us_p50: float | None = Field(
        description="median step time, microseconds (null: not measured, as in a replay "
        "of a headless trial, which ran on simulated time)"
    )
    step_us_p99: float | None = Field(
        description="99th percentile step time, microseconds (null: not measured)"
    )
    deadline_misses: int = Field(description="ticks that started more than a period late")
    ticks: int = 0
    lateness_us_p50: float = Field(0.0, description="median tick lateness since start, µs")
    lateness_us_p99: float = Field(0.0, description="99th percentile tick lateness since start, µs")
    lateness_us_p99_window: float = Field(
        0.0, description="99th percentile tick lateness over the last second, µs"
    )
    late_1ms_ticks: int = Field(0, description="ticks that started more than 1 ms late")
    late_1ms_pct: float = Field(0.0, description="share of ticks more than 1 ms late, %")
    wait: str = Field(
        "",
        description="how the loop waits between ticks: 'nap' (a short sleep, then a spin to "
        "the deadline) or 'sleep' (sleep, then spin the last loop_spin_us); '' when not a "
        "live loop",
    )


class ComponentOut(BaseModel):
    """One arm component at the predicted t+1 pose (base frame)."""

    name: str
    position: list[float] = Field(description="(3,) segment midpoint, m")
    velocity: list[float] = Field(description="(3,) per-axis velocity, m/s")
    distance: list[float] = Field(description="(3,) per-axis distance to the nearest field, m")
    spread: list[float] = Field(description="(3,) per-axis spread of its field, m")
    force: list[float] = Field(description="(3,) eq. 5 force, dimensionless")
    segment: list[list[float]] = Field(description="(2, 3) capsule end points, m")
    radius: float = Field(description="capsule radius, m")


class DeviceOut(BaseModel):
    name: str
    kind: str
    state: str
    detail: str = ""
    rates_hz: dict[str, float] = Field(
        default_factory=dict, description="measured rates, e.g. exchange or servo, Hz"
    )


class StateOut(BaseModel):
    """The latest state of the loop."""

    model_config = ConfigDict(extra="allow")

    status: Literal["running", "estopped", "faulted"]
    fault: str = ""
    method: Literal["dynamic", "static"]
    rules_version: int
    params: dict[str, float]
    loop: LoopStatsOut
    components: list[ComponentOut]
    device_force: list[float] = Field(description="(3,) force sent to the device, N, device frame")
    device_position: list[float] = Field(description="(3,) grip position, m, device frame")
    devices: list[DeviceOut]
    t_s: float
    fault_t_s: float | None = Field(None, description="loop time of the latest fault, s")
    fault_log: list[dict[str, Any]] = Field(
        default_factory=list, description="recent faults, newest last, with their reasons"
    )
    safety: dict[str, Any] = Field(
        default_factory=dict,
        description="watchdog and force-shaping state: overruns, reading ages, fade, k_max",
    )


class StartupOut(BaseModel):
    """What the loop process reports before it runs."""

    phase: Literal["importing", "assembling", "compiling"]
    what: str = Field(description="what is being imported, assembled or compiled")
    kernel: str = Field("", description="the compiled function being compiled now, if any")
    compiled: int = Field(description="kernels compiled so far (none when all came from cache)")
    elapsed_s: float = Field(description="seconds since the loop process was started")
    estop_pending: bool


class StartingOut(BaseModel):
    """The state before the loop runs: the first start after an install compiles kernels."""

    status: Literal["starting"]
    starting: str = Field(description="what the loop is doing, in words")
    startup: StartupOut
    estop_pending: bool = Field(
        description="an emergency stop was taken: the loop's first tick is already stopped"
    )
    device_force: list[float] = Field(description="(3,) zero: no force is sent while starting")


AnyStateOut = Annotated[StateOut | StartingOut, Field(discriminator="status")]
"""The loop's state, running (or stopped, faulted) or still starting."""


def _ranged(name: str, description: str) -> Any:
    """An optional number bounded as the loop's :data:`PARAM_RANGES` bounds ``name``."""
    lo, hi, lo_open, hi_open = PARAM_RANGES[name]
    bounds = {"gt" if lo_open else "ge": lo, "lt" if hi_open else "le": hi}
    left, right = "(" if lo_open else "[", ")" if hi_open else "]"
    return Field(None, description=f"{description}, in {left}{lo:g}, {hi:g}{right}", **bounds)


class MethodIn(BaseModel):
    model_config = _STRICT

    method: Literal["dynamic", "static"]
    static_sigma_m: float | None = _ranged("static_sigma_m", "the static spread, m")


class MethodOut(BaseModel):
    method: Literal["dynamic", "static"]
    static_sigma_m: float


class ParamsIn(BaseModel):
    """Any subset of the tunables (null or absent: unchanged; ``{}`` changes nothing)."""

    model_config = _STRICT

    delta_f: float | None = _ranged("delta_f", "eq. 2 force threshold δF")
    gain: float | None = _ranged("gain", "force gain")
    weight_floor_mps: float | None = _ranged("weight_floor_mps", "eq. 6 weight floor, m/s")
    force_floor: float | None = _ranged("force_floor", "overlap floor")
    newtons_per_unit: float | None = _ranged("newtons_per_unit", "N per unit aggregated force")
    force_limit_n: float | None = _ranged("force_limit_n", "device force limit, N")
    static_sigma_m: float | None = _ranged("static_sigma_m", "static method's spread, m")

    def given(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


class ParamsOut(BaseModel):
    delta_f: float
    gain: float
    weight_floor_mps: float
    force_floor: float
    newtons_per_unit: float
    force_limit_n: float
    static_sigma_m: float


class StatusOut(BaseModel):
    status: Literal["running", "estopped", "faulted", "starting"]
    fault: str = Field("", description="why the loop is faulted, if it is")
    refused: str = Field("", description="why a reset was refused (its cause is still present)")
    estop_pending: bool = Field(
        False, description="an emergency stop taken while starting: the loop starts stopped"
    )
