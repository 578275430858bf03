// Argument checks of scatter_max and its backward, shared by the CPU and CUDA kernels so
// that both report the same thing.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>

namespace pillar_ext {

inline void check_scatter_index(const at::Tensor& index, int64_t rows, const char* op) {
  TORCH_CHECK(index.dim() == 1, op, ": index must be 1-D [N], got shape ", index.sizes());
  TORCH_CHECK(index.scalar_type() == at::kLong || index.scalar_type() == at::kInt, op,
              ": index must be int64 or int32, got ", index.scalar_type());
  TORCH_CHECK(index.size(0) == rows, op, ": index must have one entry per row of src (", rows,
              "), got ", index.size(0));
}

// op: the name the messages give ("scatter_max", "scatter_max_values" or
// "scatter_max_winners").
inline void check_scatter_max_args(const at::Tensor& src, const at::Tensor& index,
                                   int64_t num_segments, const char* op) {
  TORCH_CHECK(src.dim() == 2, op, ": src must be 2-D [N, C], got shape ", src.sizes());
  TORCH_CHECK(at::isFloatingType(src.scalar_type()), op,
              ": src must be float16, bfloat16, float32 or float64, got ", src.scalar_type());
  TORCH_CHECK(num_segments >= 0, op, ": num_segments must be >= 0, got ", num_segments);
  check_scatter_index(index, src.size(0), op);
  TORCH_CHECK(src.device() == index.device(), op, ": src and index must be on one device, got ",
              src.device(), " and ", index.device());
}

inline void check_scatter_max_backward_args(const at::Tensor& grad_out, const at::Tensor& argmax,
                                            const at::Tensor& index) {
  constexpr const char* op = "scatter_max_backward";
  TORCH_CHECK(grad_out.dim() == 2, op, ": grad_out must be 2-D [S, C], got shape ",
              grad_out.sizes());
  TORCH_CHECK(at::isFloatingType(grad_out.scalar_type()), op,
              ": grad_out must be a float tensor, got ", grad_out.scalar_type());
  TORCH_CHECK(argmax.scalar_type() == at::kLong, op, ": argmax must be int64, got ",
              argmax.scalar_type());
  TORCH_CHECK(argmax.sizes() == grad_out.sizes(), op, ": argmax must have the shape of grad_out ",
              grad_out.sizes(), ", got ", argmax.sizes());
  TORCH_CHECK(index.dim() == 1, op, ": index must be 1-D [N], got shape ", index.sizes());
  TORCH_CHECK(index.scalar_type() == at::kLong || index.scalar_type() == at::kInt, op,
              ": index must be int64 or int32, got ", index.scalar_type());
  TORCH_CHECK(grad_out.device() == argmax.device() && grad_out.device() == index.device(), op,
              ": grad_out, argmax and index must be on one device, got ", grad_out.device(), ", ",
              argmax.device(), " and ", index.device());
}

inline void check_scatter_max_winners_backward_args(const at::Tensor& grad_out,
                                                    const at::Tensor& winners,
                                                    const at::Tensor& index) {
  constexpr const char* op = "scatter_max_winners_backward";
  TORCH_CHECK(grad_out.dim() == 2, op, ": grad_out must be 2-D [S, C], got shape ",
              grad_out.sizes());
  TORCH_CHECK(at::isFloatingType(grad_out.scalar_type()), op,
              ": grad_out must be a float tensor, got ", grad_out.scalar_type());
  TORCH_CHECK(winners.scalar_type() == at::kBool, op, ": winners must be bool, got ",
              winners.scalar_type());
  TORCH_CHECK(index.dim() == 1, op, ": index must be 1-D [N], got shape ", index.sizes());
  TORCH_CHECK(index.scalar_type() == at::kLong || index.scalar_type() == at::kInt, op,
              ": index must be int64 or int32, got ", index.scalar_type());
  TORCH_CHECK(
      winners.dim() == 2 && winners.size(0) == index.size(0) && winners.size(1) == grad_out.size(1),
      op, ": winners must be [N, C] = [", index.size(0), ", ", grad_out.size(1),
      "] (index's rows, grad_out's channels), got shape ", winners.sizes());
  TORCH_CHECK(grad_out.device() == winners.device() && grad_out.device() == index.device(), op,
              ": grad_out, winners and index must be on one device, got ", grad_out.device(), ", ",
              winners.device(), " and ", index.device());
}

}  // namespace pillar_ext
