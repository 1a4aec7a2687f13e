"""``fuzzyforce bench --quick``: the fuzzy section runs and reports sane figures."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from app import bench


def test_bench_quick_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    bench.configure(parser)
    out = tmp_path / "bench.json"
    assert bench.run(parser.parse_args(["--quick", "--section", "fuzzy", "--json", str(out)])) == 0
    fig = json.loads(out.read_text())["fuzzy"]
    for key in (
        "batch9_us",
        "skfuzzy_batch9_us",
        "speedup",
        "throughput_10k_per_s",
        "compile_table1_ms",
        "skfuzzy_build_table1_ms",
        "max_abs_diff_vs_skfuzzy",
    ):
        assert fig[key] > 0 or key == "max_abs_diff_vs_skfuzzy"
    assert fig["max_abs_diff_vs_skfuzzy"] <= 1e-9
    assert fig["speedup"] == pytest.approx(fig["skfuzzy_batch9_us"] / fig["batch9_us"])
    assert fig["speedup"] > 1.0  # a benchmark, not a timed test: only the ordering is asserted
    assert "batch9_us" in capsys.readouterr().out
    assert set(bench.SECTIONS) >= {"fuzzy", "step", "loop", "console"}
