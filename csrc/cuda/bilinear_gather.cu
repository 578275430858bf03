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
// Backward: the same threads atomicAdd weight * grad_out into the gradient, laid out like
// the grid; half gradients are summed in a float32 buffer and rounded once at the end.
// On sm_90 a channels-last float32 buffer takes 4 channels per atomicAdd (the float4
// overload, with the points of a run on the same cells summed in registers first); elsewhere
// one. The float sums are in no fixed order (atomics), so the last bits may vary run to run.
//
// A point whose batch_index lies outside [0, B) is treated as outside the grid (zeros, no
// gradient): the kernels never read or write out of bounds. The Python wrapper reports such
// indices before launching.

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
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

at::Tensor bilinear_gather_backward_cuda(const at::Tensor& grad_out, const at::Tensor& coords,
                                         const at::Tensor& batch_index, at::IntArrayRef grid_size,
                                         c10::string_view mode_name, bool channels_last) {
  constexpr const char* op = "bilinear_gather_backward";
  check_gather_backward_args(grad_out, coords, batch_index, grid_size);
  const SampleMode mode = parse_sample_mode(mode_name, op);
  const int64_t points = coords.size(0);
  const int64_t channels = grid_size[1];
  c10::cuda::CUDAGuard guard(grad_out.device());
  const auto format = channels_last ? at::MemoryFormat::ChannelsLast : at::MemoryFormat::Contiguous;
  // (at::zeros would drop the memory format.)
  at::Tensor grad_grid = at::empty(grid_size, grad_out.options(), format);
  const bool half = grad_out.scalar_type() == at::kHalf || grad_out.scalar_type() == at::kBFloat16;
  if (points == 0 || grad_grid.numel() == 0 || !half) grad_grid.zero_();
  if (points == 0 || grad_grid.numel() == 0) return grad_grid;

  // Half gradients are summed in float32 and copied over grad_grid at the end, so grad_grid
  // itself needs no zeros then (a canvas-sized fill: 0.16 ms at batch 8 on an H100).
  at::Tensor acc = half ? at::empty(grid_size, grad_out.options().dtype(at::kFloat), format).zero_()
                        : grad_grid;
  const at::Tensor go = grad_out.contiguous();
  const at::Tensor xy = coords.contiguous();
  const at::Tensor bidx = batch_index.contiguous();
  const GridView g = view_of(acc);
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  // The float4 atomics: sm_90 and newer, a float32 buffer, and 4-channel vectors in both
  // the buffer and grad_out.
  const bool float4_atomics = compute_capability_major(grad_out.get_device()) >= 9 &&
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
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, go.scalar_type(), "bilinear_gather_backward_cuda", [&] {
        using grad_t = scalar_t;
        using acc_t = at::opmath_type<grad_t>;
        AT_DISPATCH_FLOATING_TYPES(xy.scalar_type(), "bilinear_gather_backward_cuda_coords", [&] {
          using coord_t = scalar_t;
          AT_DISPATCH_INDEX_TYPES(bidx.scalar_type(), "bilinear_gather_backward_cuda_batch", [&] {
            launch_gather_backward<grad_t, coord_t, index_t>(
                launch, float4_atomics, stream, go.data_ptr<grad_t>(), xy.data_ptr<coord_t>(),
                bidx.data_ptr<index_t>(), points, mode, g, acc.data_ptr<acc_t>());
            C10_CUDA_KERNEL_LAUNCH_CHECK();
          });
        });
      });
  if (half) grad_grid.copy_(acc);
  return grad_grid;
}

}  // namespace
}  // namespace pillar_ext

TORCH_LIBRARY_IMPL(pillar_ext, CUDA, m) {
  m.impl("bilinear_gather", &pillar_ext::bilinear_gather_cuda);
  m.impl("bilinear_gather_backward", &pillar_ext::bilinear_gather_backward_cuda);
}
