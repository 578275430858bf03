// bilinear_gather on CUDA: sampling a [B, C, H, W] grid at point positions.
//
// Channels fastest: in a channels-last grid the threads of a point read consecutive
// channels of each neighbour cell and write consecutive outputs. Where the channels allow
// (channels-last, C a multiple of the vector, aligned), each thread moves 16 bytes of
// channels at once (8 bf16 / fp16, 4 fp32, 2 fp64); otherwise one channel, through the
// grid's strides (any layout; correct, slower). Both compute every channel in the same
// order, so they agree bit for bit. The neighbour positions and weights come from
// bilinear_sampling.h, shared with the CPU.
//
// Backward, where the gradient is channels-last and vectorisable (the common case): owner
// computes. The points are sorted (stably) by their base cell, the top-left tap, so that
// the points tapping a cell are two contiguous spans of the sorted order (bases in the row
// above and in the cell's row, each its column and the one to the left); one thread group
// per cell and 16-byte channel vector sums them in registers and writes the cell once, in
// the gradient's dtype. The atomic scheme it replaces cost 2.2 ms a call at batch 8 on an
// H100 (1.27 ms atomics, 0.36 ms zero fill and 0.55 ms float32-to-bf16 copy of a float32
// buffer); this one needs no atomics, no buffer and no fill (empty cells write their zeros).
// Every cell sums its points in a fixed order (by base cell, then point index: the sort is
// stable), so the gradient is the same bit for bit run to run. It equals the atomic one up
// to that order: the weights are recomputed with sample_taps' float operations.
//
// Elsewhere (a contiguous or strided gradient, unaligned channels, more than 2^31 cells or
// points) the same threads as the forward atomicAdd weight * grad_out into the gradient;
// half gradients are summed in a float32 buffer and rounded once at the end. On sm_90 a
// channels-last float32 buffer takes 4 channels per atomicAdd (the float4 overload, with
// the points of a run on the same cells summed in registers first); elsewhere one. Those
// sums are in no fixed order (atomics), so their last bits may vary run to run.
//
// A point whose batch_index lies outside [0, B) is treated as outside the grid (zeros, no
// gradient): the kernels never read or write out of bounds. The Python wrapper reports such
// indices before launching.

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/zeros.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cub/cub.cuh>
#include <limits>
#include <string>
#include <type_traits>

#include "../bilinear_gather_args.h"
#include "launch.cuh"

