// scatter_max on the CPU: per-segment, per-channel maximum with the winning row;
// scatter_max_values: the same maximum without the row (inference: no argmax to write);
// scatter_max_winners: the maximum and, per source row, whether it won ([N, C] bool, the
// backward state of a differentiable scatter_max_values).
//
// Forward: a counting sort groups the rows by segment (CSR: segment s owns
// order[start[s] .. start[s + 1]) with its rows in increasing order), then segments are
// processed in parallel, each visiting its rows in increasing order. Every output row is
// written by one thread, once; ties keep the earlier row, so the lowest index wins and the
// result does not depend on the number of threads.
//
// scatter_max_winners runs scatter_max's loop with the argmax of one segment in a per-task
// scratch row, then marks winners[argmax[c], c]: segments own disjoint rows, so no two
// tasks write the same byte.
//
// Backwards: gathers, parallel over rows: grad_src[i, c] = grad_out[s, c] where
// argmax[s, c] == i (s = index[i]), or where winners[i, c]; else 0. No atomics,
// deterministic.

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <vector>

#include "../scatter_max_args.h"

namespace pillar_ext {
namespace {

// Rows per task of the parallel loops: enough work to amortise scheduling.
constexpr int64_t kGrainElements = 1 << 15;

int64_t grain_rows(int64_t channels) {
  return std::max<int64_t>(1, kGrainElements / std::max<int64_t>(1, channels));
}

// start [S + 1] and order [valid rows]: the rows of segment s, increasing, are
// order[start[s] .. start[s + 1]). Rows with an index < 0 or >= num_segments are skipped,
// as in the CUDA kernels.
template <typename index_t>
void group_rows_by_segment(const index_t* index, int64_t rows, int64_t segments,
                           std::vector<int64_t>& start, std::vector<int64_t>& order) {
  start.assign(segments + 1, 0);
  for (int64_t i = 0; i < rows; ++i) {
    const int64_t s = index[i];
    if (s < 0 || s >= segments) continue;  // skipped row (the wrapper checks the upper bound)
    ++start[s + 1];
  }
  for (int64_t s = 0; s < segments; ++s) start[s + 1] += start[s];
  order.resize(start[segments]);
  std::vector<int64_t> next(start.begin(), start.end() - 1);
  for (int64_t i = 0; i < rows; ++i) {
    const int64_t s = index[i];
    if (s >= 0 && s < segments) order[next[s]++] = i;
  }
}

// NaN test for every dtype (c10::Half and c10::BFloat16 compare through float).
template <typename T>
inline bool is_nan(T v) {
  return v != v;
}

// The maximum of rows[0 .. count) of src into out[C], their winning rows into argmax[C]
// when kArgmax (argmax is unused otherwise). Values are the same either way.
template <bool kArgmax, typename scalar_t>
void segment_max(const scalar_t* src, int64_t channels, const int64_t* rows, int64_t count,
                 scalar_t* out, int64_t* argmax) {
  if (count == 0) {
    for (int64_t c = 0; c < channels; ++c) {
      out[c] = scalar_t(0);
      if constexpr (kArgmax) argmax[c] = -1;
    }
    return;
  }
  const int64_t first = rows[0];
  const scalar_t* row = src + first * channels;
  for (int64_t c = 0; c < channels; ++c) {
    out[c] = row[c];
    if constexpr (kArgmax) argmax[c] = first;
  }
  for (int64_t k = 1; k < count; ++k) {
    const int64_t r = rows[k];
    row = src + r * channels;
    for (int64_t c = 0; c < channels; ++c) {
      const scalar_t v = row[c];
      const scalar_t best = out[c];
      // Strictly greater, or the first NaN (which then stays: nothing compares above it).
      // Equal values keep the earlier, lower row.
      const bool take = v > best || (is_nan(v) && !is_nan(best));
      out[c] = take ? v : best;
      if constexpr (kArgmax) argmax[c] = take ? r : argmax[c];
    }
  }
}

// What a forward writes beside out.
enum class Keep { kValues, kArgmax, kWinners };

// The three forwards: group the rows by segment, then one segment_max per segment in
// parallel. argmax [S, C] is written only for Keep::kArgmax, winners [N, C] (zeroed by the
// caller) only for Keep::kWinners.
template <Keep kKeep>
void scatter_max_into(const at::Tensor& src, const at::Tensor& index, int64_t num_segments,
                      at::Tensor& out, int64_t* argmax, bool* winners) {
  const int64_t rows = src.size(0);
  const int64_t channels = src.size(1);
  // Grouping also checks every index, so it runs even when the outputs are empty.
  const at::Tensor idx = index.contiguous();
  std::vector<int64_t> start, order;
  AT_DISPATCH_INDEX_TYPES(idx.scalar_type(), "scatter_max_cpu_group", [&] {
    group_rows_by_segment(idx.data_ptr<index_t>(), rows, num_segments, start, order);
  });
  if (num_segments == 0 || channels == 0) return;

  const at::Tensor src_c = src.contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, src.scalar_type(), "scatter_max_cpu", [&] {
        const scalar_t* src_p = src_c.data_ptr<scalar_t>();
        scalar_t* out_p = out.data_ptr<scalar_t>();
        at::parallel_for(0, num_segments, grain_rows(channels), [&](int64_t s0, int64_t s1) {
          std::vector<int64_t> scratch(kKeep == Keep::kWinners ? channels : 0);
          for (int64_t s = s0; s < s1; ++s) {
            const int64_t* rows_p = order.data() + start[s];
            const int64_t count = start[s + 1] - start[s];
            scalar_t* out_s = out_p + s * channels;
            if constexpr (kKeep == Keep::kValues) {
              segment_max<false>(src_p, channels, rows_p, count, out_s, nullptr);
            } else if constexpr (kKeep == Keep::kArgmax) {
              segment_max<true>(src_p, channels, rows_p, count, out_s, argmax + s * channels);
            } else {
              segment_max<true>(src_p, channels, rows_p, count, out_s, scratch.data());
              if (count == 0) continue;  // an empty segment has no winner
              for (int64_t c = 0; c < channels; ++c) winners[scratch[c] * channels + c] = true;
            }
          }
        });
      });
}

std::tuple<at::Tensor, at::Tensor> scatter_max_cpu(const at::Tensor& src, const at::Tensor& index,
                                                   int64_t num_segments) {
  check_scatter_max_args(src, index, num_segments, "scatter_max");
  at::Tensor out = at::empty({num_segments, src.size(1)}, src.options());
  at::Tensor argmax = at::empty({num_segments, src.size(1)}, src.options().dtype(at::kLong));
  scatter_max_into<Keep::kArgmax>(src, index, num_segments, out, argmax.data_ptr<int64_t>(),
                                  nullptr);
  return {out, argmax};
}

at::Tensor scatter_max_values_cpu(const at::Tensor& src, const at::Tensor& index,
                                  int64_t num_segments) {
  check_scatter_max_args(src, index, num_segments, "scatter_max_values");
  at::Tensor out = at::empty({num_segments, src.size(1)}, src.options());
  scatter_max_into<Keep::kValues>(src, index, num_segments, out, nullptr, nullptr);
  return out;
}

std::tuple<at::Tensor, at::Tensor> scatter_max_winners_cpu(const at::Tensor& src,
                                                           const at::Tensor& index,
                                                           int64_t num_segments) {
  check_scatter_max_args(src, index, num_segments, "scatter_max_winners");
  at::Tensor out = at::empty({num_segments, src.size(1)}, src.options());
  at::Tensor winners = at::zeros({src.size(0), src.size(1)}, src.options().dtype(at::kBool));
  scatter_max_into<Keep::kWinners>(src, index, num_segments, out, nullptr,
                                   winners.data_ptr<bool>());
  return {out, winners};
}

// grad_src [rows, C] of a max-scatter: each row gets its segment's grad_out in the channels
// where `won(i, s, c)` says row i won segment s, zero elsewhere; a skipped row (segment < 0
// or >= segments) gets zeros and its segment is not read. The two backward ops differ only
// in how they record the winners.
template <typename Won>
at::Tensor routed_gradient(const at::Tensor& grad_out, const at::Tensor& index, const Won& won) {
  const int64_t rows = index.size(0);
  const int64_t segments = grad_out.size(0);
  const int64_t channels = grad_out.size(1);
  at::Tensor grad_src = at::empty({rows, channels}, grad_out.options());
  if (rows == 0 || channels == 0) return grad_src;

  const at::Tensor go = grad_out.contiguous();
  const at::Tensor idx = index.contiguous();
  AT_DISPATCH_INDEX_TYPES(idx.scalar_type(), "scatter_max_gradient_cpu_index", [&] {
    const index_t* idx_p = idx.data_ptr<index_t>();
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::kHalf, at::kBFloat16, go.scalar_type(), "scatter_max_gradient_cpu", [&] {
          const scalar_t* go_p = go.data_ptr<scalar_t>();
          scalar_t* gs_p = grad_src.data_ptr<scalar_t>();
          at::parallel_for(0, rows, grain_rows(channels), [&](int64_t i0, int64_t i1) {
            for (int64_t i = i0; i < i1; ++i) {
              const int64_t s = idx_p[i];
              scalar_t* dst = gs_p + i * channels;
              if (s < 0 || s >= segments) {
                for (int64_t c = 0; c < channels; ++c) dst[c] = scalar_t(0);
                continue;
              }
              const scalar_t* g = go_p + s * channels;
              for (int64_t c = 0; c < channels; ++c) dst[c] = won(i, s, c) ? g[c] : scalar_t(0);
            }
          });
        });
  });
  return grad_src;
}

