// Argument checks of bilinear_gather and its backward, shared by the CPU and CUDA kernels
// so that both report the same thing.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>

#include <string>

#include "bilinear_sampling.h"

namespace pillar_ext {

inline SampleMode parse_sample_mode(c10::string_view mode, const char* op) {
  const std::string name(mode);
  if (name == "bilinear") return SampleMode::kBilinear;
  if (name == "nearest") return SampleMode::kNearest;
  TORCH_CHECK(false, op, ": mode must be \"bilinear\" or \"nearest\", got \"", name, "\"");
}

inline void check_sample_points(const at::Tensor& coords, const at::Tensor& batch_index,
                                const char* op) {
  TORCH_CHECK(coords.dim() == 2 && coords.size(1) == 2, op, ": coords must be [N, 2], got shape ",
              coords.sizes());
  TORCH_CHECK(coords.scalar_type() == at::kFloat || coords.scalar_type() == at::kDouble, op,
              ": coords must be float32 or float64, got ", coords.scalar_type());
  TORCH_CHECK(batch_index.dim() == 1, op, ": batch_index must be 1-D [N], got shape ",
              batch_index.sizes());
  TORCH_CHECK(batch_index.scalar_type() == at::kLong || batch_index.scalar_type() == at::kInt, op,
              ": batch_index must be int64 or int32, got ", batch_index.scalar_type());
  TORCH_CHECK(batch_index.size(0) == coords.size(0), op,
              ": batch_index must have one entry per row of coords (", coords.size(0), "), got ",
              batch_index.size(0));
  TORCH_CHECK(coords.device() == batch_index.device(), op,
              ": coords and batch_index must be on one device, got ", coords.device(), " and ",
              batch_index.device());
}

inline void check_gather_args(const at::Tensor& grid, const at::Tensor& coords,
                              const at::Tensor& batch_index) {
  constexpr const char* op = "bilinear_gather";
  TORCH_CHECK(grid.dim() == 4, op, ": grid must be 4-D [B, C, H, W], got shape ", grid.sizes());
  TORCH_CHECK(at::isFloatingType(grid.scalar_type()), op,
              ": grid must be float16, bfloat16, float32 or float64, got ", grid.scalar_type());
  check_sample_points(coords, batch_index, op);
  TORCH_CHECK(grid.device() == coords.device(), op, ": grid and coords must be on one device, got ",
              grid.device(), " and ", coords.device());
}

inline void check_gather_backward_args(const at::Tensor& grad_out, const at::Tensor& coords,
                                       const at::Tensor& batch_index, at::IntArrayRef grid_size) {
  constexpr const char* op = "bilinear_gather_backward";
  TORCH_CHECK(grid_size.size() == 4, op, ": grid_size must be [B, C, H, W], got ", grid_size);
  for (const int64_t d : grid_size) {
    TORCH_CHECK(d >= 0, op, ": grid_size must be non-negative, got ", grid_size);
  }
  check_sample_points(coords, batch_index, op);
  const int64_t points = coords.size(0);
  TORCH_CHECK(grad_out.dim() == 2 && grad_out.size(0) == points && grad_out.size(1) == grid_size[1],
              op, ": grad_out must be [N, C] = [", points, ", ", grid_size[1], "], got shape ",
              grad_out.sizes());
  TORCH_CHECK(at::isFloatingType(grad_out.scalar_type()), op,
              ": grad_out must be a float tensor, got ", grad_out.scalar_type());
  TORCH_CHECK(grad_out.device() == coords.device(), op,
              ": grad_out and coords must be on one device, got ", grad_out.device(), " and ",
              coords.device());
}

}  // namespace pillar_ext