namespace pillar_ext {
namespace {

// Strides and sizes of the sampled (or accumulated) grid, in elements.
struct GridView {
  int64_t batches, channels, height, width;
  int64_t stride_b, stride_c, stride_h, stride_w;
};

GridView view_of(const at::Tensor& t) {
  return {t.size(0),   t.size(1),   t.size(2),   t.size(3),
          t.stride(0), t.stride(1), t.stride(2), t.stride(3)};
}

template <typename scalar_t, typename coord_t, typename index_t>
__global__ void gather_kernel(const scalar_t* __restrict__ grid, GridView g,
                              const coord_t* __restrict__ coords,
                              const index_t* __restrict__ batch_index, int64_t points,
                              SampleMode mode, scalar_t* __restrict__ out) {
  using acc_t = at::opmath_type<scalar_t>;
  for (int64_t n = first_row(); n < points; n += row_stride()) {
    const int64_t b = batch_index[n];
    const auto taps = sample_taps<acc_t>(static_cast<acc_t>(coords[2 * n]),
                                         static_cast<acc_t>(coords[2 * n + 1]), g.height, g.width,
                                         g.stride_h, g.stride_w, mode);
    const bool in_batch = b >= 0 && b < g.batches;
    const int count = in_batch ? taps.count : 0;
    const scalar_t* base = grid + (in_batch ? b * g.stride_b : 0);
    scalar_t* dst = out + n * g.channels;
    for (int64_t c = threadIdx.x; c < g.channels; c += blockDim.x) {
      acc_t acc = taps.finite ? acc_t(0) : static_cast<acc_t>(NAN);
      const scalar_t* cell = base + c * g.stride_c;
      for (int k = 0; k < count; ++k)
        acc += taps.weight[k] * static_cast<acc_t>(cell[taps.offset[k]]);
      dst[c] = static_cast<scalar_t>(acc);
    }
  }
}

// The vector form of gather_kernel: one thread per VEC channels of a point, for a grid
// whose channels are contiguous (stride_c 1) and whose cells start on VEC boundaries.
template <typename scalar_t, typename coord_t, typename index_t, int VEC>
__global__ void gather_vector_kernel(const scalar_t* __restrict__ grid, GridView g,
                                     const coord_t* __restrict__ coords,
                                     const index_t* __restrict__ batch_index, int64_t points,
                                     SampleMode mode, scalar_t* __restrict__ out) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t vectors = g.channels / VEC;
  for (int64_t n = first_row(); n < points; n += row_stride()) {
    const int64_t b = batch_index[n];
    const auto taps = sample_taps<acc_t>(static_cast<acc_t>(coords[2 * n]),
                                         static_cast<acc_t>(coords[2 * n + 1]), g.height, g.width,
                                         g.stride_h, g.stride_w, mode);
    const bool in_batch = b >= 0 && b < g.batches;
    const int count = in_batch ? taps.count : 0;
    const scalar_t* base = grid + (in_batch ? b * g.stride_b : 0);
    for (int64_t v = threadIdx.x; v < vectors; v += blockDim.x) {
      const int64_t c0 = v * VEC;
      acc_t acc[VEC];
#pragma unroll
      for (int j = 0; j < VEC; ++j) acc[j] = taps.finite ? acc_t(0) : static_cast<acc_t>(NAN);
      for (int k = 0; k < count; ++k) {
        const Pack<scalar_t, VEC> cell = *reinterpret_cast<const Pack<scalar_t, VEC>*>(
            base + taps.offset[k] + c0);
#pragma unroll
        for (int j = 0; j < VEC; ++j) acc[j] += taps.weight[k] * static_cast<acc_t>(cell.v[j]);
      }
      Pack<scalar_t, VEC> result;
#pragma unroll
      for (int j = 0; j < VEC; ++j) result.v[j] = static_cast<scalar_t>(acc[j]);
      *reinterpret_cast<Pack<scalar_t, VEC>*>(out + n * g.channels + c0) = result;
    }
  }
}

template <typename scalar_t, typename coord_t, typename index_t>
__global__ void gather_backward_kernel(const scalar_t* __restrict__ grad_out,
                                       const coord_t* __restrict__ coords,
                                       const index_t* __restrict__ batch_index, int64_t points,
                                       SampleMode mode, GridView g,
                                       at::opmath_type<scalar_t>* __restrict__ grad_grid) {
  using acc_t = at::opmath_type<scalar_t>;
  for (int64_t n = first_row(); n < points; n += row_stride()) {
    const int64_t b = batch_index[n];
    if (b < 0 || b >= g.batches) continue;
    const auto taps = sample_taps<acc_t>(static_cast<acc_t>(coords[2 * n]),
                                         static_cast<acc_t>(coords[2 * n + 1]), g.height, g.width,
                                         g.stride_h, g.stride_w, mode);
    if (!taps.finite || taps.count == 0) continue;
    const scalar_t* src = grad_out + n * g.channels;
    acc_t* base = grad_grid + b * g.stride_b;
    for (int64_t c = threadIdx.x; c < g.channels; c += blockDim.x) {
      const acc_t v = static_cast<acc_t>(src[c]);
      acc_t* cell = base + c * g.stride_c;
      for (int k = 0; k < taps.count; ++k) atomicAdd(cell + taps.offset[k], taps.weight[k] * v);
    }
  }
}

// The float4 form of gather_backward_kernel (sm_90 has a 16-byte atomicAdd of float4):
// one thread per 4 channels of a point, into a float32 buffer whose channels are contiguous
// and whose cells start on 4-float boundaries. Built for every target, but launched only on
// devices of compute capability 9 or newer; below sm_90 the kernel body is empty.
//
// Each row of threads walks a span of kBackwardSpan consecutive points and sums, in
// registers, the contributions of a run of points whose taps are the same cells (same
// frame, same offsets), issuing the atomics once per run instead of once per point. Points
// in sensor order share their BEV taps with the point before about 3 times in 4 (a mean run
// of 4.2 points in the Waymo-like frame; 1.03 in the cylindrical view), and the atomics on
// one cell from the many points of a pillar are what the kernel waited on.
constexpr int kBackwardSpan = 16;

template <typename grad_t, typename coord_t, typename index_t>
__global__ void gather_backward_float4_kernel(const grad_t* __restrict__ grad_out,
                                              const coord_t* __restrict__ coords,
                                              const index_t* __restrict__ batch_index,
                                              int64_t points, SampleMode mode, GridView g,
                                              float* __restrict__ grad_grid) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  const int64_t vectors = g.channels / 4;
  const int64_t spans = (points + kBackwardSpan - 1) / kBackwardSpan;
  for (int64_t span = first_row(); span < spans; span += row_stride()) {
    const int64_t begin = span * kBackwardSpan;
    const int64_t end = begin + kBackwardSpan < points ? begin + kBackwardSpan : points;
    for (int64_t v = threadIdx.x; v < vectors; v += blockDim.x) {
      const int64_t c0 = v * 4;
      // The pending run: its cells (run_base + run_offset[k], k < run_count) and their
      // sums. The tap loops run to 4 with a guard, unrolled, so that the arrays stay in
      // registers.
      float* run_base = nullptr;
      int run_count = 0;
      int64_t run_offset[4] = {0, 0, 0, 0};
      float4 sum[4] = {};
      for (int64_t n = begin; n < end; ++n) {
        const int64_t b = batch_index[n];
        if (b < 0 || b >= g.batches) continue;
        const auto taps = sample_taps<float>(static_cast<float>(coords[2 * n]),
                                             static_cast<float>(coords[2 * n + 1]), g.height,
                                             g.width, g.stride_h, g.stride_w, mode);
        if (!taps.finite || taps.count == 0) continue;
        float* base = grad_grid + b * g.stride_b;
        bool same = base == run_base && taps.count == run_count;
#pragma unroll
        for (int k = 0; k < 4; ++k)
          same = same && (k >= run_count || taps.offset[k] == run_offset[k]);
        if (!same) {
#pragma unroll
          for (int k = 0; k < 4; ++k) {
            if (k < run_count)
              atomicAdd(reinterpret_cast<float4*>(run_base + run_offset[k] + c0), sum[k]);
            run_offset[k] = k < taps.count ? taps.offset[k] : 0;
            sum[k] = make_float4(0.f, 0.f, 0.f, 0.f);
          }
          run_base = base;
          run_count = taps.count;
        }
        const Pack<grad_t, 4> up = *reinterpret_cast<const Pack<grad_t, 4>*>(grad_out +
                                                                             n * g.channels + c0);
        const float4 value = make_float4(static_cast<float>(up.v[0]), static_cast<float>(up.v[1]),
                                         static_cast<float>(up.v[2]), static_cast<float>(up.v[3]));
#pragma unroll
        for (int k = 0; k < 4; ++k) {
          const float w = k < taps.count ? taps.weight[k] : 0.f;
          sum[k].x += w * value.x;
          sum[k].y += w * value.y;
          sum[k].z += w * value.z;
          sum[k].w += w * value.w;
        }
      }
#pragma unroll
      for (int k = 0; k < 4; ++k)
        if (k < run_count)
          atomicAdd(reinterpret_cast<float4*>(run_base + run_offset[k] + c0), sum[k]);
    }
  }
#endif
}

