// batch_norm_relu on the CPU: training-mode BatchNorm over the rows of [N, C], then ReLU.
//
// Forward, two passes over the input:
//   1. the rows are cut into chunks of kChunkRows (a fixed size, not one per thread), and
//      each chunk keeps per-channel Welford statistics (mean, M2) in double; chunks run in
//      parallel. The chunks are then merged in chunk order per channel with Chan's formula,
//      so the statistics do not depend on the number of threads (never E[x^2] - E[x]^2,
//      which cancels when the mean is large against the spread);
//   2. out = relu((x - mean) * scale + bias) with scale = weight * invstd, in the
//      accumulation dtype (float, or double for double input), rounded once.
// Backward, two passes: per-chunk sums of g and g * (x - mean) in double, where
// g = grad_out * (pre-activation > 0) with the pre-activation recomputed exactly as the
// forward computed it (bn_pre: the same roundings, so the same mask), merged in chunk
// order; then grad_input element-wise from per-channel coefficients.
//
// batch_norm_add_relu adds a residual to the pre-activation before the ReLU. Its backward
// takes the mask from the forward's output (out > 0), and its first pass stores
// g = grad_out * mask, which is grad_residual and which the second pass reads back.

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <tuple>
#include <vector>

#include "../batch_norm_relu_args.h"

