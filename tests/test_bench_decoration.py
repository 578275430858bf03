"""tools/bench_decoration.py runs end to end at a small size on the CPU and writes its JSON."""

from __future__ import annotations

import json

from .tools import load_tool

bench = load_tool("bench_decoration")


def test_bench_decoration_on_the_cpu(tmp_path, capsys):
    out = tmp_path / "decoration.json"
    result = bench.main(
        ["--device", "cpu", "--points", "3000", "--sets", "1", "--warmup", "0", "--reps", "1", "--json", str(out)]
    )
    assert "decoration compact (29)" in capsys.readouterr().out
    cases = {r["case"]: r for r in json.loads(out.read_text())["rows"]}
    assert set(cases) == {
        "decoration compact (29)",
        "decoration release (46)",
        "pillar_statistics bev",
        "pillar_statistics cyv",
        "decoration stage (static)",
    }
    assert all(r["ours_ms"] > 0 and r["peer_ms"] > 0 and r["bytes_moved"] > 0 for r in cases.values())
    assert result["rows"] and result["copy_gbps"] is None  # no floor without a GPU


def test_the_compiled_decoration_stage_row_runs_and_matches_the_eager_stage(tmp_path):
    """The row the GPU's cgraph frame runs (compiled, fullgraph), here un-graphed: it checks
    the compiled stage against the eager one before timing it."""
    out = tmp_path / "decoration.json"
    bench.main(
        ["--device", "cpu", "--points", "3000", "--sets", "1", "--warmup", "0", "--reps", "1"]
        + ["--compile-stage", "--json", str(out)]
    )
    cases = {r["case"] for r in json.loads(out.read_text())["rows"]}
    assert {"decoration stage (static)", "decoration stage (compiled)"} <= cases