// The owner-computes backward (see the header): keys, a stable sort, offsets, then cells.
//
// A point's key is its base cell in a [B, H + 1, W + 1] block of cells shifted by one, so
// that base row or column -1 (a point above or left of the first centres, which taps row or
// column 0) has one: key = (b * (H + 1) + y0 + 1) * (W + 1) + x0 + 1 < K = B * (H + 1) *
// (W + 1). A point with no tap (outside, a non-finite position, a frame outside [0, B))
// gets K, sorted past every real key. Cell (i, j) with base key k receives from the bases
// (i - 1, j - 1), (i - 1, j), (i, j - 1) and (i, j): keys k - W - 2, k - W - 1, k - 1 and
// k, two spans of consecutive keys.

// The base cell of a point where sample_taps puts its taps (the same float operations, so
// that a point is found by exactly the cells it taps): the top-left neighbour (bilinear)
// or the nearest cell. False where it has no tap.
template <typename acc_t>
__device__ __forceinline__ bool base_cell(acc_t x, acc_t y, int32_t height, int32_t width,
                                          SampleMode mode, int32_t& y0, int32_t& x0) {
  if (!(is_finite_value(x) && is_finite_value(y))) return false;
  const acc_t ix = x - acc_t(0.5);
  const acc_t iy = y - acc_t(0.5);
  if (mode == SampleMode::kNearest) {
    const acc_t rx = rint(ix), ry = rint(iy);
    if (!(rx >= acc_t(0) && rx <= acc_t(width - 1) && ry >= acc_t(0) && ry <= acc_t(height - 1)))
      return false;
    x0 = static_cast<int32_t>(rx);
    y0 = static_cast<int32_t>(ry);
    return true;
  }
  if (!(ix >= acc_t(-1) && ix < acc_t(width) && iy >= acc_t(-1) && iy < acc_t(height)))
    return false;
  x0 = static_cast<int32_t>(floor(ix));
  y0 = static_cast<int32_t>(floor(iy));
  return true;
}