at::Tensor scatter_max_backward_cpu(const at::Tensor& grad_out, const at::Tensor& argmax,
                                    const at::Tensor& index) {
  check_scatter_max_backward_args(grad_out, argmax, index);
  const at::Tensor am = argmax.contiguous();
  const int64_t* am_p = am.data_ptr<int64_t>();
  const int64_t channels = grad_out.size(1);
  return routed_gradient(grad_out, index, [am_p, channels](int64_t i, int64_t s, int64_t c) {
    return am_p[s * channels + c] == i;  // the segment's winning row, per channel
  });
}

at::Tensor scatter_max_winners_backward_cpu(const at::Tensor& grad_out, const at::Tensor& winners,
                                            const at::Tensor& index) {
  check_scatter_max_winners_backward_args(grad_out, winners, index);
  const at::Tensor won = winners.contiguous();
  const bool* won_p = won.data_ptr<bool>();
  const int64_t channels = grad_out.size(1);
  return routed_gradient(grad_out, index, [won_p, channels](int64_t i, int64_t, int64_t c) {
    return won_p[i * channels + c];  // whether row i won its segment, per channel
  });
}

}  // namespace
}  // namespace pillar_ext

TORCH_LIBRARY_IMPL(pillar_ext, CPU, m) {
  m.impl("scatter_max", &pillar_ext::scatter_max_cpu);
  m.impl("scatter_max_values", &pillar_ext::scatter_max_values_cpu);
  m.impl("scatter_max_backward", &pillar_ext::scatter_max_backward_cpu);
  m.impl("scatter_max_winners", &pillar_ext::scatter_max_winners_cpu);
  m.impl("scatter_max_winners_backward", &pillar_ext::scatter_max_winners_backward_cpu);
}