namespace pillar_ext {
namespace {

// Rows of one statistics chunk: its partials are C doubles a quantity, so 1,200,000 rows
// of 128 channels keep 2,344 chunks (4.8 MB of partials).
constexpr int64_t kChunkRows = 512;
// Elements per task of the element-wise passes.
constexpr int64_t kGrainElements = 1 << 15;

int64_t grain_rows(int64_t channels) {
  return std::max<int64_t>(1, kGrainElements / std::max<int64_t>(1, channels));
}

int64_t chunk_count(int64_t rows) { return (rows + kChunkRows - 1) / kChunkRows; }

int64_t chunk_rows(int64_t chunk, int64_t rows) {
  return std::min(kChunkRows, rows - chunk * kChunkRows);
}

// x [n, c] contiguous; out rows out_ld apart (c for batch_norm_relu, the concatenation's
// width for a segment of batch_norm_relu_cat); weight, bias, mean, invstd [c]; res_p, when
// not null, the [n, c] contiguous summand of batch_norm_add_relu.
template <typename scalar_t, typename acc_t>
void forward_impl(const scalar_t* x_p, int64_t n, int64_t c, const acc_t* w_p, const acc_t* b_p,
                  double eps, scalar_t* out_p, int64_t out_ld, acc_t* mean_p, acc_t* invstd_p,
                  const scalar_t* res_p = nullptr) {
  const int64_t chunks = chunk_count(n);

  // 1. Welford per chunk and channel, in double.
  std::vector<double> part_mean(chunks * c), part_m2(chunks * c);
  at::parallel_for(0, chunks, 1, [&](int64_t k0, int64_t k1) {
    for (int64_t k = k0; k < k1; ++k) {
      double* mu = part_mean.data() + k * c;
      double* m2 = part_m2.data() + k * c;
      std::fill(mu, mu + c, 0.0);
      std::fill(m2, m2 + c, 0.0);
      const int64_t r0 = k * kChunkRows;
      const int64_t count = chunk_rows(k, n);
      for (int64_t i = 0; i < count; ++i) {
        const scalar_t* row = x_p + (r0 + i) * c;
        const double inv = 1.0 / static_cast<double>(i + 1);  // shared by the channels
        for (int64_t j = 0; j < c; ++j) {
          const double v = static_cast<double>(row[j]);
          const double delta = v - mu[j];
          mu[j] += delta * inv;
          m2[j] += delta * (v - mu[j]);
        }
      }
    }
  });

  // Chan's merge of the chunks, in chunk order, per channel.
  at::parallel_for(0, c, 16, [&](int64_t j0, int64_t j1) {
    for (int64_t j = j0; j < j1; ++j) {
      double count = 0, mu = 0, m2 = 0;
      for (int64_t k = 0; k < chunks; ++k) {
        const double nb = static_cast<double>(chunk_rows(k, n));
        const double total = count + nb;
        const double delta = part_mean[k * c + j] - mu;
        const double share = nb / total;
        mu += delta * share;
        m2 += part_m2[k * c + j] + delta * delta * count * share;
        count = total;
      }
      const double var = m2 / count;  // biased, as BatchNorm normalises
      mean_p[j] = static_cast<acc_t>(mu);
      invstd_p[j] = static_cast<acc_t>(1.0 / std::sqrt(var + eps));
    }
  });

  // 2. Apply: relu((x - mean) * scale + bias [+ residual]).
  std::vector<acc_t> scale(c);
  for (int64_t j = 0; j < c; ++j) scale[j] = bn_mul(w_p[j], invstd_p[j]);
  at::parallel_for(0, n, grain_rows(c), [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      const scalar_t* row = x_p + i * c;
      scalar_t* dst = out_p + i * out_ld;
      if (res_p == nullptr) {
        for (int64_t j = 0; j < c; ++j) {
          const acc_t pre = bn_pre(static_cast<acc_t>(row[j]), mean_p[j], scale[j], b_p[j]);
          dst[j] = static_cast<scalar_t>(bn_relu(pre));
        }
      } else {
        const scalar_t* add = res_p + i * c;
        for (int64_t j = 0; j < c; ++j) {
          const acc_t pre = bn_pre(static_cast<acc_t>(row[j]), mean_p[j], scale[j], b_p[j]);
          dst[j] = static_cast<scalar_t>(bn_relu(bn_add(pre, static_cast<acc_t>(add[j]))));
        }
      }
    }
  });
}

// batch_norm_relu's and batch_norm_add_relu's forward, their arguments checked; residual
// undefined for batch_norm_relu.
std::tuple<at::Tensor, at::Tensor, at::Tensor> forward_op(const at::Tensor& input,
                                                          const at::Tensor& residual,
                                                          const at::Tensor& weight,
                                                          const at::Tensor& bias, double eps) {
  const int64_t n = input.size(0);
  const int64_t c = input.size(1);
  const at::TensorOptions acc = input.options().dtype(batch_norm_acc_type(input.scalar_type()));
  at::Tensor out = at::empty({n, c}, input.options());
  at::Tensor mean = at::empty({c}, acc);
  at::Tensor invstd = at::empty({c}, acc);
  if (c == 0) return {out, mean, invstd};

  const at::Tensor x = input.contiguous();
  const at::Tensor r = residual.defined() ? residual.contiguous() : residual;
  const at::Tensor w = weight.contiguous();
  const at::Tensor b = bias.contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, x.scalar_type(), "batch_norm_relu_cpu", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        forward_impl<scalar_t, acc_t>(x.data_ptr<scalar_t>(), n, c, w.data_ptr<acc_t>(),
                                      b.data_ptr<acc_t>(), eps, out.data_ptr<scalar_t>(), c,
                                      mean.data_ptr<acc_t>(), invstd.data_ptr<acc_t>(),
                                      r.defined() ? r.data_ptr<scalar_t>() : nullptr);
      });
  return {out, mean, invstd};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_relu_cpu(const at::Tensor& input,
                                                                   const at::Tensor& weight,
                                                                   const at::Tensor& bias,
                                                                   double eps) {
  check_batch_norm_relu_args(input, weight, bias, eps);
  return forward_op(input, at::Tensor(), weight, bias, eps);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_add_relu_cpu(const at::Tensor& input,
                                                                       const at::Tensor& residual,
                                                                       const at::Tensor& weight,
                                                                       const at::Tensor& bias,
                                                                       double eps) {
  check_batch_norm_add_relu_args(input, residual, weight, bias, eps);
  return forward_op(input, residual, weight, bias, eps);
}

// One row: g = grad_out where the recomputed pre-activation is > 0 (else 0), and x - mean.
// The restrict pointers tell the compiler that the outputs alias nothing, so that it
// vectorises the select instead of branching on the random mask.
template <typename scalar_t, typename acc_t>
inline void masked_gradient_row(const scalar_t* __restrict__ row, const scalar_t* __restrict__ grow,
                                const acc_t* __restrict__ mean, const acc_t* __restrict__ scale,
                                const acc_t* __restrict__ bias, int64_t c,
                                acc_t* __restrict__ g_out, acc_t* __restrict__ centred_out) {
  for (int64_t j = 0; j < c; ++j) {
    const acc_t centred = bn_sub(static_cast<acc_t>(row[j]), mean[j]);
    const acc_t pre = bn_add(bn_mul(centred, scale[j]), bias[j]);
    const acc_t grad = static_cast<acc_t>(grow[j]);
    g_out[j] = pre > acc_t(0) ? grad : acc_t(0);
    centred_out[j] = centred;
  }
}

// The chunks' sums of g and g * (x - mean) ([chunks, c] each) merged in chunk order, into
// grad_weight, grad_bias and the per-channel coefficients of
// grad_input = scale * g - shift - slope * (x - mean), with
// shift = scale * grad_bias / N and slope = scale * invstd * grad_weight / N.
template <typename acc_t>
void merge_backward_sums(const std::vector<double>& part_g, const std::vector<double>& part_gx,
                         int64_t n, int64_t c, const acc_t* scale, const acc_t* invstd_p,
                         acc_t* gw_p, acc_t* gb_p, acc_t* shift, acc_t* slope) {
  const int64_t chunks = chunk_count(n);
  const double rows = static_cast<double>(n);
  for (int64_t j = 0; j < c; ++j) {
    double sg = 0, sgx = 0;
    for (int64_t k = 0; k < chunks; ++k) {
      sg += part_g[k * c + j];
      sgx += part_gx[k * c + j];
    }
    const double inv = static_cast<double>(invstd_p[j]);
    const double gw = sgx * inv;  // sum of g * xhat
    gb_p[j] = static_cast<acc_t>(sg);
    gw_p[j] = static_cast<acc_t>(gw);
    shift[j] = static_cast<acc_t>(static_cast<double>(scale[j]) * sg / rows);
    slope[j] = static_cast<acc_t>(static_cast<double>(scale[j]) * inv * gw / rows);
  }
}

// One row of batch_norm_add_relu's backward: g = grad_out where out > 0 (else 0), stored
// (it is grad_residual), and x - mean.
template <typename scalar_t, typename acc_t>
inline void output_masked_gradient_row(const scalar_t* __restrict__ row,
                                       const scalar_t* __restrict__ grow,
                                       const scalar_t* __restrict__ orow,
                                       const acc_t* __restrict__ mean, int64_t c,
                                       scalar_t* __restrict__ g_row, acc_t* __restrict__ g_out,
                                       acc_t* __restrict__ centred_out) {
  for (int64_t j = 0; j < c; ++j) {
    const acc_t grad = static_cast<acc_t>(grow[j]);
    const acc_t g = static_cast<acc_t>(orow[j]) > acc_t(0) ? grad : acc_t(0);
    g_row[j] = static_cast<scalar_t>(g);  // exact: grad_out's own value, or 0
    g_out[j] = g;
    centred_out[j] = bn_sub(static_cast<acc_t>(row[j]), mean[j]);
  }
}

// grad_out rows go_ld apart (as forward_impl's out); x and grad_input [n, c] contiguous.
// out_p and gr_p, both or neither (batch_norm_add_relu): the forward's output, whose
// out > 0 is the mask, and grad_residual, both [n, c] contiguous; pass 1 stores
// g = grad_out * mask there while it sums, and pass 2 reads g back instead of grad_out and a
// recomputed mask.
template <typename scalar_t, typename acc_t>
void backward_impl(const scalar_t* go_p, int64_t go_ld, const scalar_t* x_p, int64_t n, int64_t c,
                   const acc_t* w_p, const acc_t* b_p, const acc_t* mean_p, const acc_t* invstd_p,
                   scalar_t* gi_p, acc_t* gw_p, acc_t* gb_p, const scalar_t* out_p = nullptr,
                   scalar_t* gr_p = nullptr) {
  std::vector<acc_t> scale(c);
  for (int64_t j = 0; j < c; ++j) scale[j] = bn_mul(w_p[j], invstd_p[j]);

  // 1. Per chunk: sum of g and of g * (x - mean), in double.
  const int64_t chunks = chunk_count(n);
  std::vector<double> part_g(chunks * c), part_gx(chunks * c);
  at::parallel_for(0, chunks, 1, [&](int64_t k0, int64_t k1) {
    // One row's g and x - mean: computing them in a loop of their own, then accumulating
    // in double in another, lets both vectorise (a select on the random ReLU mask, not a
    // branch that mispredicts half the time).
    std::vector<acc_t> row_g(c), row_centred(c);
    for (int64_t k = k0; k < k1; ++k) {
      double* sg = part_g.data() + k * c;
      double* sgx = part_gx.data() + k * c;
      std::fill(sg, sg + c, 0.0);
      std::fill(sgx, sgx + c, 0.0);
      const int64_t r0 = k * kChunkRows;
      const int64_t count = chunk_rows(k, n);
      for (int64_t i = 0; i < count; ++i) {
        const int64_t row = r0 + i;
        if (out_p == nullptr)
          masked_gradient_row(x_p + row * c, go_p + row * go_ld, mean_p, scale.data(), b_p, c,
                              row_g.data(), row_centred.data());
        else
          output_masked_gradient_row(x_p + row * c, go_p + row * go_ld, out_p + row * c, mean_p, c,
                                     gr_p + row * c, row_g.data(), row_centred.data());
        for (int64_t j = 0; j < c; ++j) {
          const double g = static_cast<double>(row_g[j]);
          sg[j] += g;
          sgx[j] += g * static_cast<double>(row_centred[j]);
        }
      }
    }
  });

  std::vector<acc_t> shift(c), slope(c);
  merge_backward_sums(part_g, part_gx, n, c, scale.data(), invstd_p, gw_p, gb_p, shift.data(),
                      slope.data());

  // 2. grad_input, element-wise.
  at::parallel_for(0, n, grain_rows(c), [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1; ++i) {
      const scalar_t* row = x_p + i * c;
      scalar_t* dst = gi_p + i * c;
      if (gr_p == nullptr) {
        const scalar_t* grow = go_p + i * go_ld;
        for (int64_t j = 0; j < c; ++j) {
          const acc_t centred = bn_sub(static_cast<acc_t>(row[j]), mean_p[j]);
          const acc_t pre = bn_add(bn_mul(centred, scale[j]), b_p[j]);
          const acc_t grad = static_cast<acc_t>(grow[j]);
          const acc_t g = pre > acc_t(0) ? grad : acc_t(0);
          dst[j] = static_cast<scalar_t>(scale[j] * g - shift[j] - slope[j] * centred);
        }
      } else {
        const scalar_t* grow = gr_p + i * c;  // g, already masked
        for (int64_t j = 0; j < c; ++j) {
          const acc_t centred = bn_sub(static_cast<acc_t>(row[j]), mean_p[j]);
          const acc_t g = static_cast<acc_t>(grow[j]);
          dst[j] = static_cast<scalar_t>(scale[j] * g - shift[j] - slope[j] * centred);
        }
      }
    }
  });
}