// keys[n] = the key of point n (K where it has no tap), order[n] = n: the sort's input.
template <typename acc_t, typename coord_t, typename index_t>
__global__ void base_key_kernel(const coord_t* __restrict__ coords,
                                const index_t* __restrict__ batch_index, int32_t points,
                                SampleMode mode, int32_t batches, int32_t height, int32_t width,
                                int32_t no_key, int32_t* __restrict__ keys,
                                int32_t* __restrict__ order) {
  for (int64_t n = first_row(); n < points; n += row_stride()) {
    const int64_t b = batch_index[n];
    int32_t y0 = 0, x0 = 0;
    const bool tapped = b >= 0 && b < batches &&
                        base_cell(static_cast<acc_t>(coords[2 * n]),
                                  static_cast<acc_t>(coords[2 * n + 1]), height, width, mode, y0,
                                  x0);
    keys[n] = tapped ? (static_cast<int32_t>(b) * (height + 1) + y0 + 1) * (width + 1) + x0 + 1
                     : no_key;
    order[n] = static_cast<int32_t>(n);
  }
}

// offsets[k] = the first sorted position whose key is k or more, k in [0, K]: the points of
// key k are at [offsets[k], offsets[k + 1]). A binary search per key; neighbouring threads
// search neighbouring keys along the same path, so the reads come from cache.
__global__ void key_offsets_kernel(const int32_t* __restrict__ sorted_keys, int32_t points,
                                   int32_t no_key, int32_t* __restrict__ offsets) {
  for (int64_t k = first_row(); k <= no_key; k += row_stride()) {
    int32_t lo = 0, hi = points;
    while (lo < hi) {
      const int32_t mid = lo + (hi - lo) / 2;
      if (sorted_keys[mid] < k) {
        lo = mid + 1;
      } else {
        hi = mid;
      }
    }
    offsets[k] = lo;
  }
}

