"""The fuzzy spread generator (paper Section III.B, Table I; MODEL.md section 6).

A Mamdani system with two inputs, the per-axis distance to the nearest obstacle
field ``distance`` (metres) and the axis speed ``velocity`` (metres/second), and
one output, the component's field spread ``spread`` (metres).

* :class:`RuleBase` is the system as data: universes, Gaussian terms and the
  rule table (one output term for every distance term x velocity term). Its JSON
  form is::

      {"distance": {"min": 0.0, "max": 0.1, "points": 101,
                    "terms": {"very_low": {"mean": 0.0, "sigma": 0.005}, ...}},
       "velocity": {...}, "spread": {...},
       "rules": {"very_low": {"low": "medium_low", ...}, ...}}

* :func:`reference` builds the same system in scikit-fuzzy (the oracle).
* :class:`SpreadModel` compiles a rule base into lookup tables and evaluates
  batches with scikit-fuzzy's exact arithmetic, fast enough for a 1 kHz loop.
* :class:`SpreadSystems` maps (component, axis) to a model, one shared by default.

Semantics (scikit-fuzzy 0.5.0's control API, reproduced to ~1e-15):

1. Each universe is ``np.linspace(min, max, points)``; each term's membership
   function is ``gaussmf`` sampled on it.
2. Inputs are clipped to their universe; memberships are read from the sampled
   functions by linear interpolation (``np.interp``).
3. A rule fires with ``min(mu_distance, mu_velocity)``; each output term is cut
   at the max of the firings of its rules (min implication, max aggregation).
4. The aggregated set is ``max_term min(cut, mf)`` on the output universe refined
   with every cut term's crossings of its cut level (``_interp_universe_fast``);
   the result is the centroid of its piecewise-linear interpolant, with the area
   floored at machine epsilon as ``skfuzzy.defuzzify.centroid`` does.

Choices where scikit-fuzzy has none (documented contract):

* **No rule fires** (every cut is zero, which happens only for very narrow terms
  or sparse custom tables): scikit-fuzzy raises or drops the output. Here the
  spread is :attr:`SpreadModel.fallback_m`, the midpoint of the spread universe.
* **NaN input** reads as the top of its universe (``np.fmin`` semantics): far
  for distance, fast for velocity, i.e. the more cautious, larger field.
  ``+inf``/``-inf`` clip to the bounds as any out-of-range value does.
* **Term means must lie inside their universe** (inclusive): inputs are clipped
  to the universe, so a term centred outside it could never fire fully, and the
  output's centroid can only move inside the universe anyway. Shoulders are made
  by putting the mean on a bound.
* Term, variable and rule names are identifiers (``[A-Za-z_][A-Za-z0-9_]*``) so
  that they survive MATLAB ``.fis`` and fuzzylite files unchanged.
* Limits: at most :data:`MAX_TERMS` terms per variable and :data:`MAX_POINTS`
  universe points.

Two kernels compute the same thing: a vectorised numpy one (always available)
and, where ``numba`` is installed, a compiled loop (``backend="numba"``), which is
what meets the 1 kHz budget. ``backend="auto"`` picks numba when importable.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.jit import compile_kernel, numba_module

FloatArray: TypeAlias = NDArray[np.float64]
IntArray: TypeAlias = NDArray[np.intp]
Backend: TypeAlias = Literal["auto", "numpy", "numba"]

#: The three variables of the system, in file order.
VARIABLES: tuple[str, str, str] = ("distance", "velocity", "spread")
#: Axis names used by per-axis overrides, in array column order.
AXES: tuple[str, str, str] = ("x", "y", "z")
#: Safety caps on the size of one rule base (a user-edited file must not stall the loop).
MAX_TERMS = 16
MAX_POINTS = 10_001

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_DEFAULT_PATH = Path(__file__).resolve().parent / "data" / "rules_default.json"
_EPS = float(np.finfo(np.float64).eps)


class RuleBaseError(ValueError):
    """An invalid rule base; the message starts with the JSON path of the offending field."""


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Term:
    """A Gaussian fuzzy term ``exp(-(x - mean)^2 / (2 sigma^2))``, in its variable's unit."""

    mean: float
    sigma: float


