"""Runs the batch-norm CUDA kernels (``csrc/cuda/batch_norm_relu.cu``) on the CPU, in a host
emulation, and compares them with the CPU kernels: a check of their logic on a machine
without a GPU.

    python tools/emulate_cuda.py            # build the emulation, compare every op

How: the ``.cu`` source is rewritten into host C++ (``<<<grid, block, shared, stream>>>``
launches into calls of ``emulated_launch``, dynamic and static ``__shared__`` memory into
per-block buffers, the CUDA runtime and c10::cuda into stand-ins) and compiled with torch's
C++ extension builder. A launch runs the grid's blocks one after another, each block's
threads as real threads (``std::thread``), ``__syncthreads`` a barrier among them; the ops
are registered as ``torch.ops.pillar_emu.*`` on CPU tensors. The occupancy query answers
``EMULATED_SMS`` (default 3) x 2 blocks, so grids are small and each thread walks many rows,
as on a small GPU.

What agreement proves: the kernels' indexing (row blocks, channel groups, vector and scalar
paths, row strides of ``batch_norm_relu_cat``'s segments, the residual and saved-output
paths of ``batch_norm_add_relu``), the shared-memory reductions and the launch code compute
what the CPU kernels compute, to rounding. What it does not prove: anything about the GPU's
memory model or timing (the emulated threads of a block run truly concurrently, so a missing
``__syncthreads`` usually shows, but not always), register or shared-memory limits, the
device intrinsics (``__fadd_rn`` and friends take their host branch), performance. It
supports what these kernels use: no warp intrinsics, atomics, CUB or textures, so it does
not run the other ``.cu`` files; the CUDA tests on a GPU remain the check.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "csrc" / "cuda" / "batch_norm_relu.cu"

# The CUDA runtime as the kernels and their launch code use it.
CUDA_HEADER = r"""
#pragma once
#include <barrier>
#include <cstdint>
#include <cstdlib>
#include <thread>
#include <vector>

struct dim3 {
  unsigned x = 1, y = 1, z = 1;
  constexpr dim3(unsigned x_ = 1, unsigned y_ = 1, unsigned z_ = 1) : x(x_), y(y_), z(z_) {}
};
using cudaStream_t = void*;
enum cudaDeviceAttr { cudaDevAttrMultiProcessorCount };
inline int emulated_sms = std::getenv("EMULATED_SMS") ? std::atoi(std::getenv("EMULATED_SMS")) : 3;
inline int cudaDeviceGetAttribute(int* value, cudaDeviceAttr, int) { *value = emulated_sms; return 0; }
template <typename F>
inline int cudaOccupancyMaxActiveBlocksPerMultiprocessor(int* value, F, int, size_t) { *value = 2; return 0; }

inline thread_local dim3 threadIdx, blockIdx;
inline dim3 blockDim, gridDim;
inline std::barrier<>* emulated_block_barrier = nullptr;
inline std::vector<unsigned char> emulated_shared;
inline void __syncthreads() { emulated_block_barrier->arrive_and_wait(); }

#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __launch_bounds__(x)
#define __align__(x) alignas(x)

template <typename Kernel, typename... Args>
void emulated_launch(Kernel kernel, dim3 grid, dim3 block, size_t shared, Args... args) {
  gridDim = grid;
  blockDim = block;
  const unsigned threads = block.x * block.y * block.z;
  for (unsigned bz = 0; bz < grid.z; ++bz)
    for (unsigned by = 0; by < grid.y; ++by)
      for (unsigned bx = 0; bx < grid.x; ++bx) {
        emulated_shared.assign(shared + 16, 0xCD);  // garbage, as shared memory starts
        std::barrier<> barrier(threads);
        emulated_block_barrier = &barrier;
        std::vector<std::thread> pool;
        for (unsigned t = 0; t < threads; ++t)
          pool.emplace_back([&, t] {
            blockIdx = dim3(bx, by, bz);
            threadIdx = dim3(t % block.x, (t / block.x) % block.y, t / (block.x * block.y));
            kernel(args...);
            barrier.arrive_and_drop();  // a finished thread no longer holds the others up
          });
        for (std::thread& thread : pool) thread.join();
      }
}
"""

# c10::cuda as the op functions use it.
TORCH_HEADER = r"""
#pragma once
#include <c10/core/Device.h>
#define C10_CUDA_KERNEL_LAUNCH_CHECK() ((void)0)
#define C10_CUDA_CHECK(x) ((void)(x))
namespace c10::cuda {
struct CUDAGuard { explicit CUDAGuard(c10::Device) {} };
inline cudaStream_t getCurrentCUDAStream() { return nullptr; }
}
"""


def _split_top_level(text: str) -> list[str]:
    """``text`` split at the commas outside any brackets."""
    parts, depth, current = [], 0, ""
    for ch in text:
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "," and depth == 0:
            parts.append(current.strip())
            current = ""
        else:
            current += ch
    return [*parts, current.strip()]


def _rewrite_launches(source: str) -> str:
    """``kernel<<<grid, block[, shared[, stream]]>>>(args)`` -> ``emulated_launch(kernel, dim3(grid),
    dim3(block), shared, args)``; the kernel expression is the statement's text before ``<<<``."""
    out, i = [], 0
    while (j := source.find("<<<", i)) >= 0:
        start = j
        while start > 0 and source[start - 1] not in ";{}\n":
            start -= 1
        start += len(source[start:j]) - len(source[start:j].lstrip())
        end = source.index(">>>(", j)
        config = _split_top_level(source[j + 3 : end])
        shared = config[2] if len(config) > 2 else "0"
        kernel = source[start:j]
        out.append(f"{source[i:start]}emulated_launch({kernel}, dim3({config[0]}), dim3({config[1]}), {shared}, ")
        i = end + len(">>>(")
    return "".join(out) + source[i:]