// One thread per VEC channels of a cell of a gradient whose cells take VEC-vectors (as in
// gather_vector_kernel): the sum over the points that tap the cell, in sorted order,
// written once. A point's weight for this cell is recomputed as sample_taps computes it
// (column weight times row weight, from tx = ix - floor(ix) and ty): which column and row
// of the point's four the cell is follows from the span it is found in.
template <typename grad_t, typename coord_t, int VEC>
__global__ void gather_backward_cell_kernel(const grad_t* __restrict__ grad_out,
                                            const coord_t* __restrict__ coords,
                                            const int32_t* __restrict__ order,
                                            const int32_t* __restrict__ offsets, SampleMode mode,
                                            GridView g, grad_t* __restrict__ grad_grid) {
  using acc_t = at::opmath_type<grad_t>;
  const int32_t height = static_cast<int32_t>(g.height);
  const int32_t width = static_cast<int32_t>(g.width);
  const int64_t cells = g.batches * g.height * g.width;
  const int64_t vectors = g.channels / VEC;
  const bool bilinear = mode == SampleMode::kBilinear;
  for (int64_t row = first_row(); row < cells; row += row_stride()) {
    const int32_t cell = static_cast<int32_t>(row);
    const int32_t j = cell % width;
    const int32_t i = cell / width % height;
    const int32_t b = cell / width / height;
    const int32_t key = (b * (height + 1) + i + 1) * (width + 1) + j + 1;
    // Span s (0: bases in row i - 1, 1: in row i) is [first[s], last[s]); points before
    // split[s] have their base in column j - 1, so this cell is their right column.
    int32_t first[2], split[2], last[2];
    if (bilinear) {
      first[0] = offsets[key - width - 2];
      split[0] = offsets[key - width - 1];
      last[0] = offsets[key - width];
      first[1] = offsets[key - 1];
    } else {
      first[0] = split[0] = last[0] = 0;
    }
    split[1] = offsets[key];
    last[1] = offsets[key + 1];
    if (!bilinear) first[1] = split[1];
    grad_t* dst = grad_grid + b * g.stride_b + i * g.stride_h + j * g.stride_w;
    for (int64_t v = threadIdx.x; v < vectors; v += blockDim.x) {
      const int64_t c0 = v * VEC;
      acc_t acc[VEC];
#pragma unroll
      for (int c = 0; c < VEC; ++c) acc[c] = acc_t(0);
#pragma unroll
      for (int s = 0; s < 2; ++s) {
        for (int32_t p = first[s]; p < last[s]; ++p) {
          const int64_t n = order[p];
          acc_t w = acc_t(1);
          if (bilinear) {
            const acc_t ix = static_cast<acc_t>(coords[2 * n]) - acc_t(0.5);
            const acc_t iy = static_cast<acc_t>(coords[2 * n + 1]) - acc_t(0.5);
            const acc_t tx = ix - floor(ix);
            const acc_t ty = iy - floor(iy);
            w = (p < split[s] ? tx : acc_t(1) - tx) * (s == 0 ? ty : acc_t(1) - ty);
          }
          const Pack<grad_t, VEC> up = *reinterpret_cast<const Pack<grad_t, VEC>*>(
              grad_out + n * g.channels + c0);
#pragma unroll
          for (int c = 0; c < VEC; ++c) acc[c] += w * static_cast<acc_t>(up.v[c]);
        }
      }
      Pack<grad_t, VEC> result;
#pragma unroll
      for (int c = 0; c < VEC; ++c) result.v[c] = static_cast<grad_t>(acc[c]);
      *reinterpret_cast<Pack<grad_t, VEC>*>(dst + c0) = result;
    }
  }
}

// A [points, lanes] launch whose lanes (channels or channel vectors) leave the fewest
// threads idle: 48 vectors (384 bf16 channels) take 16 threads three times rather than 32
// threads twice with half of them idle the second time.
RowLaunch lane_launch(int64_t points, int64_t lanes) {
  RowLaunch launch = row_launch(points, lanes);
  int best = static_cast<int>(launch.block.x);
  auto idle = [&](int tx) { return (lanes + tx - 1) / tx * tx - lanes; };
  for (int tx = best / 2; tx >= 8; tx /= 2)
    if (idle(tx) < idle(best)) best = tx;
  if (best == static_cast<int>(launch.block.x)) return launch;
  return row_launch_with(points, best);
}

// The widest vector (at most 16 bytes) in which a grid's cells can be read: channels
// contiguous, and the channel count, every other stride and the first cell on its
// boundary. 1: the strided kernel.
template <typename scalar_t>
int gather_vector_width(const scalar_t* data, const GridView& g) {
  if (g.stride_c != 1) return 1;
  int vec = 16 / static_cast<int>(sizeof(scalar_t));
  auto fits = [&](int v) {
    return g.channels % v == 0 && g.stride_b % v == 0 && g.stride_h % v == 0 &&
           g.stride_w % v == 0 && reinterpret_cast<uintptr_t>(data) % (v * sizeof(scalar_t)) == 0;
  };
  return fits(vec) ? vec : 1;
}

