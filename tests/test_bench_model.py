"""tools/bench_model.py runs end to end at a tiny size on the CPU and writes its JSON."""

from __future__ import annotations

import json

import torch
from torch.utils.flop_counter import FlopCounterMode

from pillar_od.model.layers import cell_linear

from .tools import FAST_RUN, load_tool

bench = load_tool("bench_model")


def test_bench_model_on_the_cpu(tmp_path, capsys):
    out = tmp_path / "bench.json"
    args = [
        "--device",
        "cpu",
        "--preset",
        "synthetic_tiny",
        "--iters",
        "1",
        "--warmup",
        "0",
        "--frames",
        "1",
        "--threads",
        "1",
        "--json",
        str(out),
        "--unmasked-concat",
    ]
    assert bench.main(args + [a for s in FAST_RUN for a in ("--set", s)]) == 0
    text = capsys.readouterr().out
    assert "training step (batch 2" in text and "stages (fp32" in text
    assert "compiled-frame Inductor options: {'max_pointwise_cat_inputs': 0" in text
    (result,) = json.loads(out.read_text())["results"]
    assert result["gflops_per_frame"] > 0 and {r["dtype"] for r in result["inference"]} == {"fp32", "bf16"}
    assert {"decoration", "scatter", "view_cnns", "gather", "backbone", "heads", "decode_nms"} <= set(
        result["stages"]["fp32"]
    )
    assert all(r["latency_ms"] > 0 and r["floor_ms"] > 0 for r in result["inference"])
    # The CPU has no graph path; eager and static run in both dtypes.
    assert sorted((r["path"], r["dtype"]) for r in result["inference"]) == [
        ("eager", "bf16"),
        ("eager", "fp32"),
        ("static", "bf16"),
        ("static", "fp32"),
    ]


def test_a_failing_path_is_reported_and_the_other_rows_still_run(tmp_path, capsys, monkeypatch):
    """On a GPU lease one broken path (say, a CUDA graph capture error) must not cost the
    rows after it: the row says FAILED with the error, the run goes on, the exit code is 1."""

    def broken(*args, **kwargs):
        raise RuntimeError("capture failed")

    monkeypatch.setattr(bench, "StaticFrames", broken)
    out = tmp_path / "bench.json"
    args = ["--device", "cpu", "--preset", "synthetic_tiny", "--iters", "1", "--warmup", "0", "--frames", "1"]
    args += ["--threads", "1", "--dtypes", "fp32", "--json", str(out)]
    assert bench.main(args + [a for s in FAST_RUN for a in ("--set", s)]) == 1
    text = capsys.readouterr().out
    assert "fp32   static    FAILED: RuntimeError: capture failed" in text
    (result,) = json.loads(out.read_text())["results"]
    eager, static = result["inference"]
    assert eager["path"] == "eager" and eager["latency_ms"] > 0
    assert static == {"dtype": "fp32", "path": "static", "error": "RuntimeError: capture failed"}
    assert "training step (batch 2" in text  # the rows after the failure ran


def test_bench_model_profiles_every_path_and_dtype_it_times(tmp_path):
    profile = tmp_path / "profile.txt"
    args = ["--device", "cpu", "--preset", "synthetic_tiny", "--iters", "1", "--warmup", "0", "--frames", "1"]
    args += ["--dtypes", "fp32", "--paths", "eager", "static", "--profile", str(profile)]
    assert bench.main(args + [a for s in FAST_RUN for a in ("--set", s)]) == 0
    text = profile.read_text()
    assert "## synthetic_tiny eager fp32 (3 runs)" in text and "## synthetic_tiny static fp32 (3 runs)" in text
    assert "pillar_ext::scatter_max" in text  # our ops show up among the operators


def test_inductor_options_are_parsed_and_checked(capsys):
    assert bench.parse_inductor_options([]) is None
    assert bench.parse_inductor_options(["max_pointwise_cat_inputs=0", "triton.autotune_pointwise = false"]) == {
        "max_pointwise_cat_inputs": 0,
        "triton.autotune_pointwise": False,
    }
    assert bench.parse_inductor_options(["max_pointwise_cat_inputs=2"]) == {"max_pointwise_cat_inputs": 2}
    for bad, message in [("max_pointwise_cat_inputs", "expected KEY=VALUE"), ("no_such_option=1", "no_such_option")]:
        try:
            bench.main(["--device", "cpu", "--inductor", bad])
        except SystemExit as exit:
            assert exit.code == 2
        else:
            raise AssertionError(f"--inductor {bad} was accepted")
        assert message in capsys.readouterr().err


def test_flops_of_the_split_linear_layer_are_counted():
    # cell_linear sums its parts' products in place (addmm_), which torch's counter does not
    # know; bench_model registers it, so the split layer counts as the linear layer it is.
    parts = [torch.randn(1, c, 4, 5) for c in (3, 6, 2)]
    weights = [torch.randn(7, p.shape[1]) for p in parts]
    with FlopCounterMode(display=False) as split:
        cell_linear(parts, weights)
    with FlopCounterMode(display=False) as whole:
        torch.cat(parts, 1).permute(0, 2, 3, 1).reshape(20, 11) @ torch.cat(weights, 1).t()
    assert split.get_total_flops() == whole.get_total_flops() == 2 * 20 * 11 * 7


def test_folding_changes_neither_the_counted_flops_nor_the_floor(tmp_path, capsys):
    """The folded model's fused operator is opaque to the FLOP counter: the FLOPs (and the
    floor made from them) are counted on the unfolded model, so --fold-batch-norm (the
    default) and --no-fold-batch-norm report the same ones; the header says which ran."""
    gflops = {}
    for flag in ("--fold-batch-norm", "--no-fold-batch-norm"):
        out = tmp_path / f"{flag}.json"
        args = ["--device", "cpu", "--preset", "synthetic_tiny", "--iters", "1", "--warmup", "0", "--frames", "1"]
        args += ["--dtypes", "fp32", "--paths", "eager", "--threads", "1", "--json", str(out), flag]
        assert bench.main(args + [a for s in FAST_RUN for a in ("--set", s)]) == 0
        (result,) = json.loads(out.read_text())["results"]
        gflops[flag] = result["gflops_per_frame"]
        folded = "yes" if flag == "--fold-batch-norm" else "no"
        assert f"BatchNorm folded: {folded}" in capsys.readouterr().out
    assert gflops["--fold-batch-norm"] == gflops["--no-fold-batch-norm"] > 0
