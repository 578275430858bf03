// Argument checks of batch_norm_relu and its backward, and the per-element arithmetic both
// backends share, so that the CPU and CUDA kernels report and compute the same thing.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>

#include <cmath>
#include <cstdint>

#include "common.h"

namespace pillar_ext {

// The dtype statistics, weight, bias and every intermediate are kept in: float64 for
// float64 input, float32 for float16 / bfloat16 / float32 input.
inline at::ScalarType batch_norm_acc_type(at::ScalarType input) {
  return input == at::kDouble ? at::kDouble : at::kFloat;
}

// A [channels] per-channel tensor of the accumulation dtype of `input`, on its device.
inline void check_channel_vector(const at::Tensor& t, const char* name, const at::Tensor& input,
                                 int64_t channels, const char* what, const char* op) {
  const at::ScalarType acc = batch_norm_acc_type(input.scalar_type());
  TORCH_CHECK(t.dim() == 1 && t.size(0) == channels, op, ": ", name,
              " must be 1-D [C] with C = ", channels, " (", what, "), got shape ", t.sizes());
  TORCH_CHECK(t.scalar_type() == acc, op, ": ", name, " must be ", acc, " for ",
              input.scalar_type(), " input, got ", t.scalar_type());
  TORCH_CHECK(t.device() == input.device(), op, ": ", name, " must be on the device of input (",
              input.device(), "), got ", t.device());
}

// A [C] per-channel tensor of the accumulation dtype, on the input's device.
inline void check_channel_vector(const at::Tensor& t, const char* name, const at::Tensor& input,
                                 const char* op) {
  check_channel_vector(t, name, input, input.size(1), "the columns of input", op);
}

inline void check_batch_norm_input(const at::Tensor& input, const char* op) {
  TORCH_CHECK(input.dim() == 2, op, ": input must be 2-D [N, C], got shape ", input.sizes());
  TORCH_CHECK(at::isFloatingType(input.scalar_type()), op,
              ": input must be float16, bfloat16, float32 or float64, got ", input.scalar_type());
  // As torch's BatchNorm: one value per channel has no batch variance to normalise by.
  TORCH_CHECK(input.size(0) >= 2, op,
              ": training statistics need at least 2 rows of input, got shape ", input.sizes());
}

inline void check_batch_norm_relu_args(const at::Tensor& input, const at::Tensor& weight,
                                       const at::Tensor& bias, double eps) {
  constexpr const char* op = "batch_norm_relu";
  check_batch_norm_input(input, op);
  check_channel_vector(weight, "weight", input, op);
  check_channel_vector(bias, "bias", input, op);
  TORCH_CHECK(std::isfinite(eps) && eps >= 0, op, ": eps must be a finite float >= 0, got ", eps);
}

// A tensor of the shape, dtype and device of input (grad_out, residual, out).
inline void check_like_input(const at::Tensor& t, const char* name, const at::Tensor& input,
                             const char* op) {
  TORCH_CHECK(t.sizes() == input.sizes(), op, ": ", name, " must have the shape of input ",
              input.sizes(), ", got ", t.sizes());
  TORCH_CHECK(t.scalar_type() == input.scalar_type(), op, ": ", name,
              " must have the dtype of input (", input.scalar_type(), "), got ", t.scalar_type());
  TORCH_CHECK(t.device() == input.device(), op, ": ", name, " must be on the device of input (",
              input.device(), "), got ", t.device());
}

inline void check_batch_norm_relu_backward_args(const at::Tensor& grad_out, const at::Tensor& input,
                                                const at::Tensor& weight, const at::Tensor& bias,
                                                const at::Tensor& mean, const at::Tensor& invstd,
                                                const char* op = "batch_norm_relu_backward") {
  check_batch_norm_input(input, op);
  check_like_input(grad_out, "grad_out", input, op);
  check_channel_vector(weight, "weight", input, op);
  check_channel_vector(bias, "bias", input, op);
  check_channel_vector(mean, "mean", input, op);
  check_channel_vector(invstd, "invstd", input, op);
}

inline void check_batch_norm_add_relu_args(const at::Tensor& input, const at::Tensor& residual,
                                           const at::Tensor& weight, const at::Tensor& bias,
                                           double eps) {
  constexpr const char* op = "batch_norm_add_relu";
  check_batch_norm_input(input, op);
  check_like_input(residual, "residual", input, op);
  check_channel_vector(weight, "weight", input, op);
  check_channel_vector(bias, "bias", input, op);
  TORCH_CHECK(std::isfinite(eps) && eps >= 0, op, ": eps must be a finite float >= 0, got ", eps);
}

inline void check_batch_norm_add_relu_backward_args(const at::Tensor& grad_out,
                                                    const at::Tensor& out, const at::Tensor& input,
                                                    const at::Tensor& weight,
                                                    const at::Tensor& bias, const at::Tensor& mean,
                                                    const at::Tensor& invstd) {
  constexpr const char* op = "batch_norm_add_relu_backward";
  check_batch_norm_relu_backward_args(grad_out, input, weight, bias, mean, invstd, op);
  check_like_input(out, "out", input, op);
}

// The inputs of batch_norm_relu_cat: at least one, each a valid batch_norm_relu input with
// the rows, dtype and device of the first. Returns the concatenation's width (sum of C_i).
inline int64_t check_batch_norm_cat_inputs(at::TensorList inputs, const char* op) {
  TORCH_CHECK(!inputs.empty(), op, ": inputs must hold at least one [N, C_i] tensor, got none");
  const at::Tensor& first = inputs[0];
  int64_t total = 0;
  for (size_t i = 0; i < inputs.size(); ++i) {
    const at::Tensor& t = inputs[i];
    TORCH_CHECK(t.dim() == 2, op, ": inputs[", i, "] must be 2-D [N, C], got shape ", t.sizes());
    check_batch_norm_input(t, op);
    TORCH_CHECK(t.size(0) == first.size(0), op, ": inputs[", i,
                "] must have the rows of inputs[0] (", first.size(0), "), got shape ", t.sizes());
    TORCH_CHECK(t.scalar_type() == first.scalar_type(), op, ": inputs[", i,
                "] must have the dtype of inputs[0] (", first.scalar_type(), "), got ",
                t.scalar_type());
    TORCH_CHECK(t.device() == first.device(), op, ": inputs[", i,
                "] must be on the device of inputs[0] (", first.device(), "), got ", t.device());
    total += t.size(1);
  }
  return total;
}

inline int64_t check_batch_norm_relu_cat_args(at::TensorList inputs, const at::Tensor& weight,
                                              const at::Tensor& bias, double eps) {
  constexpr const char* op = "batch_norm_relu_cat";
  const int64_t total = check_batch_norm_cat_inputs(inputs, op);
  constexpr const char* what = "the summed columns of inputs";
  check_channel_vector(weight, "weight", inputs[0], total, what, op);
  check_channel_vector(bias, "bias", inputs[0], total, what, op);
  TORCH_CHECK(std::isfinite(eps) && eps >= 0, op, ": eps must be a finite float >= 0, got ", eps);
  return total;
}

inline int64_t check_batch_norm_relu_cat_backward_args(
    const at::Tensor& grad_out, at::TensorList inputs, const at::Tensor& weight,
    const at::Tensor& bias, const at::Tensor& mean, const at::Tensor& invstd) {
  constexpr const char* op = "batch_norm_relu_cat_backward";
  const int64_t total = check_batch_norm_cat_inputs(inputs, op);
  const at::Tensor& first = inputs[0];
  TORCH_CHECK(grad_out.dim() == 2 && grad_out.size(0) == first.size(0) && grad_out.size(1) == total,
              op, ": grad_out must be [N, sum of C_i] = [", first.size(0), ", ", total, "], got ",
              grad_out.sizes());
  TORCH_CHECK(grad_out.scalar_type() == first.scalar_type(), op,
              ": grad_out must have the dtype of inputs (", first.scalar_type(), "), got ",
              grad_out.scalar_type());
  TORCH_CHECK(grad_out.device() == first.device(), op,
              ": grad_out must be on the device of inputs (", first.device(), "), got ",
              grad_out.device());
  constexpr const char* what = "the summed columns of inputs";
  check_channel_vector(weight, "weight", first, total, what, op);
  check_channel_vector(bias, "bias", first, total, what, op);
  check_channel_vector(mean, "mean", first, total, what, op);
  check_channel_vector(invstd, "invstd", first, total, what, op);
  return total;
}

// Every element rounds the same way in the forward, the backward, the reference and on
// either backend: separately rounded subtract, multiply and add, never a fused multiply-add
// (the CPU build has contraction off; on CUDA the _rn intrinsics forbid it). The backward
// recomputes the ReLU mask from these values, so it must be bit for bit the forward's, and
// a CPU and a CUDA backward given the same statistics agree on every mask bit.
PILLAR_HOST_DEVICE PILLAR_INLINE float bn_sub(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fsub_rn(a, b);
#else
  return a - b;
#endif
}
PILLAR_HOST_DEVICE PILLAR_INLINE double bn_sub(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dsub_rn(a, b);
#else
  return a - b;
#endif
}
PILLAR_HOST_DEVICE PILLAR_INLINE float bn_mul(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fmul_rn(a, b);
#else
  return a * b;
#endif
}
PILLAR_HOST_DEVICE PILLAR_INLINE double bn_mul(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dmul_rn(a, b);
#else
  return a * b;
#endif
}
PILLAR_HOST_DEVICE PILLAR_INLINE float bn_add(float a, float b) {
#if defined(__CUDA_ARCH__)
  return __fadd_rn(a, b);
#else
  return a + b;
#endif
}
PILLAR_HOST_DEVICE PILLAR_INLINE double bn_add(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dadd_rn(a, b);
#else
  return a + b;
#endif
}

// The pre-activation of one element: (x - mean) * scale + bias, with
// scale = weight * invstd rounded once (bn_mul(weight, invstd), per channel).
template <typename acc_t>
PILLAR_HOST_DEVICE PILLAR_INLINE acc_t bn_pre(acc_t x, acc_t mean, acc_t scale, acc_t bias) {
  return bn_add(bn_mul(bn_sub(x, mean), scale), bias);
}

// ReLU that keeps NaN (as torch.relu): `pre < 0 ? 0 : pre`, not fmax, which drops it.
template <typename acc_t>
PILLAR_HOST_DEVICE PILLAR_INLINE acc_t bn_relu(acc_t pre) {
  return pre < acc_t(0) ? acc_t(0) : pre;
}

}  // namespace pillar_ext