// The compute capability's major number of a device (9 for sm_90).
int compute_capability_major(int device) {
  int major = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&major, cudaDevAttrComputeCapabilityMajor, device));
  return major;
}

// The backward's kernel: the float4 one where chosen (a float32 buffer only), else the
// one-channel one.
template <typename grad_t, typename coord_t, typename index_t>
void launch_gather_backward(const RowLaunch& launch, bool float4_atomics, cudaStream_t stream,
                            const grad_t* grad_out, const coord_t* coords,
                            const index_t* batch_index, int64_t points, SampleMode mode,
                            const GridView& g, at::opmath_type<grad_t>* grad_grid) {
  if constexpr (std::is_same_v<at::opmath_type<grad_t>, float>) {
    if (float4_atomics) {
      gather_backward_float4_kernel<grad_t, coord_t, index_t>
          <<<launch.grid, launch.block, 0, stream>>>(grad_out, coords, batch_index, points, mode, g,
                                                     grad_grid);
      return;
    }
  }
  gather_backward_kernel<grad_t, coord_t, index_t><<<launch.grid, launch.block, 0, stream>>>(
      grad_out, coords, batch_index, points, mode, g, grad_grid);
}

at::Tensor bilinear_gather_cuda(const at::Tensor& grid, const at::Tensor& coords,
                                const at::Tensor& batch_index, c10::string_view mode_name) {
  constexpr const char* op = "bilinear_gather";
  check_gather_args(grid, coords, batch_index);
  const SampleMode mode = parse_sample_mode(mode_name, op);
  const int64_t points = coords.size(0);
  const int64_t channels = grid.size(1);
  c10::cuda::CUDAGuard guard(grid.device());
  at::Tensor out = at::empty({points, channels}, grid.options());
  if (points == 0 || channels == 0) return out;

  const at::Tensor xy = coords.contiguous();
  const at::Tensor bidx = batch_index.contiguous();
  const GridView g = view_of(grid);
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, grid.scalar_type(), "bilinear_gather_cuda", [&] {
        using grid_t = scalar_t;
        constexpr int kVec = 16 / sizeof(grid_t);
        const grid_t* grid_p = grid.data_ptr<grid_t>();
        const bool vector = gather_vector_width(grid_p, g) == kVec;
        const RowLaunch launch = vector ? lane_launch(points, channels / kVec)
                                        : row_launch(points, channels);
        AT_DISPATCH_FLOATING_TYPES(xy.scalar_type(), "bilinear_gather_cuda_coords", [&] {
          using coord_t = scalar_t;
          AT_DISPATCH_INDEX_TYPES(bidx.scalar_type(), "bilinear_gather_cuda_batch", [&] {
            if (vector) {
              gather_vector_kernel<grid_t, coord_t, index_t, kVec>
                  <<<launch.grid, launch.block, 0, stream>>>(grid_p, g, xy.data_ptr<coord_t>(),
                                                             bidx.data_ptr<index_t>(), points, mode,
                                                             out.data_ptr<grid_t>());
            } else {
              gather_kernel<grid_t, coord_t, index_t><<<launch.grid, launch.block, 0, stream>>>(
                  grid_p, g, xy.data_ptr<coord_t>(), bidx.data_ptr<index_t>(), points, mode,
                  out.data_ptr<grid_t>());
            }
            C10_CUDA_KERNEL_LAUNCH_CHECK();
          });
        });
      });
  return out;
}

// Whether the owner-computes backward applies: a gradient whose cells take 16-byte vectors
// (channels-last, as for gather_vector_kernel), grad_out rows on the same boundaries, and
// the keys (with the one for no tap) and the point indices in int32.
template <typename grad_t>
bool owner_computes(const at::Tensor& grad_grid, const at::Tensor& go) {
  constexpr int kVec = 16 / sizeof(grad_t);
  const GridView g = view_of(grad_grid);
  const int64_t keys = g.batches * (g.height + 1) * (g.width + 1);
  constexpr int64_t kMax = std::numeric_limits<int32_t>::max();
  return gather_vector_width(grad_grid.data_ptr<grad_t>(), g) == kVec &&
         reinterpret_cast<uintptr_t>(go.data_ptr()) % 16 == 0 && keys < kMax && go.size(0) <= kMax;
}

