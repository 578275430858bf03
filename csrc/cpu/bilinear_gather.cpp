// bilinear_gather on the CPU: sampling a [B, C, H, W] grid at point positions.
//
// The grid is read through its strides, so every memory format works without a copy; the
// inner loop over channels is contiguous (and vectorises) for channels-last grids.
// Forward: parallel over points. Backward: parallel over blocks of channels, each thread
// visiting every point in order, so that no two threads add into the same cell and the
// sums do not depend on the number of threads. Half grids accumulate in float32, float64
// grids in float64.

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>
#include <string>

#include "../bilinear_gather_args.h"

namespace pillar_ext {
namespace {

// Channels accumulated at once in a local buffer by the forward loop.
constexpr int64_t kChannelTile = 64;
// Channels per task of the backward: 16 floats fill a 64-byte cache line, so threads do
// not share lines of a channels-last gradient.
constexpr int64_t kChannelBlock = 16;

int64_t checked_batch(int64_t b, int64_t batches, int64_t n, const char* op) {
  TORCH_CHECK(b >= 0 && b < batches, op, ": batch_index must lie in [0, ", batches,
              ") (the grid batch), found ", b, " at point ", n);
  return b;
}

// out[c] = sum_k weight_k * grid[offset_k + c * stride_c] for c in [0, channels).
template <typename scalar_t, typename acc_t, bool kUnitStride>
void gather_point(const scalar_t* grid, int64_t stride_c, int64_t channels, const Taps<acc_t>& taps,
                  scalar_t* out) {
  acc_t acc[kChannelTile];
  for (int64_t c0 = 0; c0 < channels; c0 += kChannelTile) {
    const int64_t width = std::min(kChannelTile, channels - c0);
    for (int64_t c = 0; c < width; ++c) acc[c] = acc_t(0);
    for (int k = 0; k < taps.count; ++k) {
      const acc_t w = taps.weight[k];
      const scalar_t* g = grid + taps.offset[k] + c0 * (kUnitStride ? 1 : stride_c);
      for (int64_t c = 0; c < width; ++c) {
        acc[c] += w * static_cast<acc_t>(g[kUnitStride ? c : c * stride_c]);
      }
    }
    for (int64_t c = 0; c < width; ++c) out[c0 + c] = static_cast<scalar_t>(acc[c]);
  }
}

at::Tensor bilinear_gather_cpu(const at::Tensor& grid, const at::Tensor& coords,
                               const at::Tensor& batch_index, c10::string_view mode_name) {
  constexpr const char* op = "bilinear_gather";
  check_gather_args(grid, coords, batch_index);
  const SampleMode mode = parse_sample_mode(mode_name, op);
  const int64_t batches = grid.size(0), channels = grid.size(1);
  const int64_t height = grid.size(2), width = grid.size(3);
  const int64_t points = coords.size(0);
  at::Tensor out = at::empty({points, channels}, grid.options());
  if (points == 0 || channels == 0) return out;

  const at::Tensor xy = coords.contiguous();
  const at::Tensor bidx = batch_index.contiguous();
  const int64_t s_b = grid.stride(0), s_c = grid.stride(1);
  const int64_t s_h = grid.stride(2), s_w = grid.stride(3);
  const int64_t grain = std::max<int64_t>(1, (1 << 14) / channels);

  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, grid.scalar_type(), "bilinear_gather_cpu", [&] {
        using grid_t = scalar_t;
        using acc_t = at::opmath_type<grid_t>;
        const grid_t* grid_p = grid.data_ptr<grid_t>();
        grid_t* out_p = out.data_ptr<grid_t>();
        AT_DISPATCH_FLOATING_TYPES(xy.scalar_type(), "bilinear_gather_cpu_coords", [&] {
          const scalar_t* xy_p = xy.data_ptr<scalar_t>();
          AT_DISPATCH_INDEX_TYPES(bidx.scalar_type(), "bilinear_gather_cpu_batch", [&] {
            const index_t* b_p = bidx.data_ptr<index_t>();
            at::parallel_for(0, points, grain, [&](int64_t n0, int64_t n1) {
              for (int64_t n = n0; n < n1; ++n) {
                const int64_t b = checked_batch(b_p[n], batches, n, op);
                grid_t* dst = out_p + n * channels;
                const auto taps = sample_taps<acc_t>(static_cast<acc_t>(xy_p[2 * n]),
                                                     static_cast<acc_t>(xy_p[2 * n + 1]), height,
                                                     width, s_h, s_w, mode);
                if (!taps.finite) {
                  std::fill(dst, dst + channels, std::numeric_limits<grid_t>::quiet_NaN());
                } else if (s_c == 1) {
                  gather_point<grid_t, acc_t, true>(grid_p + b * s_b, 1, channels, taps, dst);
                } else {
                  gather_point<grid_t, acc_t, false>(grid_p + b * s_b, s_c, channels, taps, dst);
                }
              }
            });
          });
        });
      });
  return out;
}

at::Tensor bilinear_gather_backward_cpu(const at::Tensor& grad_out, const at::Tensor& coords,
                                        const at::Tensor& batch_index, at::IntArrayRef grid_size,
                                        c10::string_view mode_name, bool channels_last) {
  constexpr const char* op = "bilinear_gather_backward";
  check_gather_backward_args(grad_out, coords, batch_index, grid_size);
  const SampleMode mode = parse_sample_mode(mode_name, op);
  const int64_t batches = grid_size[0], channels = grid_size[1];
  const int64_t height = grid_size[2], width = grid_size[3];
  const int64_t points = coords.size(0);
  const auto format = channels_last ? at::MemoryFormat::ChannelsLast : at::MemoryFormat::Contiguous;
  // (at::zeros would drop the memory format.)
  at::Tensor grad_grid = at::empty(grid_size, grad_out.options(), format);
  const bool half = grad_out.scalar_type() == at::kHalf || grad_out.scalar_type() == at::kBFloat16;
  if (points == 0 || grad_grid.numel() == 0 || !half) grad_grid.zero_();
  if (points == 0 || grad_grid.numel() == 0) return grad_grid;

  // Half gradients are summed in float32 and rounded once at the end (over all of
  // grad_grid, which therefore needs no zeros of its own).
  at::Tensor acc = half ? at::empty(grid_size, grad_out.options().dtype(at::kFloat), format).zero_()
                        : grad_grid;
  const at::Tensor go = grad_out.contiguous();
  const at::Tensor xy = coords.contiguous();
  const at::Tensor bidx = batch_index.contiguous();
  const int64_t s_b = acc.stride(0), s_c = acc.stride(1), s_h = acc.stride(2), s_w = acc.stride(3);
  const int64_t blocks = (channels + kChannelBlock - 1) / kChannelBlock;

  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, go.scalar_type(), "bilinear_gather_backward_cpu", [&] {
        using grad_t = scalar_t;
        using acc_t = at::opmath_type<grad_t>;
        const grad_t* go_p = go.data_ptr<grad_t>();
        acc_t* acc_p = acc.data_ptr<acc_t>();
        AT_DISPATCH_FLOATING_TYPES(xy.scalar_type(), "bilinear_gather_backward_cpu_coords", [&] {
          const scalar_t* xy_p = xy.data_ptr<scalar_t>();
          AT_DISPATCH_INDEX_TYPES(bidx.scalar_type(), "bilinear_gather_backward_cpu_batch", [&] {
            const index_t* b_p = bidx.data_ptr<index_t>();
            at::parallel_for(0, blocks, 1, [&](int64_t k0, int64_t k1) {
              const int64_t c0 = k0 * kChannelBlock;
              const int64_t c1 = std::min(channels, k1 * kChannelBlock);
              for (int64_t n = 0; n < points; ++n) {
                const int64_t b = checked_batch(b_p[n], batches, n, op);
                const auto taps = sample_taps<acc_t>(static_cast<acc_t>(xy_p[2 * n]),
                                                     static_cast<acc_t>(xy_p[2 * n + 1]), height,
                                                     width, s_h, s_w, mode);
                // Non-finite positions pass no gradient (their output is NaN whatever the grid).
                if (!taps.finite) continue;
                const grad_t* g = go_p + n * channels;
                for (int k = 0; k < taps.count; ++k) {
                  acc_t* dst = acc_p + b * s_b + taps.offset[k];
                  const acc_t w = taps.weight[k];
                  if (s_c == 1) {
                    for (int64_t c = c0; c < c1; ++c) dst[c] += w * static_cast<acc_t>(g[c]);
                  } else {
                    for (int64_t c = c0; c < c1; ++c) dst[c * s_c] += w * static_cast<acc_t>(g[c]);
                  }
                }
              }
            });
          });
        });
      });
  if (half) grad_grid.copy_(acc);
  return grad_grid;
}

}  // namespace
}  // namespace pillar_ext

TORCH_LIBRARY_IMPL(pillar_ext, CPU, m) {
  m.impl("bilinear_gather", &pillar_ext::bilinear_gather_cpu);
  m.impl("bilinear_gather_backward", &pillar_ext::bilinear_gather_backward_cpu);
}
