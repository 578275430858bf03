"""pillar_od.profiling.kernel_attribution: device time tied to the operators that launched it."""

from __future__ import annotations

from pillar_od.profiling import format_attribution, kernel_attribution


def _op(name, ts, dur, tid=1, dims=None):
    args = {} if dims is None else {"Input Dims": dims}
    return {"cat": "cpu_op", "ph": "X", "name": name, "ts": ts, "dur": dur, "tid": tid, "args": args}


def _launch(name, ts, correlation, tid=1):
    return {
        "cat": "cuda_runtime",
        "ph": "X",
        "name": name,
        "ts": ts,
        "dur": 1,
        "tid": tid,
        "args": {"correlation": correlation},
    }


def _kernel(name, dur, correlation):
    return {
        "cat": "kernel",
        "ph": "X",
        "name": name,
        "ts": 1000,
        "dur": dur,
        "tid": 7,
        "args": {"correlation": correlation},
    }


def test_kernels_are_tied_to_their_innermost_operators_and_shapes():
    events = [
        _op("layer", 0, 100),
        _op("aten::linear", 10, 40),
        _op("aten::mm", 12, 30, dims=[[4, 3], [3, 2]]),
        _launch("cudaLaunchKernel", 20, 1),
        _op("aten::relu", 60, 10, dims=[[4, 2]]),
        _launch("cudaLaunchKernel", 65, 2),
        _op("## Call CompiledFxGraph x ##", 200, 50),
        _launch("cudaGraphLaunch", 210, 3),
        _op("aten::add", 300, 10, tid=2, dims=[[5]]),
        _launch("cudaLaunchKernel", 305, 4, tid=2),
        _kernel("gemm", 400.0, 1),
        _kernel("gemm", 200.0, 1),  # a second launch of the same call: summed
        _kernel("relu_kernel", 50.0, 2),
        _kernel("graph_kernel", 300.0, 3),
        _kernel("add_kernel", 20.0, 4),
        _kernel("orphan", 10.0, 99),
        {"cat": "gpu_memcpy", "name": "Memcpy DtoD", "ts": 5, "dur": 100.0, "args": {"correlation": 2}},
    ]
    rows = kernel_attribution(events, runs=2)
    by_kernel = {r[2]: r for r in rows}
    ms, launches, _, launcher, shapes = by_kernel["gemm"]
    assert abs(ms - 0.3) < 1e-12 and launches == 1.0  # 600 us over 2 runs
    assert launcher == "cudaLaunchKernel > layer > aten::linear > aten::mm"
    assert shapes == "[[4, 3], [3, 2]]"
    assert by_kernel["relu_kernel"][3:] == ("cudaLaunchKernel > layer > aten::relu", "[[4, 2]]")
    assert by_kernel["Memcpy DtoD"][3] == "cudaLaunchKernel > layer > aten::relu"
    assert by_kernel["graph_kernel"][3:] == ("cudaGraphLaunch", ""), "## rows are not operators"
    assert by_kernel["add_kernel"][3:] == ("cudaLaunchKernel > aten::add", "[[5]]"), "the launching thread's operators"
    assert by_kernel["orphan"][3] == "?"
    assert [r[2] for r in rows][:2] == ["gemm", "graph_kernel"], "largest first"
    table = format_attribution(rows, limit=3)
    assert len(table.splitlines()) == 4 and "aten::mm" in table