// The owner-computes backward into grad_grid (no zeros needed: every cell is written).
template <typename grad_t>
void owner_computes_backward(const at::Tensor& go, const at::Tensor& xy, const at::Tensor& bidx,
                             SampleMode mode, cudaStream_t stream, at::Tensor& grad_grid) {
  using acc_t = at::opmath_type<grad_t>;
  constexpr int kVec = 16 / sizeof(grad_t);
  const GridView g = view_of(grad_grid);
  const int32_t points = static_cast<int32_t>(xy.size(0));
  const int32_t no_key = static_cast<int32_t>(g.batches * (g.height + 1) * (g.width + 1));
  const auto int32 = go.options().dtype(at::kInt);
  at::Tensor keys = at::empty({points}, int32);
  at::Tensor order = at::empty({points}, int32);
  AT_DISPATCH_FLOATING_TYPES(xy.scalar_type(), "bilinear_gather_backward_cuda_keys", [&] {
    using coord_t = scalar_t;
    AT_DISPATCH_INDEX_TYPES(bidx.scalar_type(), "bilinear_gather_backward_cuda_keys_batch", [&] {
      const RowLaunch launch = row_launch(points, 1);
      base_key_kernel<acc_t, coord_t, index_t><<<launch.grid, launch.block, 0, stream>>>(
          xy.data_ptr<coord_t>(), bidx.data_ptr<index_t>(), points, mode,
          static_cast<int32_t>(g.batches), static_cast<int32_t>(g.height),
          static_cast<int32_t>(g.width), no_key, keys.data_ptr<int32_t>(),
          order.data_ptr<int32_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });

  // Stable: the points of one key keep their index order, which fixes every cell's sum.
  at::Tensor sorted_keys = at::empty({points}, int32);
  at::Tensor sorted_order = at::empty({points}, int32);
  int end_bit = 1;
  while ((int64_t(1) << end_bit) <= no_key) ++end_bit;
  size_t temp_bytes = 0;
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(
      nullptr, temp_bytes, keys.data_ptr<int32_t>(), sorted_keys.data_ptr<int32_t>(),
      order.data_ptr<int32_t>(), sorted_order.data_ptr<int32_t>(), points, 0, end_bit, stream));
  // (At least a byte: a null temp_storage would make the second call a size query again.)
  at::Tensor temp = at::empty({static_cast<int64_t>(std::max<size_t>(temp_bytes, 1))},
                              go.options().dtype(at::kByte));
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(
      temp.data_ptr(), temp_bytes, keys.data_ptr<int32_t>(), sorted_keys.data_ptr<int32_t>(),
      order.data_ptr<int32_t>(), sorted_order.data_ptr<int32_t>(), points, 0, end_bit, stream));

  at::Tensor offsets = at::empty({int64_t(no_key) + 1}, int32);
  const RowLaunch key_launch = row_launch(int64_t(no_key) + 1, 1);
  key_offsets_kernel<<<key_launch.grid, key_launch.block, 0, stream>>>(
      sorted_keys.data_ptr<int32_t>(), points, no_key, offsets.data_ptr<int32_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();

  const RowLaunch launch = lane_launch(g.batches * g.height * g.width, g.channels / kVec);
  AT_DISPATCH_FLOATING_TYPES(xy.scalar_type(), "bilinear_gather_backward_cuda_cells", [&] {
    using coord_t = scalar_t;
    gather_backward_cell_kernel<grad_t, coord_t, kVec><<<launch.grid, launch.block, 0, stream>>>(
        go.data_ptr<grad_t>(), xy.data_ptr<coord_t>(), sorted_order.data_ptr<int32_t>(),
        offsets.data_ptr<int32_t>(), mode, g, grad_grid.data_ptr<grad_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

// The atomic backward into grad_grid, summing half gradients in a float32 buffer.
template <typename grad_t>
void atomic_backward(const at::Tensor& go, const at::Tensor& xy, const at::Tensor& bidx,
                     SampleMode mode, cudaStream_t stream, at::Tensor& grad_grid) {
  using acc_t = at::opmath_type<grad_t>;
  constexpr bool half = !std::is_same_v<acc_t, grad_t>;
  const int64_t points = xy.size(0);
  const int64_t channels = grad_grid.size(1);
  // Half gradients are summed in float32 and copied over grad_grid at the end, so grad_grid
  // itself needs no zeros then (a canvas-sized fill: 0.16 ms at batch 8 on an H100).
  at::Tensor acc = half ? at::empty_like(grad_grid, grad_grid.options().dtype(at::kFloat)).zero_()
                        : grad_grid.zero_();
  const GridView g = view_of(acc);
  // The float4 atomics: sm_90 and newer, a float32 buffer, and 4-channel vectors in both
  // the buffer and grad_out.
  const bool float4_atomics = compute_capability_major(go.get_device()) >= 9 &&
                              acc.scalar_type() == at::kFloat &&
                              gather_vector_width(acc.data_ptr<float>(), g) >= 4 &&
                              reinterpret_cast<uintptr_t>(go.data_ptr()) %
                                      (4 * go.element_size()) ==
                                  0;
  // The float4 kernel's rows are spans of points (see gather_backward_float4_kernel).
  const RowLaunch launch = float4_atomics
                               ? lane_launch((points + kBackwardSpan - 1) / kBackwardSpan,
                                             channels / 4)
                               : row_launch(points, channels);
  AT_DISPATCH_FLOATING_TYPES(xy.scalar_type(), "bilinear_gather_backward_cuda_coords", [&] {
    using coord_t = scalar_t;
    AT_DISPATCH_INDEX_TYPES(bidx.scalar_type(), "bilinear_gather_backward_cuda_batch", [&] {
      launch_gather_backward<grad_t, coord_t, index_t>(
          launch, float4_atomics, stream, go.data_ptr<grad_t>(), xy.data_ptr<coord_t>(),
          bidx.data_ptr<index_t>(), points, mode, g, acc.data_ptr<acc_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  if (half) grad_grid.copy_(acc);
}

at::Tensor bilinear_gather_backward_cuda(const at::Tensor& grad_out, const at::Tensor& coords,
                                         const at::Tensor& batch_index, at::IntArrayRef grid_size,
                                         c10::string_view mode_name, bool channels_last) {
  constexpr const char* op = "bilinear_gather_backward";
  check_gather_backward_args(grad_out, coords, batch_index, grid_size);
  const SampleMode mode = parse_sample_mode(mode_name, op);
  c10::cuda::CUDAGuard guard(grad_out.device());
  const auto format = channels_last ? at::MemoryFormat::ChannelsLast : at::MemoryFormat::Contiguous;
  // (at::zeros would drop the memory format.)
  at::Tensor grad_grid = at::empty(grid_size, grad_out.options(), format);
  if (coords.size(0) == 0 || grad_grid.numel() == 0) {
    grad_grid.zero_();
    return grad_grid;
  }
  const at::Tensor go = grad_out.contiguous();
  const at::Tensor xy = coords.contiguous();
  const at::Tensor bidx = batch_index.contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, go.scalar_type(), "bilinear_gather_backward_cuda", [&] {
        if (owner_computes<scalar_t>(grad_grid, go)) {
          owner_computes_backward<scalar_t>(go, xy, bidx, mode, stream, grad_grid);
        } else {
          atomic_backward<scalar_t>(go, xy, bidx, mode, stream, grad_grid);
        }
      });
  return grad_grid;
}

}  // namespace
}  // namespace pillar_ext

TORCH_LIBRARY_IMPL(pillar_ext, CUDA, m) {
  m.impl("bilinear_gather", &pillar_ext::bilinear_gather_cuda);
  m.impl("bilinear_gather_backward", &pillar_ext::bilinear_gather_backward_cuda);
}
