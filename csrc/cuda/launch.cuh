// Launch shapes shared by the CUDA kernels of pillar_ext.
#pragma once

#include <cuda_runtime.h>

#include <algorithm>
#include <cstdint>
#include <type_traits>

namespace pillar_ext {

// A [rows, channels] launch: threadIdx.x walks the channels of a row (so a warp reads
// consecutive channels), threadIdx.y picks the row; blocks stride over rows beyond the grid.
struct RowLaunch {
  dim3 grid;
  dim3 block;
};

// tx threads per row (a power of two, at most 256), 256 threads a block.
inline RowLaunch row_launch_with(int64_t rows, int tx) {
  constexpr int kThreads = 256;
  constexpr int64_t kMaxBlocks = int64_t(1) << 20;  // kernels loop over the rest
  const int ty = kThreads / tx;
  const int64_t blocks = std::max<int64_t>(1, std::min<int64_t>((rows + ty - 1) / ty, kMaxBlocks));
  return {dim3(static_cast<unsigned>(blocks)), dim3(tx, ty)};
}

inline RowLaunch row_launch(int64_t rows, int64_t channels) {
  int tx = 1;
  while (tx < 32 && tx < channels) tx *= 2;
  return row_launch_with(rows, tx);
}

// VEC consecutive scalars moved as one aligned load or store (the
// vector kernels of scatter_max and bilinear_gather; the caller checks the alignment).
template <typename T, int VEC>
struct alignas(sizeof(T) * VEC) Pack {
  T v[VEC];
};

// First row of this thread and the stride to its next, in 64 bits.
__device__ __forceinline__ int64_t first_row() {
  return static_cast<int64_t>(blockIdx.x) * blockDim.y + threadIdx.y;
}
__device__ __forceinline__ int64_t row_stride() {
  return static_cast<int64_t>(gridDim.x) * blockDim.y;
}

// Calls f(std::integral_constant<int, V>{}) with V = vec for vec 8, 4 or 2, else V = 1: a
// vector width chosen at run time handed to a kernel template that takes it at compile time.
template <typename F>
void with_vector_width(int vec, F&& f) {
  switch (vec) {
    case 8:
      f(std::integral_constant<int, 8>{});
      break;
    case 4:
      f(std::integral_constant<int, 4>{});
      break;
    case 2:
      f(std::integral_constant<int, 2>{});
      break;
    default:
      f(std::integral_constant<int, 1>{});
      break;
  }
}

}  // namespace pillar_ext