// batch_norm_relu's and batch_norm_add_relu's backward, their arguments checked:
// (grad_input, grad_residual, grad_weight, grad_bias), out and grad_residual undefined for
// batch_norm_relu.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> backward_op(
    const at::Tensor& grad_out, const at::Tensor& out, const at::Tensor& input,
    const at::Tensor& weight, const at::Tensor& bias, const at::Tensor& mean,
    const at::Tensor& invstd) {
  const int64_t n = input.size(0);
  const int64_t c = input.size(1);
  const at::TensorOptions acc = input.options().dtype(batch_norm_acc_type(input.scalar_type()));
  at::Tensor grad_input = at::empty({n, c}, input.options());
  at::Tensor grad_residual = out.defined() ? at::empty({n, c}, input.options()) : at::Tensor();
  at::Tensor grad_weight = at::empty({c}, acc);
  at::Tensor grad_bias = at::empty({c}, acc);
  if (c == 0) return {grad_input, grad_residual, grad_weight, grad_bias};

  const at::Tensor go = grad_out.contiguous();
  const at::Tensor o = out.defined() ? out.contiguous() : out;
  const at::Tensor x = input.contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, x.scalar_type(), "batch_norm_relu_backward_cpu", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        const at::Tensor w = weight.contiguous(), b = bias.contiguous();
        const at::Tensor mu = mean.contiguous(), inv = invstd.contiguous();
        backward_impl<scalar_t, acc_t>(
            go.data_ptr<scalar_t>(), c, x.data_ptr<scalar_t>(), n, c, w.data_ptr<acc_t>(),
            b.data_ptr<acc_t>(), mu.data_ptr<acc_t>(), inv.data_ptr<acc_t>(),
            grad_input.data_ptr<scalar_t>(), grad_weight.data_ptr<acc_t>(),
            grad_bias.data_ptr<acc_t>(), o.defined() ? o.data_ptr<scalar_t>() : nullptr,
            grad_residual.defined() ? grad_residual.data_ptr<scalar_t>() : nullptr);
      });
  return {grad_input, grad_residual, grad_weight, grad_bias};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_relu_backward_cpu(
    const at::Tensor& grad_out, const at::Tensor& input, const at::Tensor& weight,
    const at::Tensor& bias, const at::Tensor& mean, const at::Tensor& invstd) {
  check_batch_norm_relu_backward_args(grad_out, input, weight, bias, mean, invstd);
  const auto grads = backward_op(grad_out, at::Tensor(), input, weight, bias, mean, invstd);
  return {std::get<0>(grads), std::get<2>(grads), std::get<3>(grads)};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> batch_norm_add_relu_backward_cpu(
    const at::Tensor& grad_out, const at::Tensor& out, const at::Tensor& input,
    const at::Tensor& weight, const at::Tensor& bias, const at::Tensor& mean,
    const at::Tensor& invstd) {
  check_batch_norm_add_relu_backward_args(grad_out, out, input, weight, bias, mean, invstd);
  return backward_op(grad_out, out, input, weight, bias, mean, invstd);
}

// batch_norm_relu_cat: each input is its own segment of the output's columns (and of
// weight, bias, mean, invstd), normalised as batch_norm_relu would it, and written in place
// into the concatenation.
std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_relu_cat_cpu(at::TensorList inputs,
                                                                       const at::Tensor& weight,
                                                                       const at::Tensor& bias,
                                                                       double eps) {
  const int64_t total = check_batch_norm_relu_cat_args(inputs, weight, bias, eps);
  const at::Tensor& first = inputs[0];
  const int64_t n = first.size(0);
  const at::TensorOptions acc = first.options().dtype(batch_norm_acc_type(first.scalar_type()));
  at::Tensor out = at::empty({n, total}, first.options());
  at::Tensor mean = at::empty({total}, acc);
  at::Tensor invstd = at::empty({total}, acc);
  const at::Tensor w = weight.contiguous();
  const at::Tensor b = bias.contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, first.scalar_type(), "batch_norm_relu_cat_cpu", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        int64_t offset = 0;
        for (const at::Tensor& input : inputs) {
          const int64_t c = input.size(1);
          if (c == 0) continue;
          const at::Tensor x = input.contiguous();
          forward_impl<scalar_t, acc_t>(
              x.data_ptr<scalar_t>(), n, c, w.data_ptr<acc_t>() + offset,
              b.data_ptr<acc_t>() + offset, eps, out.data_ptr<scalar_t>() + offset, total,
              mean.data_ptr<acc_t>() + offset, invstd.data_ptr<acc_t>() + offset);
          offset += c;
        }
      });
  return {out, mean, invstd};
}