@dataclass(frozen=True)
class Variable:
    """A fuzzy variable: universe ``linspace(min, max, points)`` and ordered named terms.

    Attributes:
        min: lower bound of the universe (variable's unit: m or m/s).
        max: upper bound, > ``min``.
        points: number of universe samples, 2..MAX_POINTS.
        names: term names, in file order.
        terms: the terms, aligned with ``names``.
    """

    min: float
    max: float
    points: int
    names: tuple[str, ...]
    terms: tuple[Term, ...]

    def term(self, name: str) -> Term:
        """The term called ``name`` (KeyError if absent)."""
        if name not in self.names:
            raise KeyError(name)
        return self.terms[self.names.index(name)]

    def universe(self) -> FloatArray:
        """The sampled universe, shape (points,), exactly as scikit-fuzzy is given it."""
        return np.linspace(self.min, self.max, self.points)

    def memberships(self) -> FloatArray:
        """Sampled membership functions, shape (n_terms, points), skfuzzy's ``gaussmf``."""
        u = self.universe()
        rows = [np.exp(-((u - t.mean) ** 2.0) / (2 * t.sigma**2.0)) for t in self.terms]
        return np.asarray(np.stack(rows), dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        """JSON form: ``{"min", "max", "points", "terms": {name: {"mean", "sigma"}}}``."""
        return {
            "min": self.min,
            "max": self.max,
            "points": self.points,
            "terms": {
                n: {"mean": t.mean, "sigma": t.sigma}
                for n, t in zip(self.names, self.terms, strict=True)
            },
        }


@dataclass(frozen=True)
class RuleBase:
    """The whole Mamdani system as immutable data (see the module docstring for JSON).

    Attributes:
        distance: input 1, metres.
        velocity: input 2, metres/second.
        spread: output, metres.
        table: ``table[i][j]`` is the index into ``spread.names`` of the output term
            for distance term ``i`` and velocity term ``j``.
    """

    distance: Variable
    velocity: Variable
    spread: Variable
    table: tuple[tuple[int, ...], ...]

    # ----------------------------------------------------------- construction

    @classmethod
    def default(cls) -> RuleBase:
        """Table I with the default membership functions of ``core/data/rules_default.json``."""
        return cls.load(_DEFAULT_PATH)

    @classmethod
    def load(cls, path: str | Path) -> RuleBase:
        """Read and validate a JSON rule base file (duplicate keys are rejected)."""
        return cls.from_json(Path(path).read_text(encoding="utf-8"))

    @classmethod
    def from_json(cls, text: str) -> RuleBase:
        """Parse and validate the JSON form; duplicate keys are an error, not last-wins."""
        return cls.from_dict(parse_json(text))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, path: str = "") -> RuleBase:
        """Validate ``data`` (the JSON form) and build the rule base.

        Args:
            data: the JSON form, as parsed.
            path: prefix for error paths (used for nested rule bases, e.g. overrides).

        Raises:
            RuleBaseError: with a message ``"<json.path>: <reason>"``.
        """
        _check_mapping(data, path or "<root>")
        _check_keys(data, {"distance", "velocity", "spread", "rules"}, path, required=True)
        variables = [_variable_from_dict(data[name], _join(path, name)) for name in VARIABLES]
        distance, velocity, spread = variables
        table = _table_from_dict(data["rules"], _join(path, "rules"), distance, velocity, spread)
        return cls(distance=distance, velocity=velocity, spread=spread, table=table)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (plain dicts, floats and ints); ``from_dict`` round-trips it."""
        out: dict[str, Any] = {name: getattr(self, name).to_dict() for name in VARIABLES}
        out["rules"] = {
            dn: {
                vn: self.spread.names[self.table[i][j]] for j, vn in enumerate(self.velocity.names)
            }
            for i, dn in enumerate(self.distance.names)
        }
        return out

    def to_json(self) -> str:
        """Pretty JSON text of :meth:`to_dict` (floats written with ``repr``, lossless)."""
        return json.dumps(self.to_dict(), indent=2) + "\n"

    def rules(self) -> list[tuple[str, str, str]]:
        """The table as ``(distance_term, velocity_term, spread_term)`` rows, row-major."""
        return [
            (dn, vn, self.spread.names[self.table[i][j]])
            for i, dn in enumerate(self.distance.names)
            for j, vn in enumerate(self.velocity.names)
        ]

    def format_table(self) -> str:
        """A plain-text rendering of the rule table (distance rows, velocity columns)."""
        head = ["distance \\ velocity", *self.velocity.names]
        rows = [
            [dn, *(self.spread.names[k] for k in self.table[i])]
            for i, dn in enumerate(self.distance.names)
        ]
        widths = [max(len(r[c]) for r in [head, *rows]) for c in range(len(head))]
        lines = [
            "  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip()
            for r in [head, *rows]
        ]
        lines.insert(1, "  ".join("-" * w for w in widths))
        return "\n".join(lines)


# ------------------------------------------------------------------ validation


class _DupDict(dict[str, Any]):
    """A JSON object that remembers keys that appeared more than once."""

    duplicates: tuple[str, ...] = ()


def _pairs_hook(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = _DupDict()
    dups: list[str] = []
    for k, v in pairs:
        if k in out:
            dups.append(k)
        out[k] = v
    out.duplicates = tuple(dups)
    return out


def parse_json(text: str) -> dict[str, Any]:
    """Parse JSON text, keeping duplicate-key information for validation.

    Raises:
        RuleBaseError: if the text is not JSON or not an object.
    """
    try:
        data = json.loads(text, object_pairs_hook=_pairs_hook)
    except json.JSONDecodeError as exc:
        raise RuleBaseError(
            f"<root>: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})"
        ) from exc
    if not isinstance(data, dict):
        raise RuleBaseError(f"<root>: must be a JSON object (got {type(data).__name__})")
    return data


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _check_mapping(value: Any, path: str) -> None:
    if not isinstance(value, Mapping):
        raise RuleBaseError(f"{path}: must be an object (got {type(value).__name__})")
    dups = getattr(value, "duplicates", ())
    if dups:
        raise RuleBaseError(f"{path}: duplicate name {dups[0]!r}")


def _check_keys(data: Mapping[str, Any], allowed: set[str], path: str, *, required: bool) -> None:
    for key in data:
        if key not in allowed:
            raise RuleBaseError(
                f"{_join(path, str(key))}: unknown key (allowed: {', '.join(sorted(allowed))})"
            )
    if required:
        for key in sorted(allowed):
            if key not in data:
                raise RuleBaseError(f"{_join(path, key)}: missing")


def _number(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RuleBaseError(f"{path}: must be a number (got {value!r})")
    out = float(value)
    if not math.isfinite(out):
        raise RuleBaseError(f"{path}: must be finite (got {value!r})")
    return out


def _name(value: Any, path: str) -> str:
    if not isinstance(value, str) or not _NAME_RE.match(value):
        raise RuleBaseError(f"{path}: must be an identifier [A-Za-z_][A-Za-z0-9_]* (got {value!r})")
    return value


def _variable_from_dict(data: Any, path: str) -> Variable:
    _check_mapping(data, path)
    _check_keys(data, {"min", "max", "points", "terms"}, path, required=True)
    lo = _number(data["min"], _join(path, "min"))
    hi = _number(data["max"], _join(path, "max"))
    if not lo < hi:
        raise RuleBaseError(f"{_join(path, 'min')}: must be < max (got min={lo!r}, max={hi!r})")
    points = data["points"]
    p_path = _join(path, "points")
    if isinstance(points, bool) or not isinstance(points, int):
        raise RuleBaseError(f"{p_path}: must be an integer (got {points!r})")
    if points < 2:
        raise RuleBaseError(f"{p_path}: must be >= 2 (got {points})")
    if points > MAX_POINTS:
        raise RuleBaseError(f"{p_path}: must be <= {MAX_POINTS} (got {points})")
    terms_data = data["terms"]
    t_path = _join(path, "terms")
    _check_mapping(terms_data, t_path)
    if not terms_data:
        raise RuleBaseError(f"{t_path}: must have at least one term")
    if len(terms_data) > MAX_TERMS:
        raise RuleBaseError(f"{t_path}: at most {MAX_TERMS} terms (got {len(terms_data)})")
    names: list[str] = []
    terms: list[Term] = []
    for raw_name, raw_term in terms_data.items():
        name = _name(raw_name, _join(t_path, str(raw_name)))
        tp = _join(t_path, name)
        _check_mapping(raw_term, tp)
        _check_keys(raw_term, {"mean", "sigma"}, tp, required=True)
        mean = _number(raw_term["mean"], _join(tp, "mean"))
        sigma = _number(raw_term["sigma"], _join(tp, "sigma"))
        if sigma <= 0.0:
            raise RuleBaseError(f"{_join(tp, 'sigma')}: must be > 0 (got {raw_term['sigma']!r})")
        if not lo <= mean <= hi:
            raise RuleBaseError(
                f"{_join(tp, 'mean')}: must lie in the universe [{lo!r}, {hi!r}] (got {mean!r})"
            )
        names.append(name)
        terms.append(Term(mean=mean, sigma=sigma))
    return Variable(min=lo, max=hi, points=points, names=tuple(names), terms=tuple(terms))


def _table_from_dict(
    data: Any, path: str, distance: Variable, velocity: Variable, spread: Variable
) -> tuple[tuple[int, ...], ...]:
    _check_mapping(data, path)
    for key in data:
        if key not in distance.names:
            raise RuleBaseError(
                f"{_join(path, str(key))}: unknown distance term "
                f"(known: {', '.join(distance.names)})"
            )
    table: list[tuple[int, ...]] = []
    for dn in distance.names:
        row_path = _join(path, dn)
        if dn not in data:
            raise RuleBaseError(f"{row_path}: missing row for distance term {dn!r}")
        row = data[dn]
        _check_mapping(row, row_path)
        for key in row:
            if key not in velocity.names:
                raise RuleBaseError(
                    f"{_join(row_path, str(key))}: unknown velocity term "
                    f"(known: {', '.join(velocity.names)})"
                )
        cells: list[int] = []
        for vn in velocity.names:
            cell_path = _join(row_path, vn)
            if vn not in row:
                raise RuleBaseError(f"{cell_path}: missing rule for ({dn}, {vn})")
            out = row[vn]
            if not isinstance(out, str) or out not in spread.names:
                raise RuleBaseError(
                    f"{cell_path}: unknown spread term {out!r} (known: {', '.join(spread.names)})"
                )
            cells.append(spread.names.index(out))
        table.append(tuple(cells))
    return tuple(table)


# ------------------------------------------------------------------- reference


def reference(rule_base: RuleBase) -> Any:
    """The scikit-fuzzy ``ControlSystem`` of ``rule_base``: the oracle for tests and benchmarks.

    Gaussian MFs on ``linspace`` universes, one rule per table cell
    (``distance[i] & velocity[j] -> spread[k]``, i.e. min AND), max aggregation,
    centroid defuzzification. Output terms that no rule uses are left out: in
    scikit-fuzzy's scalar mode they are skipped anyway, and its array mode fails
    on them, so leaving them out changes no result.

    Returns:
        ``skfuzzy.control.ControlSystem`` with antecedents ``distance``, ``velocity``
        and consequent ``spread``.
    """
    from skfuzzy import control as ctrl
    from skfuzzy import membership

    def variable(kind: Any, name: str, var: Variable, used: Iterable[int] | None = None) -> Any:
        fv = kind(var.universe(), name)
        keep = set(range(len(var.names))) if used is None else set(used)
        for k, (tn, t) in enumerate(zip(var.names, var.terms, strict=True)):
            if k in keep:
                fv[tn] = membership.gaussmf(fv.universe, t.mean, t.sigma)
        return fv

    d = variable(ctrl.Antecedent, "distance", rule_base.distance)
    v = variable(ctrl.Antecedent, "velocity", rule_base.velocity)
    used = {k for row in rule_base.table for k in row}
    s = variable(ctrl.Consequent, "spread", rule_base.spread, used)
    rules = [
        ctrl.Rule(d[dn] & v[vn], s[sn], label=f"{dn}__{vn}") for dn, vn, sn in rule_base.rules()
    ]
    return ctrl.ControlSystem(rules)


def reference_spread(system: Any, distance_m: ArrayLike, velocity_mps: ArrayLike) -> FloatArray:
    """Evaluate a :func:`reference` system with scikit-fuzzy's array compute.

    Args:
        system: a ``ControlSystem`` from :func:`reference`.
        distance_m: distances, metres, any shape.
        velocity_mps: speeds, m/s, same shape.

    Returns:
        Spreads, metres, the inputs' shape; NaN where no rule fires (scikit-fuzzy
        raises there; those elements are recomputed one by one to find them).
    """
    from skfuzzy import control as ctrl

    d = np.asarray(distance_m, dtype=np.float64)
    v = np.asarray(velocity_mps, dtype=np.float64)
    shape = np.broadcast_shapes(d.shape, v.shape)
    d_flat = np.broadcast_to(d, shape).ravel().copy()
    v_flat = np.broadcast_to(v, shape).ravel().copy()
    with warnings.catch_warnings():
        # scikit-fuzzy 0.5.0 calls np.maximum(a, b, out) positionally (deprecated in numpy 2.4).
        warnings.filterwarnings(
            "ignore",
            message="Passing more than 2 positional arguments to np.maximum",
            category=DeprecationWarning,
        )
        sim = ctrl.ControlSystemSimulation(system)
        try:
            sim.input["distance"] = d_flat
            sim.input["velocity"] = v_flat
            sim.compute()
            out = np.asarray(sim.output["spread"], dtype=np.float64).reshape(-1)
        except Exception:  # scikit-fuzzy's empty-membership error: find the elements one by one
            out = np.empty(d_flat.shape)
            for i in range(d_flat.size):
                one = ctrl.ControlSystemSimulation(system)
                one.input["distance"] = float(d_flat[i])
                one.input["velocity"] = float(v_flat[i])
                one.compute()
                out[i] = float(one.output.get("spread", np.nan))
    return out.reshape(shape)


# -------------------------------------------------------------------- compiled


@dataclass(frozen=True)
class _InputTables:
    """One input variable compiled for interpolation (N universe points, T terms)."""

    lo: float
    hi: float
    u: FloatArray  # (N,) universe
    # (N, 2, T): [k, 0] = mf at u[k], [k, 1] = slope on interval k; row N - 1 has slope 0
    # so that x == u[-1] reads mf[-1] exactly, as np.interp does (no cancellation).
    tab: FloatArray


@dataclass(frozen=True)
class _Compiled:
    """Everything the kernels need, as arrays (see :class:`SpreadModel`)."""

    d: _InputTables
    v: _InputTables
    rule_out: IntArray  # (Td * Tv,) output term index of each rule, row-major
    mask: FloatArray  # (To, Td * Tv) 1.0 where the rule feeds the term
    u: FloatArray  # (No,) output universe
    mf: FloatArray  # (To, No) output memberships
    tab: FloatArray  # (No - 1, 2, To) mf and slope per interval, for interpolation
    inv_dx: FloatArray  # (No - 1,) 1 / interval width
    weights: FloatArray  # (No, 2) trapezoid area and moment weights of each universe sample
    cross: FloatArray  # (2 * To * No, 4) crossing tables: (x0, mf0, dx, dmf)
    cross_k: IntArray  # (2 * To * No,) interval of each crossing table row
    fallback: float


def _compile_input(var: Variable) -> _InputTables:
    u = var.universe()
    mf = var.memberships()
    slope = np.zeros_like(mf)
    slope[:, :-1] = (mf[:, 1:] - mf[:, :-1]) / (u[1:] - u[:-1])
    tab = np.ascontiguousarray(np.stack([mf.T, slope.T], axis=1))
    return _InputTables(var.min, var.max, u, tab)


def _check_unimodal(mf: FloatArray, var: Variable, path: str) -> None:
    # The crossing search assumes each sampled MF rises then falls (true for a
    # sampled Gaussian); guard it, since a violated assumption would be silent.
    for name, row in zip(var.names, mf, strict=True):
        peak = int(np.argmax(row))
        if np.any(np.diff(row[: peak + 1]) < 0) or np.any(np.diff(row[peak:]) > 0):
            raise RuleBaseError(f"{path}.terms.{name}: sampled membership function is not unimodal")


def _compile(rb: RuleBase) -> _Compiled:
    out = rb.spread
    u = out.universe()
    mf = out.memberships()
    _check_unimodal(mf, out, "spread")
    n_out, n = mf.shape
    dx = np.diff(u)
    slope = (mf[:, 1:] - mf[:, :-1]) / dx
    tab = np.ascontiguousarray(np.stack([mf[:, :-1].T, slope.T], axis=1))
    # Trapezoid area and first moment of a piecewise-linear function are linear in
    # its samples: area = sum 0.5 dx (y0 + y1); moment = sum dx^2 (y0 + 2 y1) / 6 + u0 * area.
    w = np.zeros((n, 2))
    w[:-1, 0] += 0.5 * dx
    w[1:, 0] += 0.5 * dx
    w[:-1, 1] += dx**2 / 6.0 + 0.5 * u[:-1] * dx
    w[1:, 1] += dx**2 / 3.0 + 0.5 * u[:-1] * dx
    # Crossing tables. Rising crossing, indexed by L = first sample >= cut: it lies in
    # interval L - 1. Falling, indexed by F = samples after the last one >= cut: the
    # interval is R = n - 1 - F. Row 0 of each is a pad (no crossing) that yields the
    # point u[0] in interval 0, where the correction term is exactly zero.
    # Columns (x0, mf0, dx, dmf): q = x0 + (cut - mf0) * dx / dmf, in skfuzzy's order of
    # operations (dividing last keeps it finite when dmf is denormal). Pads: dx 0, dmf 1.
    dmf = mf[:, 1:] - mf[:, :-1]
    rise = np.zeros((n_out, n, 4))
    rise_k = np.zeros((n_out, n), dtype=np.intp)
    rise[:, 0, 0] = u[0]
    rise[:, 0, 3] = 1.0
    rise[:, 1:, 0] = u[:-1]
    rise[:, 1:, 1] = mf[:, :-1]
    rise[:, 1:, 2] = dx
    rise[:, 1:, 3] = np.where(dmf != 0.0, dmf, 1.0)
    rise_k[:, 1:] = np.arange(n - 1)
    fall = np.zeros((n_out, n, 4))
    fall_k = np.zeros((n_out, n), dtype=np.intp)
    fall[:, 0, 0] = u[0]
    fall[:, 0, 3] = 1.0
    r_idx = n - 1 - np.arange(1, n)  # interval R for F = 1..n-1
    fall[:, 1:, 0] = u[r_idx]
    fall[:, 1:, 1] = mf[:, r_idx]
    fall[:, 1:, 2] = dx[r_idx]
    fall[:, 1:, 3] = rise[:, 1:, 3][:, r_idx]
    fall_k[:, 1:] = r_idx
    cross = np.concatenate([rise.reshape(-1, 4), fall.reshape(-1, 4)])
    cross_k = np.concatenate([rise_k.reshape(-1), fall_k.reshape(-1)])
    rule_out = np.asarray([k for row in rb.table for k in row], dtype=np.intp)
    mask = (rule_out[None, :] == np.arange(n_out)[:, None]).astype(np.float64)
    return _Compiled(
        d=_compile_input(rb.distance),
        v=_compile_input(rb.velocity),
        rule_out=rule_out,
        mask=mask,
        u=u,
        mf=mf,
        tab=tab,
        inv_dx=1.0 / dx,
        weights=w,
        cross=np.ascontiguousarray(cross),
        cross_k=np.ascontiguousarray(cross_k),
        fallback=0.5 * (out.min + out.max),
    )


def _memberships(t: _InputTables, x: FloatArray) -> FloatArray:
    """Clip (NaN -> top) and interpolate sampled MFs at x (B,) -> (B, T)."""
    x = np.fmax(np.fmin(x, t.hi), t.lo)
    # The same interval as np.interp's search: u[j] <= x < u[j + 1], j = N - 1 at the top.
    j = np.searchsorted(t.u, x, side="right") - 1
    g = t.tab[j]
    return np.asarray(g[:, 0] + g[:, 1] * (x - t.u[j])[:, None], dtype=np.float64)


def _spread_numpy(c: _Compiled, d: FloatArray, v: FloatArray) -> FloatArray:
    """Vectorised kernel: d, v (B,) -> spreads (B,).

    The refined-universe centroid is computed without building the refined
    universe: the interpolant through the refined points equals the one through
    the plain universe plus one hat function per inserted crossing q, with height
    ``y(q) - f_U(q)`` and support from q's left to right neighbour in the refined
    set. Area and moment of a hat are closed-form, so only the <= 2 crossings per
    output term need sorting.
    """
    b = d.shape[0]
    n_out, n = c.mf.shape
    mu_d = _memberships(c.d, d)
    mu_v = _memberships(c.v, v)
    fire = np.minimum(mu_d[:, :, None], mu_v[:, None, :]).reshape(b, 1, -1)
    cuts = (fire * c.mask).max(axis=2)  # (B, To)
    cut3 = cuts[:, :, None]
    y_u = np.minimum(cut3, c.mf).max(axis=1)  # (B, No) aggregated set on the universe
    am = y_u @ c.weights  # (B, 2) area and moment on the plain universe
    ge = c.mf >= cut3
    first = ge.argmax(axis=2)
    after = ge[:, :, ::-1].argmax(axis=2)
    offs = np.arange(n_out) * n
    idx = np.concatenate([first + offs, after + (offs + n_out * n)], axis=1)  # (B, 2To)
    tab = c.cross[idx]
    q = (
        tab[..., 0]
        + (np.concatenate([cuts, cuts], axis=1) - tab[..., 1]) * tab[..., 2] / tab[..., 3]
    )
    kk = c.cross_k[idx]
    # Flat indexing: np.take_along_axis costs ~5 us per call at these sizes.
    order = np.argsort(q, axis=1) + (np.arange(b) * (2 * n_out))[:, None]
    q = q.reshape(-1)[order]
    kk = kk.reshape(-1)[order]
    u_l = c.u[kk]
    u_r = c.u[kk + 1]
    left = u_l.copy()
    np.maximum(u_l[:, 1:], q[:, :-1], out=left[:, 1:])
    right = u_r.copy()
    np.minimum(u_r[:, :-1], q[:, 1:], out=right[:, :-1])
    t = q - u_l
    g = c.tab[kk]  # (B, 2To, 2, To)
    y_q = np.minimum(g[:, :, 0, :] + g[:, :, 1, :] * t[:, :, None], cuts[:, None, :]).max(axis=2)
    flat = kk + (np.arange(b) * n)[:, None]
    y_flat = y_u.reshape(-1)
    y0 = y_flat[flat]
    y1 = y_flat[flat + 1]
    e_half = (y_q - (y0 + (y1 - y0) * (t * c.inv_dx[kk]))) * (right - left) * 0.5
    area = am[:, 0] + e_half.sum(axis=1)
    moment = am[:, 1] + (e_half * (left + q + right)).sum(axis=1) / 3.0
    return np.asarray(
        np.where(area > 0.0, moment / np.fmax(area, _EPS), c.fallback), dtype=np.float64
    )


# numba kernel, compiled once per process on first use (never inside the loop: the
# SpreadModel constructor triggers it).
_NUMBA_KERNEL: Callable[..., None] | None = None
_NUMBA_TRIED = False


def numba_available() -> bool:
    """True if the numba kernel can be used (numba importable and compiled)."""
    return _numba_kernel() is not None


def _numba_kernel() -> Callable[..., None] | None:
    global _NUMBA_KERNEL, _NUMBA_TRIED
    if _NUMBA_TRIED:
        return _NUMBA_KERNEL
    _NUMBA_TRIED = True
    if numba_module() is None:
        return None
    global _interval
    _interval = compile_kernel(_interval_py)
    kernel: Callable[..., None] = compile_kernel(_kernel_loop)
    _NUMBA_KERNEL = kernel
    return kernel


def loop_kernel() -> Callable[..., None]:
    """The spread kernel ``(d, v, *SpreadModel.kernel_args, out) -> None`` (12 tables).

    Compiled when numba is available (else the same function in Python); ``d`` and
    ``v`` are (B,) float64 inputs and ``out`` the (B,) spreads it writes.
    """
    kernel = _numba_kernel()
    return _kernel_loop if kernel is None else kernel


def _interval_py(u: FloatArray, x: float, lim: FloatArray) -> int:  # pragma: no cover - compiled
    """Index j with u[j] <= x < u[j + 1] (N - 1 at the top), as np.interp's search finds it.

    A guess from the uniform step (``lim`` = lo, hi, 1 / step), corrected to exact.
    """
    n: int = u.shape[0]
    j: int = min(max(int((x - lim[0]) * lim[2]), 0), n - 1)
    while j < n - 1 and u[j + 1] <= x:
        j += 1
    while j > 0 and u[j] > x:
        j -= 1
    return j


_interval: Callable[..., int] = _interval_py


def _kernel_loop(
    d: FloatArray,
    v: FloatArray,
    d_lim: FloatArray,
    d_tab: FloatArray,
    d_u: FloatArray,
    v_lim: FloatArray,
    v_tab: FloatArray,
    v_u: FloatArray,
    rule_out: IntArray,
    u: FloatArray,
    mf: FloatArray,
    tab: FloatArray,
    fallback: float,
    peak: IntArray,
    out: FloatArray,
) -> None:  # pragma: no cover - runs compiled; parity-tested through SpreadModel
    """Loop kernel (numba): skfuzzy's algorithm literally, per input.

    ``*_lim`` = (lo, hi, 1 / step); ``peak`` (To,) is the sample index of each output
    term's maximum. The first and last samples at or above a term's cut are found by
    bisection on either side of its peak (the sampled terms rise then fall, checked
    at compile time, so this finds what a scan would). Crossings are found per term,
    sorted by (interval, position), and merged into a walk over the universe that
    accumulates trapezoid area and moment.
    """
    n_td = d_tab.shape[2]
    n_tv = v_tab.shape[2]
    n_to, n = mf.shape
    mu_d = np.empty(n_td)
    mu_v = np.empty(n_tv)
    cuts = np.empty(n_to)
    cq = np.empty(2 * n_to)
    ck = np.empty(2 * n_to, dtype=np.int64)
    for b in range(d.shape[0]):
        x = min(d[b], d_lim[1]) if not np.isnan(d[b]) else d_lim[1]
        x = max(x, d_lim[0])
        j = _interval(d_u, x, d_lim)
        for i in range(n_td):
            mu_d[i] = d_tab[j, 0, i] + d_tab[j, 1, i] * (x - d_u[j])
        x = min(v[b], v_lim[1]) if not np.isnan(v[b]) else v_lim[1]
        x = max(x, v_lim[0])
        j = _interval(v_u, x, v_lim)
        for i in range(n_tv):
            mu_v[i] = v_tab[j, 0, i] + v_tab[j, 1, i] * (x - v_u[j])
        cuts[:] = 0.0
        for i in range(n_td):
            for k in range(n_tv):
                w = min(mu_d[i], mu_v[k])
                o = rule_out[i * n_tv + k]
                if w > cuts[o]:
                    cuts[o] = w
        nc = 0
        for o in range(n_to):
            c = cuts[o]
            if c <= 0.0:
                continue
            p = peak[o]
            if mf[o, p] < c:
                continue
            lo = 0
            hi = p
            while lo < hi:
                mid = (lo + hi) // 2
                if mf[o, mid] >= c:
                    hi = mid
                else:
                    lo = mid + 1
            first = lo
            lo = p
            hi = n - 1
            while lo < hi:
                mid = (lo + hi + 1) // 2
                if mf[o, mid] >= c:
                    lo = mid
                else:
                    hi = mid - 1
            last = lo
            if first > 0:
                k = first - 1
                cq[nc] = u[k] + (c - mf[o, k]) * (u[k + 1] - u[k]) / (mf[o, k + 1] - mf[o, k])
                ck[nc] = k
                nc += 1
            if last < n - 1:
                k = last
                cq[nc] = u[k] + (c - mf[o, k]) * (u[k + 1] - u[k]) / (mf[o, k + 1] - mf[o, k])
                ck[nc] = k
                nc += 1
        # insertion sort by (interval, position); nc <= 2 * n_to
        for i in range(1, nc):
            qk = cq[i]
            kk = ck[i]
            j = i - 1
            while j >= 0 and (ck[j] > kk or (ck[j] == kk and cq[j] > qk)):
                cq[j + 1] = cq[j]
                ck[j + 1] = ck[j]
                j -= 1
            cq[j + 1] = qk
            ck[j + 1] = kk
        area = 0.0
        moment = 0.0
        x0 = u[0]
        y0 = 0.0
        for o in range(n_to):
            y0 = max(y0, min(cuts[o], mf[o, 0]))
        ci = 0
        for k in range(n - 1):
            while ci < nc and ck[ci] == k:
                x1 = cq[ci]
                t = x1 - u[k]
                y1 = 0.0
                for o in range(n_to):
                    y1 = max(y1, min(cuts[o], tab[k, 0, o] + tab[k, 1, o] * t))
                dx = x1 - x0
                if dx > 0.0 and not (y0 == 0.0 and y1 == 0.0):
                    a = 0.5 * dx * (y0 + y1)
                    area += a
                    moment += dx * dx * (y0 + 2.0 * y1) / 6.0 + x0 * a
                x0 = x1
                y0 = y1
                ci += 1
            x1 = u[k + 1]
            y1 = 0.0
            for o in range(n_to):
                y1 = max(y1, min(cuts[o], mf[o, k + 1]))
            dx = x1 - x0
            if dx > 0.0 and not (y0 == 0.0 and y1 == 0.0):
                a = 0.5 * dx * (y0 + y1)
                area += a
                moment += dx * dx * (y0 + 2.0 * y1) / 6.0 + x0 * a
            x0 = x1
            y0 = y1
        out[b] = moment / max(area, 2.220446049250313e-16) if area > 0.0 else fallback


class SpreadModel:
    """A rule base compiled for the loop: ``spread(distance, velocity) -> spread``.

    Construction validates nothing further (a :class:`RuleBase` is valid by
    construction) and takes ~1 ms for Table I; the object is immutable, so
    swapping one model for another is a single reference assignment.

    Args:
        rule_base: the system.
        backend: ``"numpy"``, ``"numba"`` (RuntimeError if numba is missing) or
            ``"auto"`` (numba when importable). The first numba model in a process
            pays numba's one-off JIT compile (about a second).
    """

    __slots__ = ("_args", "_backend", "_c", "_kernel", "rule_base")

    def __init__(self, rule_base: RuleBase, *, backend: Backend = "auto") -> None:
        self.rule_base = rule_base
        self._c = _compile(rule_base)
        kernel = _numba_kernel() if backend in ("auto", "numba") else None
        if backend == "numba" and kernel is None:
            raise RuntimeError("backend='numba' requested but numba is not installed")
        self._kernel = kernel
        self._backend: str = "numba" if kernel is not None else "numpy"
        c = self._c
        self._args: tuple[Any, ...] = (
            np.array([c.d.lo, c.d.hi, (c.d.u.size - 1) / (c.d.hi - c.d.lo)], dtype=np.float64),
            c.d.tab,
            c.d.u,
            np.array([c.v.lo, c.v.hi, (c.v.u.size - 1) / (c.v.hi - c.v.lo)], dtype=np.float64),
            c.v.tab,
            c.v.u,
            c.rule_out.astype(np.int64),
            c.u,
            np.ascontiguousarray(c.mf),
            c.tab,
            c.fallback,
            np.argmax(c.mf, axis=1).astype(np.int64),
        )
        if kernel is not None:
            self._spread_flat(np.zeros(1), np.zeros(1))  # JIT compile now, not in the loop

    @property
    def kernel_args(self) -> tuple[Any, ...]:
        """The compiled tables, as the loop kernel takes them after ``(d, v)``: see
        :func:`loop_kernel` (the control step calls the kernel from its own)."""
        return self._args

    @property
    def backend(self) -> str:
        """The kernel in use: ``"numba"`` or ``"numpy"``."""
        return self._backend

    @property
    def fallback_m(self) -> float:
        """Spread returned where no rule fires: the midpoint of the spread universe, metres."""
        return self._c.fallback

    def _spread_flat(self, d: FloatArray, v: FloatArray) -> FloatArray:
        if self._kernel is None:
            return _spread_numpy(self._c, d, v)
        out = np.empty(d.shape[0])
        self._kernel(d, v, *self._args, out)
        return out

    def spread(self, distance_m: ArrayLike, velocity_mps: ArrayLike) -> FloatArray:
        """Spreads for distances and speeds of any matching (broadcastable) shape.

        Args:
            distance_m: distance to the nearest obstacle field, metres.
            velocity_mps: speed, metres/second (the system's input; pass ``|v|``).

        Returns:
            Spreads, metres, float64, of the broadcast shape; always finite.
        """
        kernel = self._kernel
        if (  # fast path for the loop: 1-D float64 arrays of equal length
            kernel is not None
            and type(distance_m) is np.ndarray
            and type(velocity_mps) is np.ndarray
            and distance_m.dtype == np.float64
            and velocity_mps.dtype == np.float64
            and distance_m.ndim == 1
            and distance_m.shape == velocity_mps.shape
            and distance_m.flags.c_contiguous
            and velocity_mps.flags.c_contiguous
        ):
            out = np.empty(distance_m.shape[0])
            kernel(distance_m, velocity_mps, *self._args, out)
            return out
        d = np.asarray(distance_m, dtype=np.float64)
        v = np.asarray(velocity_mps, dtype=np.float64)
        if d.shape != v.shape:
            d, v = np.broadcast_arrays(d, v)
        shape = d.shape
        out = self._spread_flat(
            np.ascontiguousarray(d).reshape(-1), np.ascontiguousarray(v).reshape(-1)
        )
        return out.reshape(shape)


# ---------------------------------------------------------- per axis/component


@dataclass(frozen=True)
class SpreadSystems:
    """Which model computes the spread of each (component, axis); one shared by default.

    JSON form: a rule base dict (the shared system), optionally with an
    ``"overrides"`` object whose keys are ``"<component>.<axis>"`` (axis ``x``,
    ``y`` or ``z``) and whose values are full rule bases::

        {"distance": ..., "velocity": ..., "spread": ..., "rules": ...,
         "overrides": {"forearm.z": {"distance": ..., ...}}}

    Immutable: build a new one (``with_override``, ``from_dict``) and swap the
    reference; a rejected input raises before anything is replaced.
    """

    default: SpreadModel
    overrides: Mapping[tuple[str, str], SpreadModel] = field(default_factory=dict)

    @classmethod
    def shared(
        cls, rule_base: RuleBase | None = None, *, backend: Backend = "auto"
    ) -> SpreadSystems:
        """One system for every component and axis (Table I when ``rule_base`` is None)."""
        return cls(SpreadModel(rule_base or RuleBase.default(), backend=backend))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, backend: Backend = "auto") -> SpreadSystems:
        """Validate the JSON form (see the class docstring).

        Raises:
            RuleBaseError: naming the path, e.g.
                ``overrides.forearm.q: axis must be one of x, y, z``.
        """
        _check_mapping(data, "<root>")
        base = {k: v for k, v in data.items() if k != "overrides"}
        default_rb = RuleBase.from_dict(base)
        raw = data.get("overrides", {})
        _check_mapping(raw, "overrides")
        rbs: dict[tuple[str, str], RuleBase] = {}
        for key, value in raw.items():
            path = f"overrides.{key}"
            parts = str(key).split(".")
            if len(parts) != 2:
                raise RuleBaseError(f"{path}: key must be '<component>.<axis>'")
            comp, axis = parts
            _name(comp, path)
            if axis not in AXES:
                raise RuleBaseError(f"{path}: axis must be one of {', '.join(AXES)} (got {axis!r})")
            rbs[(comp, axis)] = RuleBase.from_dict(value, path=path)
        default = SpreadModel(default_rb, backend=backend)
        return cls(default, {k: SpreadModel(rb, backend=backend) for k, rb in rbs.items()})

    def to_dict(self) -> dict[str, Any]:
        """The JSON form; ``overrides`` only when there are any."""
        out = self.default.rule_base.to_dict()
        if self.overrides:
            out["overrides"] = {
                f"{c}.{a}": m.rule_base.to_dict() for (c, a), m in sorted(self.overrides.items())
            }
        return out

    def with_default(self, rule_base: RuleBase) -> SpreadSystems:
        """A copy with a new shared system (compiled before returning)."""
        return SpreadSystems(
            SpreadModel(rule_base, backend=_backend_of(self.default)), self.overrides
        )

    def with_override(self, component: str, axis: str, rule_base: RuleBase | None) -> SpreadSystems:
        """A copy with ``rule_base`` for (component, axis), or that override removed when None."""
        if axis not in AXES:
            raise RuleBaseError(
                f"overrides.{component}.{axis}: axis must be one of {', '.join(AXES)}"
            )
        new = dict(self.overrides)
        if rule_base is None:
            new.pop((component, axis), None)
        else:
            new[(component, axis)] = SpreadModel(rule_base, backend=_backend_of(self.default))
        return SpreadSystems(self.default, new)

    def model_for(self, component: str, axis: str) -> SpreadModel:
        """The model used for (component, axis)."""
        return self.overrides.get((component, axis), self.default)

    def spreads(
        self, distance_m: ArrayLike, velocity_mps: ArrayLike, component_names: Sequence[str]
    ) -> FloatArray:
        """Spreads of every component in every axis.

        Args:
            distance_m: (C, 3) per-axis distance to the nearest obstacle field, metres.
            velocity_mps: (C, 3) per-axis velocity, m/s, signed; its magnitude is the input.
            component_names: the C component names, in row order.

        Returns:
            (C, 3) spreads, metres, columns x, y, z. Shared case: one batched call.
        """
        d = np.asarray(distance_m, dtype=np.float64)
        v = np.abs(np.asarray(velocity_mps, dtype=np.float64))
        if (
            d.shape != v.shape
            or d.ndim != 2
            or d.shape[1] != 3
            or d.shape[0] != len(component_names)
        ):
            raise ValueError(
                f"distance_m and velocity_mps must both be (C, 3) with C = {len(component_names)} "
                f"(got {d.shape} and {v.shape})"
            )
        out = self.default.spread(d, v)
        if self.overrides:
            for ci, name in enumerate(component_names):
                for ai, axis in enumerate(AXES):
                    model = self.overrides.get((name, axis))
                    if model is not None:
                        out[ci, ai] = model.spread(d[ci, ai], v[ci, ai])
        return out


def _backend_of(model: SpreadModel) -> Backend:
    return "numba" if model.backend == "numba" else "numpy"
