"""tools/bench_train.py runs the real training step end to end at a tiny size on the CPU:
the plain row, a --variant row, the profile with its synchronisation counts, and the JSON."""

from __future__ import annotations

import gzip
import json

from .tools import FAST_RUN, load_tool

bench = load_tool("bench_train")


def test_bench_train_on_the_cpu(tmp_path, capsys):
    out, profile = tmp_path / "train.json", tmp_path / "profile.txt"
    args = ["--device", "cpu", "--preset", "synthetic_tiny", "--frames", "2", "--iters", "2", "--warmup", "1"]
    args += ["--profile", str(profile), "--profile-steps", "1", "--json", str(out)]
    args += ["--variant", "b1", "train.batch_size=1"]
    assert bench.main(args + [a for s in FAST_RUN for a in ("--set", s)]) == 0
    text = capsys.readouterr().out
    assert "synthetic_tiny [b1: train.batch_size=1]: batch 1" in text
    rows = json.loads(out.read_text())
    assert [r["batch"] for r in rows] == [2, 1]  # FAST_RUN trains batches of 2
    assert all(r["step_ms"] > 0 and r["frames_per_s"] > 0 for r in rows)
    assert "## synthetic_tiny (1 runs)" in profile.read_text()
    assert "host synchronisations per step" in profile.read_text()


def test_bench_train_profiles_only_the_variants_named(tmp_path, capsys):
    out, profile = tmp_path / "train.json", tmp_path / "profile.txt"
    args = ["--device", "cpu", "--preset", "synthetic_tiny", "--frames", "2", "--iters", "1", "--warmup", "0"]
    args += ["--profile", str(profile), "--profile-steps", "1", "--json", str(out), "--profile-variants", "b1"]
    args += ["--variant", "b1", "train.batch_size=1"]
    assert bench.main(args + [a for s in FAST_RUN for a in ("--set", s)]) == 0
    rows = json.loads(out.read_text())
    assert ["profile" in r for r in rows] == [False, True]
    assert "## synthetic_tiny (1 runs)" not in profile.read_text()


def test_bench_train_writes_the_trace_and_the_attribution(tmp_path, capsys):
    profile, traces = tmp_path / "profile.txt", tmp_path / "traces"
    args = ["--device", "cpu", "--preset", "synthetic_tiny", "--frames", "2", "--iters", "1", "--warmup", "0"]
    args += ["--profile", str(profile), "--profile-steps", "1", "--profile-trace", str(traces)]
    assert bench.main(args + [a for s in FAST_RUN for a in ("--set", s)]) == 0
    trace = traces / "synthetic_tiny.json.gz"
    with gzip.open(trace) as handle:
        events = json.load(handle)["traceEvents"]
    assert any(e.get("cat") == "cpu_op" and "Input Dims" in e.get("args", {}) for e in events), "no shapes recorded"
    assert "### synthetic_tiny: device time by kernel and launching operator" in profile.read_text()
