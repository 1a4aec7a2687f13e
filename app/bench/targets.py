"""The loop's headroom targets, read off one ``fuzzyforce bench`` run's figures.

:func:`target_rows` turns the sections' figures into one row per target: what is
measured, the target, the figure the run measured, and whether it holds. A row whose
section did not run has ``value`` None and ``pass`` None (not measured, neither
passing nor failing). :data:`TARGETS` is the table; each row names where its figure
lives in the JSON (``section.key.key``), so a reader can find it there too.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

#: The nominal loop rate the rate targets are relative to, Hz.
LOOP_HZ = 1000.0


@dataclass(frozen=True)
class Target:
    """One row of the table.

    Attributes:
        what: what is measured, in words.
        path: where the figure is in the bench JSON, dot-separated keys.
        unit: the figure's unit.
        target: the target, in words (as the row reads it).
        holds: True when the figure meets the target.
        value: the figure from the raw JSON value (e.g. a rate's deviation from 1 kHz);
            None: the raw value itself.
    """

    what: str
    path: str
    unit: str
    target: str
    holds: Callable[[float], bool]
    value: Callable[[float], float] | None = None


def _deviation_pct(rate_hz: float) -> float:
    return round(100.0 * abs(rate_hz - LOOP_HZ) / LOOP_HZ, 3)


def _at_most(bound: float) -> Callable[[float], bool]:
    return lambda x: x <= bound


def _at_least(bound: float) -> Callable[[float], bool]:
    return lambda x: x >= bound


TARGETS: tuple[Target, ...] = (
    Target(
        "step with a full query (corridor), median",
        "step.corridor.p50_us",
        "us",
        "<= 40 us",
        _at_most(40.0),
    ),
    Target(
        "step with a full query (corridor), p99",
        "step.corridor.p99_us",
        "us",
        "<= 100 us",
        _at_most(100.0),
    ),
    Target("cached step, median", "step.corridor_cached.p50_us", "us", "<= 15 us", _at_most(15.0)),
    Target(
        "1,000 obstacles vs 10, median step",
        "step.ratio_1000_to_10",
        "x",
        "<= 2x",
        _at_most(2.0),
    ),
    Target(
        "tick work p99, steady window (loop alone)",
        "loop.steady.tick_work_us_p99",
        "us",
        "<= 150 us",
        _at_most(150.0),
    ),
    Target(
        "loop alone: rate off 1 kHz",
        "loop.rate_hz",
        "%",
        "<= 0.5 %",
        _at_most(0.5),
        _deviation_pct,
    ),
    Target(
        "loop alone: lateness p99, steady window",
        "loop.steady.lateness_us_p99",
        "us",
        "<= 100 us",
        _at_most(100.0),
    ),
    Target(
        "loop alone: ticks > 1 ms late, steady window",
        "loop.steady.late_1ms_pct",
        "%",
        "<= 0.05 %",
        _at_most(0.05),
    ),
    Target(
        "loop while the console serves: rate off 1 kHz",
        "console.while_rate_hz",
        "%",
        "<= 1 %",
        _at_most(1.0),
        _deviation_pct,
    ),
    Target(
        "loop while the console serves: lateness p99",
        "console.while_lateness_us_p99",
        "us",
        "<= 250 us",
        _at_most(250.0),
    ),
    Target(
        "loop while the console serves: ticks > 1 ms late",
        "console.while_late_1ms_pct",
        "%",
        "<= 0.2 %",
        _at_most(0.2),
    ),
    Target(
        "headless trial, real time per process",
        "headless.real_time_factor",
        "x",
        ">= 40x",
        _at_least(40.0),
    ),
)


#: Figures reported beside the targets, with no target of their own: the reference
#: workload (the machine's speed) and the machine's floor for a 1 kHz loop (the loop
#: process ticking a fixed workload the size of a control tick, app/bench/floor.py):
#: the part of the loop rows' tail that no change to the control tick can remove; and
#: the default loop without its CPU latency request (app/console/loop/cpu_latency.py),
#: which shows what the request is worth on the machine.
REFERENCES: tuple[tuple[str, str, str], ...] = (
    ("reference workload (the machine's speed)", "machine.reference_ms", "ms"),
    ("floor: fixed-work tick p50, steady window", "loop.floor.steady.tick_work_us_p50", "us"),
    ("floor: fixed-work tick p99, steady window", "loop.floor.steady.tick_work_us_p99", "us"),
    ("floor: lateness p99, steady window", "loop.floor.steady.lateness_us_p99", "us"),
    ("floor: ticks > 1 ms late, steady window", "loop.floor.steady.late_1ms_pct", "%"),
    (
        "no CPU latency request: tick p99, steady window",
        "loop.no_cpu_latency.steady.tick_work_us_p99",
        "us",
    ),
    (
        "no CPU latency request: lateness p99, steady window",
        "loop.no_cpu_latency.steady.lateness_us_p99",
        "us",
    ),
)


def _lookup(results: dict[str, Any], path: str) -> Any:
    node: Any = results
    for key in path.split("."):
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    return node


def target_rows(results: dict[str, Any]) -> list[dict[str, Any]]:
    """One dict per target (``kind`` "target", ``what``, ``target``, ``value``, ``unit``,
    ``pass``, ``from``), then the figures reported beside them (``kind`` "reference",
    :data:`REFERENCES`; no target): the run's reference workload, the figure that puts
    the others in proportion across machines, and the loop's floor when it ran."""
    rows: list[dict[str, Any]] = []
    for t in TARGETS:
        raw = _lookup(results, t.path)
        value: float | None = None
        ok: bool | None = None
        if isinstance(raw, int | float) and not isinstance(raw, bool) and math.isfinite(raw):
            value = float(raw) if t.value is None else t.value(float(raw))
            ok = bool(t.holds(value))
        rows.append(
            {
                "kind": "target",
                "what": t.what,
                "target": t.target,
                "value": value,
                "unit": t.unit,
                "pass": ok,
                "from": t.path,
            }
        )
    for what, path, unit in REFERENCES:
        raw = _lookup(results, path)
        if path != "machine.reference_ms" and raw is None:
            continue  # these come with the loop section only
        rows.append(
            {
                "kind": "reference",
                "what": what,
                "target": "none: reported",
                "value": raw,
                "unit": unit,
                "pass": None,
                "from": path,
            }
        )
    return rows


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """``{"rows": rows, "passed": n, "failed": n, "not_run": n, "all_pass": bool}``;
    ``all_pass`` is True only when every target was measured and holds."""
    measured = [r for r in rows if r["pass"] is not None]
    targets = [r for r in rows if r["kind"] == "target"]
    return {
        "rows": rows,
        "passed": sum(1 for r in measured if r["pass"]),
        "failed": sum(1 for r in measured if not r["pass"]),
        "not_run": sum(1 for r in targets if r["pass"] is None),
        "all_pass": bool(targets) and all(r["pass"] is True for r in targets),
    }


def format_rows(rows: list[dict[str, Any]]) -> str:
    """The table as text, one target a line."""
    lines = []
    width = max(len(r["what"]) for r in rows)
    for r in rows:
        verdict = {True: "PASS", False: "FAIL", None: "----"}[r["pass"]]
        value = "not run" if r["value"] is None else f"{r['value']:g} {r['unit']}"
        lines.append(f"  {verdict}  {r['what']:<{width}}  {value:>14}  (target {r['target']})")
    return "\n".join(lines)