def transform(source: str, launch_header: str, namespace: str = "pillar_emu") -> tuple[str, str]:
    """(the ``.cu`` source as host C++, ``launch.cuh`` as host C++). The op registrations
    ``TORCH_LIBRARY_IMPL(pillar_ext, CUDA, m)`` become definitions of the same functions under
    ``namespace``, for CPU tensors."""
    text = re.sub(r"#include <c10/cuda/[^>]+>\n", "", source)
    text = text.replace('#include "launch.cuh"', '#include "launch.cuh"\n#include "emulated_torch.h"')
    text = text.replace(
        "extern __shared__ __align__(16) unsigned char shared_raw[];",
        "unsigned char* shared_raw = emulated_shared.data();",
    )
    # Static shared arrays: one per kernel instantiation, which the block's threads share;
    # blocks run one at a time, and every kernel writes its slots before it reads them.
    text = re.sub(r"__shared__ (double|float) ", r"static \1 ", text)
    if "__shared__" in text or re.search(r"\b(atomic\w*|__shfl\w*|cub::\w+)\s*\(", text):
        raise ValueError("the source uses CUDA features the emulation does not have")
    text = _rewrite_launches(text)
    impl = text.index("TORCH_LIBRARY_IMPL(pillar_ext, CUDA, m) {")
    ops = re.findall(r'm\.impl\("(\w+)", &(pillar_ext::\w+)\);', text[impl:])
    if not ops:
        raise ValueError("no op registrations found")
    text = (
        text[:impl]
        + f"TORCH_LIBRARY({namespace}, m) {{\n"
        + "".join(f'  m.def("{n}", &{f});\n' for n, f in ops)
        + "}\n"
    )
    return text, launch_header.replace("#include <cuda_runtime.h>", '#include "emulated_cuda.h"')


def build(
    source: Path = SOURCE, build_dir: Path | None = None, namespace: str = "pillar_emu", verbose: bool = False
) -> Path:
    """Builds the emulation of ``source`` (a ``.cu`` of ``csrc/cuda/``) and loads it into
    ``torch.ops.<namespace>``; returns the library's path. A few tens of seconds (one C++
    file). ``source`` may be a modified copy (the tests give it a broken kernel); a namespace
    can be registered once per process."""
    import torch
    from torch.utils import cpp_extension

    build_dir = Path(build_dir or tempfile.mkdtemp(prefix="pillar-emu-"))
    src_dir = build_dir / "src" / "cuda"
    src_dir.mkdir(parents=True, exist_ok=True)
    text, launch = transform(source.read_text(), (ROOT / "csrc" / "cuda" / "launch.cuh").read_text(), namespace)
    (src_dir / "emulated.cpp").write_text(text)
    (src_dir / "launch.cuh").write_text(launch)
    (src_dir / "emulated_cuda.h").write_text(CUDA_HEADER)
    (src_dir / "emulated_torch.h").write_text(TORCH_HEADER)
    name = "pillar_emu_" + hashlib.sha1(text.encode()).hexdigest()[:12]
    cpp_extension.load(
        name=name,
        sources=[str(src_dir / "emulated.cpp")],
        # The source's "../batch_norm_relu_args.h" resolves to csrc/ through csrc/cuda; its
        # "launch.cuh" is the rewritten one beside it.
        extra_include_paths=[str(ROOT / "csrc" / "cuda")],
        extra_cflags=["-std=c++20", "-O1", "-ffp-contract=off", "-pthread"],
        extra_ldflags=["-pthread"],
        build_directory=str(build_dir),
        is_python_module=False,
        verbose=verbose,
    )
    library = build_dir / f"{name}.so"
    torch.ops.load_library(str(library))
    return library


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--build-dir", type=Path, default=None)
    args = parser.parse_args(argv)
    build(build_dir=args.build_dir, verbose=True)
    import pytest

    return pytest.main(["-q", str(ROOT / "tests" / "ops" / "test_batch_norm_relu_emulated.py")])


if __name__ == "__main__":
    sys.exit(main())
