"""The bench's target table: one row per target, read off a run's figures."""

from __future__ import annotations

from typing import Any

from app.bench.targets import TARGETS, format_rows, summary, target_rows


def _results(**over: Any) -> dict[str, Any]:
    res: dict[str, Any] = {
        "machine": {"reference_ms": 42.5},
        "step": {
            "corridor": {"p50_us": 30.0, "p99_us": 90.0},
            "corridor_cached": {"p50_us": 12.0},
            "ratio_1000_to_10": 1.5,
        },
        "loop": {
            "rate_hz": 999.0,
            "steady": {"tick_work_us_p99": 120.0, "lateness_us_p99": 80.0, "late_1ms_pct": 0.0},
        },
        "console": {
            "while_rate_hz": 992.0,
            "while_lateness_us_p99": 200.0,
            "while_late_1ms_pct": 0.1,
        },
        "headless": {"real_time_factor": 45.0},
    }
    for path, value in over.items():
        node = res
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
    return res


def test_every_target_row_passes_on_figures_inside_the_targets() -> None:
    rows = target_rows(_results())
    assert [r["from"] for r in rows[:-1]] == [t.path for t in TARGETS]
    assert all(r["pass"] is True for r in rows if r["kind"] == "target")
    table = summary(rows)
    assert (table["passed"], table["failed"], table["not_run"], table["all_pass"]) == (
        len(TARGETS),
        0,
        0,
        True,
    )
    assert rows[-1] == {
        "kind": "reference",
        "what": "reference workload (the machine's speed)",
        "target": "none: reported",
        "value": 42.5,
        "unit": "ms",
        "pass": None,
        "from": "machine.reference_ms",
    }


def test_a_figure_outside_its_target_fails_its_row_only() -> None:
    rows = target_rows(_results(step__corridor_cached={"p50_us": 15.5}))
    failed = [r["from"] for r in rows if r["pass"] is False]
    assert failed == ["step.corridor_cached.p50_us"]
    assert summary(rows)["all_pass"] is False
    assert "FAIL" in format_rows(rows)


def test_rates_are_judged_by_their_distance_from_one_kilohertz() -> None:
    by_path = {r["from"]: r for r in target_rows(_results(loop__rate_hz=1006.0))}
    row = by_path["loop.rate_hz"]
    assert row["value"] == 0.6 and row["pass"] is False  # too fast is off target too
    by_path = {r["from"]: r for r in target_rows(_results(console__while_rate_hz=990.0))}
    assert by_path["console.while_rate_hz"]["pass"] is True  # exactly 1 %: holds


def test_a_section_that_did_not_run_is_neither_pass_nor_fail() -> None:
    res = _results()
    del res["console"]
    res["headless"]["real_time_factor"] = float("nan")
    table = summary(target_rows(res))
    not_run = [r["from"] for r in table["rows"] if r["kind"] == "target" and r["pass"] is None]
    assert not_run == [
        "console.while_rate_hz",
        "console.while_lateness_us_p99",
        "console.while_late_1ms_pct",
        "headless.real_time_factor",
    ]
    assert table["not_run"] == 4 and table["all_pass"] is False
    assert "not run" in format_rows(table["rows"])


def test_the_loops_floor_is_reported_beside_the_targets_and_judges_nothing() -> None:
    floor = {
        "tick_work_us_p50": 80.0,
        "tick_work_us_p99": 400.0,
        "lateness_us_p99": 300.0,
        "late_1ms_pct": 0.1,
    }
    res = _results()
    res["loop"]["floor"] = {"steady": floor}
    res["loop"]["no_cpu_latency"] = {
        "steady": {"tick_work_us_p99": 900.0, "lateness_us_p99": 800.0}
    }
    rows = target_rows(res)
    refs = [r for r in rows if r["kind"] == "reference"]
    assert [r["from"] for r in refs] == [
        "machine.reference_ms",
        "loop.floor.steady.tick_work_us_p50",
        "loop.floor.steady.tick_work_us_p99",
        "loop.floor.steady.lateness_us_p99",
        "loop.floor.steady.late_1ms_pct",
        "loop.no_cpu_latency.steady.tick_work_us_p99",
        "loop.no_cpu_latency.steady.lateness_us_p99",
    ]
    assert [r["value"] for r in refs[1:]] == [80.0, 400.0, 300.0, 0.1, 900.0, 800.0]
    assert all(r["pass"] is None for r in refs)
    # Figures far outside every loop target in the floor fail no row: it has no target.
    table = summary(rows)
    assert table["all_pass"] is True and table["failed"] == 0
    assert "floor: fixed-work tick p99" in format_rows(rows)
    assert "no CPU latency request: lateness p99" in format_rows(rows)