std::tuple<std::vector<at::Tensor>, at::Tensor, at::Tensor> batch_norm_relu_cat_backward_cpu(
    const at::Tensor& grad_out, at::TensorList inputs, const at::Tensor& weight,
    const at::Tensor& bias, const at::Tensor& mean, const at::Tensor& invstd) {
  const int64_t total = check_batch_norm_relu_cat_backward_args(grad_out, inputs, weight, bias,
                                                                mean, invstd);
  const at::Tensor& first = inputs[0];
  const int64_t n = first.size(0);
  const at::TensorOptions acc = first.options().dtype(batch_norm_acc_type(first.scalar_type()));
  std::vector<at::Tensor> grad_inputs;
  for (const at::Tensor& input : inputs)
    grad_inputs.push_back(at::empty(input.sizes(), first.options()));
  at::Tensor grad_weight = at::empty({total}, acc);
  at::Tensor grad_bias = at::empty({total}, acc);
  const at::Tensor go = grad_out.contiguous();
  const at::Tensor w = weight.contiguous(), b = bias.contiguous();
  const at::Tensor mu = mean.contiguous(), inv = invstd.contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, first.scalar_type(), "batch_norm_relu_cat_backward_cpu", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        int64_t offset = 0;
        for (size_t i = 0; i < inputs.size(); ++i) {
          const int64_t c = inputs[i].size(1);
          if (c == 0) continue;
          const at::Tensor x = inputs[i].contiguous();
          backward_impl<scalar_t, acc_t>(
              go.data_ptr<scalar_t>() + offset, total, x.data_ptr<scalar_t>(), n, c,
              w.data_ptr<acc_t>() + offset, b.data_ptr<acc_t>() + offset,
              mu.data_ptr<acc_t>() + offset, inv.data_ptr<acc_t>() + offset,
              grad_inputs[i].data_ptr<scalar_t>(), grad_weight.data_ptr<acc_t>() + offset,
              grad_bias.data_ptr<acc_t>() + offset);
          offset += c;
        }
      });
  return {grad_inputs, grad_weight, grad_bias};
}

}  // namespace
}  // namespace pillar_ext

TORCH_LIBRARY_IMPL(pillar_ext, CPU, m) {
  m.impl("batch_norm_relu", &pillar_ext::batch_norm_relu_cpu);
  m.impl("batch_norm_relu_backward", &pillar_ext::batch_norm_relu_backward_cpu);
  m.impl("batch_norm_relu_cat", &pillar_ext::batch_norm_relu_cat_cpu);
  m.impl("batch_norm_relu_cat_backward", &pillar_ext::batch_norm_relu_cat_backward_cpu);
  m.impl("batch_norm_add_relu", &pillar_ext::batch_norm_add_relu_cpu);
  m.impl("batch_norm_add_relu_backward", &pillar_ext::batch_norm_add_relu_backward_cpu);
}
