// scatter_max on CUDA: per-segment, per-channel maximum with the winning row;
// scatter_max_values: the same maximum without the row (inference).
//
// float16 / bfloat16 / float32, one atomic pass. Each (row i, channel c) forms the 64-bit key
//     order_key(src[i, c]) << 32 | (0xFFFFFFFF - i)
// where order_key maps floats to unsigned integers in the same order (NaN above +inf,
// -0 made +0). The largest key of a segment holds the maximum, and among equal values the
// lowest row: one atomicMax per element gives the value and a deterministic argmax. Keys
// live in the argmax buffer itself; a finalize pass decodes them in place.
//   1. occupied[s] = 1 for every segment with a valid row (reads index only)
//   2. argmax = 0 (the key below every real key) where occupied, -1 elsewhere; out = 0
//      where empty: the outputs are written here once, except the occupied entries
//   3. atomicMax of every key into argmax[index[i], c]
//   4. occupied entries only: decode out and argmax from the key
// Traffic is close to the floor: src read once, out and argmax written once, plus the
// keys of occupied segments (few, and L2-resident).
//
// float64, two passes: atomicMax of the 64-bit order key into out (viewed as integers,
// zero-initialised), then rows equal to the maximum take atomicMin of their row into argmax
// (initialised to -1, the largest unsigned value), then out is decoded.
//
// Rows with a negative index, or an index >= num_segments, are skipped: the kernels never
// write out of bounds (the Python wrapper reports such indices before launching).
//
// Backward: a gather, grad_src[i, c] = argmax[s, c] == i ? grad_out[s, c] : 0 with
// s = index[i]; no atomics, no zero-fill, deterministic.
//
// scatter_max_values, every dtype: out itself is the accumulator, so there is no key buffer
// and no decode pass (those are most of scatter_max's traffic over a canvas: 8-byte keys
// written and read at every cell and channel).
//   1. occupied[s] as above
//   2. out = -inf where occupied (every value, NaN included, beats or ties it), 0 elsewhere
//   3. every element raises its entry by a compare-and-swap loop on the element's own 16,
//      32 or 64 bits, only while it beats what the entry holds (NaN beats numbers, -0 is
//      stored as +0, as scatter_max's keys do). 16-bit atomicCAS needs sm_70.
// The values equal scatter_max's on CUDA (a NaN's payload aside).

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/full.h>
#include <ATen/ops/zeros.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstdint>
#include <cstring>

#include "../scatter_max_args.h"
#include "launch.cuh"

namespace pillar_ext {
namespace {

using u32 = uint32_t;
using u64 = unsigned long long;  // the type CUDA's 64-bit atomics take

constexpr u64 kEmpty = ~u64(0);  // -1 as int64: argmax of an empty segment
constexpr u32 kRowTagMax = 0xFFFFFFFFu;

// Order-preserving maps from floats to unsigned integers: a < b  <=>  key(a) < key(b) for
// non-NaN a, b; every NaN maps to the largest key (NaN wins, as in torch.amax); -0 and +0
// share one key so that they tie (and the lower row wins). Every real value, -inf
// included, maps above 0, which marks "nothing yet".
__device__ __forceinline__ u32 order_key(float v) {
  if (v != v) return 0xFFFFFFFFu;
  u32 u = __float_as_uint(v);
  if ((u << 1) == 0) u = 0;  // -0 -> +0
  return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

__device__ __forceinline__ float from_order_key(u32 k) {
  return __uint_as_float((k & 0x80000000u) ? (k & 0x7FFFFFFFu) : ~k);
}

__device__ __forceinline__ u64 order_key(double v) {
  if (v != v) return ~u64(0);
  u64 u = static_cast<u64>(__double_as_longlong(v));
  if ((u << 1) == 0) u = 0;
  return (u >> 63) ? ~u : (u | (u64(1) << 63));
}

__device__ __forceinline__ double from_order_key(u64 k) {
  return __longlong_as_double(static_cast<long long>((k >> 63) ? (k & ~(u64(1) << 63)) : ~k));
}

template <typename index_t>
__global__ void mark_occupied_kernel(const index_t* __restrict__ index, int64_t rows,
                                     int64_t segments, uint8_t* __restrict__ occupied) {
  for (int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x; i < rows;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t s = index[i];
    if (s >= 0 && s < segments) occupied[s] = 1;  // racing writers all store 1
  }
}

template <typename scalar_t>
__global__ void init_keys_kernel(const uint8_t* __restrict__ occupied, int64_t segments,
                                 int64_t channels, u64* __restrict__ keys,
                                 scalar_t* __restrict__ out) {
  for (int64_t s = first_row(); s < segments; s += row_stride()) {
    const bool filled = occupied[s];
    const int64_t base = s * channels;
    for (int64_t c = threadIdx.x; c < channels; c += blockDim.x) {
      keys[base + c] = filled ? u64(0) : kEmpty;
      if (!filled) out[base + c] = scalar_t(0);
    }
  }
}

template <typename scalar_t, typename index_t>
__global__ void max_keys_kernel(const scalar_t* __restrict__ src, const index_t* __restrict__ index,
                                int64_t rows, int64_t channels, int64_t segments,
                                u64* __restrict__ keys) {
  for (int64_t i = first_row(); i < rows; i += row_stride()) {
    const int64_t s = index[i];
    if (s < 0 || s >= segments) continue;
    const u64 tag = kRowTagMax - static_cast<u32>(i);
    const scalar_t* row = src + i * channels;
    u64* dst = keys + s * channels;
    for (int64_t c = threadIdx.x; c < channels; c += blockDim.x) {
      const u64 key = (static_cast<u64>(order_key(static_cast<float>(row[c]))) << 32) | tag;
      atomicMax(dst + c, key);
    }
  }
}

template <typename scalar_t>
__global__ void decode_keys_kernel(const uint8_t* __restrict__ occupied, int64_t segments,
                                   int64_t channels, u64* __restrict__ keys,
                                   scalar_t* __restrict__ out) {
  for (int64_t s = first_row(); s < segments; s += row_stride()) {
    if (!occupied[s]) continue;
    const int64_t base = s * channels;
    for (int64_t c = threadIdx.x; c < channels; c += blockDim.x) {
      const u64 key = keys[base + c];
      out[base + c] = static_cast<scalar_t>(from_order_key(static_cast<u32>(key >> 32)));
      keys[base + c] = static_cast<u64>(kRowTagMax - static_cast<u32>(key));  // the row
    }
  }
}

template <typename index_t>
__global__ void max_values_f64_kernel(const double* __restrict__ src,
                                      const index_t* __restrict__ index, int64_t rows,
                                      int64_t channels, int64_t segments, u64* __restrict__ best) {
  for (int64_t i = first_row(); i < rows; i += row_stride()) {
    const int64_t s = index[i];
    if (s < 0 || s >= segments) continue;
    for (int64_t c = threadIdx.x; c < channels; c += blockDim.x) {
      atomicMax(best + s * channels + c, order_key(src[i * channels + c]));
    }
  }
}

template <typename index_t>
__global__ void lowest_winner_f64_kernel(const double* __restrict__ src,
                                         const index_t* __restrict__ index, int64_t rows,
                                         int64_t channels, int64_t segments,
                                         const u64* __restrict__ best, u64* __restrict__ argmax) {
  for (int64_t i = first_row(); i < rows; i += row_stride()) {
    const int64_t s = index[i];
    if (s < 0 || s >= segments) continue;
    for (int64_t c = threadIdx.x; c < channels; c += blockDim.x) {
      const int64_t at = s * channels + c;
      if (order_key(src[i * channels + c]) == best[at]) atomicMin(argmax + at, static_cast<u64>(i));
    }
  }
}

__global__ void decode_f64_kernel(int64_t count, u64* __restrict__ best) {
  for (int64_t k = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x; k < count;
       k += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const u64 key = best[k];
    // 0: empty segment, whose 0 bits already read as 0.0.
    if (key != 0) best[k] = static_cast<u64>(__double_as_longlong(from_order_key(key)));
  }
}

template <typename scalar_t, typename index_t>
__global__ void scatter_max_backward_kernel(const scalar_t* __restrict__ grad_out,
                                            const int64_t* __restrict__ argmax,
                                            const index_t* __restrict__ index, int64_t rows,
                                            int64_t channels, int64_t segments,
                                            scalar_t* __restrict__ grad_src) {
  for (int64_t i = first_row(); i < rows; i += row_stride()) {
    const int64_t s = index[i];
    const bool valid = s >= 0 && s < segments;
    scalar_t* dst = grad_src + i * channels;
    for (int64_t c = threadIdx.x; c < channels; c += blockDim.x) {
      scalar_t g = scalar_t(0);
      if (valid && argmax[s * channels + c] == i) g = grad_out[s * channels + c];
      dst[c] = g;
    }
  }
}

// The unsigned type CUDA's atomicCAS takes for a scalar of each dtype, and the moves
// between a scalar and its bits.
template <typename scalar_t>
struct Bits;
template <>
struct Bits<double> {
  using type = unsigned long long;
};
template <>
struct Bits<float> {
  using type = unsigned int;
};
template <>
struct Bits<c10::Half> {
  using type = unsigned short;
};
template <>
struct Bits<c10::BFloat16> {
  using type = unsigned short;
};

template <typename scalar_t>
__device__ __forceinline__ typename Bits<scalar_t>::type to_bits(scalar_t v) {
  typename Bits<scalar_t>::type b;
  memcpy(&b, &v, sizeof(b));
  return b;
}

template <typename scalar_t>
__device__ __forceinline__ scalar_t from_bits(typename Bits<scalar_t>::type b) {
  scalar_t v;
  memcpy(&v, &b, sizeof(b));
  return v;
}

// v replaces best: strictly greater, or the first NaN (nothing replaces a NaN).
template <typename T>
__device__ __forceinline__ bool beats(T v, T best) {
  return v > best || (v != v && best == best);
}

template <typename scalar_t>
__global__ void init_values_kernel(const uint8_t* __restrict__ occupied, int64_t segments,
                                   int64_t channels, scalar_t* __restrict__ out) {
  const scalar_t lowest = static_cast<scalar_t>(__int_as_float(0xff800000));  // -inf
  for (int64_t s = first_row(); s < segments; s += row_stride()) {
    const scalar_t start = occupied[s] ? lowest : scalar_t(0);
    for (int64_t c = threadIdx.x; c < channels; c += blockDim.x) out[s * channels + c] = start;
  }
}

template <typename scalar_t, typename index_t>
__global__ void max_values_cas_kernel(const scalar_t* __restrict__ src,
                                      const index_t* __restrict__ index, int64_t rows,
                                      int64_t channels, int64_t segments, scalar_t* out) {
  using bits_t = typename Bits<scalar_t>::type;
  using acc_t = at::opmath_type<scalar_t>;
  for (int64_t i = first_row(); i < rows; i += row_stride()) {
    const int64_t s = index[i];
    if (s < 0 || s >= segments) continue;
    const scalar_t* row = src + i * channels;
    bits_t* dst = reinterpret_cast<bits_t*>(out + s * channels);
    for (int64_t c = threadIdx.x; c < channels; c += blockDim.x) {
      const acc_t v = static_cast<acc_t>(row[c]);
      const bits_t want = to_bits(v == acc_t(0) ? scalar_t(0) : row[c]);  // -0 -> +0
      bits_t seen = dst[c];  // may be stale: the CAS below returns the current bits
      while (beats(v, static_cast<acc_t>(from_bits<scalar_t>(seen)))) {
        const bits_t before = atomicCAS(dst + c, seen, want);
        if (before == seen) break;
        seen = before;
      }
    }
  }
}

// The dtypes of the one-pass path (a 32-bit order key fits beside the row).
#define ONE_PASS_TYPES(...)                    \
  AT_DISPATCH_CASE(at::kHalf, __VA_ARGS__)     \
  AT_DISPATCH_CASE(at::kBFloat16, __VA_ARGS__) \
  AT_DISPATCH_CASE(at::kFloat, __VA_ARGS__)

dim3 flat_blocks(int64_t count, int threads) {
  return dim3(static_cast<unsigned>(
      std::max<int64_t>(1, std::min<int64_t>((count + threads - 1) / threads, int64_t(1) << 20))));
}

// occupied [segments] uint8: 1 for every segment with a valid row (both one-pass forwards'
// step 1).
template <typename index_t>
at::Tensor occupied_segments(const index_t* index, int64_t rows, int64_t segments,
                             const at::TensorOptions& options, cudaStream_t stream) {
  at::Tensor occupied = at::zeros({segments}, options.dtype(at::kByte));
  if (rows > 0) {
    mark_occupied_kernel<index_t><<<flat_blocks(rows, 256), 256, 0, stream>>>(
        index, rows, segments, occupied.data_ptr<uint8_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return occupied;
}

std::tuple<at::Tensor, at::Tensor> scatter_max_cuda(const at::Tensor& src, const at::Tensor& index,
                                                    int64_t num_segments) {
  check_scatter_max_args(src, index, num_segments, "scatter_max");
  const int64_t rows = src.size(0);
  const int64_t channels = src.size(1);
  const bool f64 = src.scalar_type() == at::kDouble;
  TORCH_CHECK(
      f64 || rows <= int64_t(kRowTagMax),
      "scatter_max: src may have at most 2^32 - 1 rows on CUDA for 16- and 32-bit floats, got ",
      rows);

  c10::cuda::CUDAGuard guard(src.device());
  at::Tensor argmax = f64 ? at::full({num_segments, channels}, -1, src.options().dtype(at::kLong))
                          : at::empty({num_segments, channels}, src.options().dtype(at::kLong));
  at::Tensor out = f64 ? at::zeros({num_segments, channels}, src.options())
                       : at::empty({num_segments, channels}, src.options());
  const int64_t entries = num_segments * channels;
  if (entries == 0) return {out, argmax};
  if (rows == 0 && f64) return {out, argmax};

  const at::Tensor src_c = src.contiguous();
  const at::Tensor idx = index.contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  u64* keys = reinterpret_cast<u64*>(argmax.data_ptr<int64_t>());
  const RowLaunch by_row = row_launch(rows, channels);
  const RowLaunch by_segment = row_launch(num_segments, channels);

  AT_DISPATCH_INDEX_TYPES(idx.scalar_type(), "scatter_max_cuda_index", [&] {
    const index_t* idx_p = idx.data_ptr<index_t>();
    if (f64) {
      u64* best = reinterpret_cast<u64*>(out.data_ptr<double>());
      const double* src_p = src_c.data_ptr<double>();
      max_values_f64_kernel<index_t><<<by_row.grid, by_row.block, 0, stream>>>(
          src_p, idx_p, rows, channels, num_segments, best);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      lowest_winner_f64_kernel<index_t><<<by_row.grid, by_row.block, 0, stream>>>(
          src_p, idx_p, rows, channels, num_segments, best, keys);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      decode_f64_kernel<<<flat_blocks(entries, 256), 256, 0, stream>>>(entries, best);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      return;
    }
    const at::Tensor occupied = occupied_segments(idx_p, rows, num_segments, src.options(), stream);
    const uint8_t* occ_p = occupied.data_ptr<uint8_t>();
    // float64 took the two-pass path above.
    AT_DISPATCH_SWITCH(
        src.scalar_type(), "scatter_max_cuda", ONE_PASS_TYPES([&] {
          scalar_t* out_p = out.data_ptr<scalar_t>();
          init_keys_kernel<scalar_t><<<by_segment.grid, by_segment.block, 0, stream>>>(
              occ_p, num_segments, channels, keys, out_p);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
          if (rows == 0) return;
          max_keys_kernel<scalar_t, index_t><<<by_row.grid, by_row.block, 0, stream>>>(
              src_c.data_ptr<scalar_t>(), idx_p, rows, channels, num_segments, keys);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
          decode_keys_kernel<scalar_t><<<by_segment.grid, by_segment.block, 0, stream>>>(
              occ_p, num_segments, channels, keys, out_p);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        }));
  });
  return {out, argmax};
}

at::Tensor scatter_max_values_cuda(const at::Tensor& src, const at::Tensor& index,
                                   int64_t num_segments) {
  check_scatter_max_args(src, index, num_segments, "scatter_max_values");
  const int64_t rows = src.size(0);
  const int64_t channels = src.size(1);
  c10::cuda::CUDAGuard guard(src.device());
  at::Tensor out = at::empty({num_segments, channels}, src.options());
  if (num_segments * channels == 0) return out;

  const at::Tensor src_c = src.contiguous();
  const at::Tensor idx = index.contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const RowLaunch by_row = row_launch(rows, channels);
  const RowLaunch by_segment = row_launch(num_segments, channels);
  AT_DISPATCH_INDEX_TYPES(idx.scalar_type(), "scatter_max_values_cuda_index", [&] {
    const index_t* idx_p = idx.data_ptr<index_t>();
    const at::Tensor occupied = occupied_segments(idx_p, rows, num_segments, src.options(), stream);
    const uint8_t* occ_p = occupied.data_ptr<uint8_t>();
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::kHalf, at::kBFloat16, src.scalar_type(), "scatter_max_values_cuda", [&] {
          scalar_t* out_p = out.data_ptr<scalar_t>();
          init_values_kernel<scalar_t><<<by_segment.grid, by_segment.block, 0, stream>>>(
              occ_p, num_segments, channels, out_p);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
          if (rows == 0) return;
          max_values_cas_kernel<scalar_t, index_t><<<by_row.grid, by_row.block, 0, stream>>>(
              src_c.data_ptr<scalar_t>(), idx_p, rows, channels, num_segments, out_p);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
  });
  return out;
}

at::Tensor scatter_max_backward_cuda(const at::Tensor& grad_out, const at::Tensor& argmax,
                                     const at::Tensor& index) {
  check_scatter_max_backward_args(grad_out, argmax, index);
  const int64_t rows = index.size(0);
  const int64_t segments = grad_out.size(0);
  const int64_t channels = grad_out.size(1);
  c10::cuda::CUDAGuard guard(grad_out.device());
  at::Tensor grad_src = at::empty({rows, channels}, grad_out.options());
  if (rows == 0 || channels == 0) return grad_src;

  const at::Tensor go = grad_out.contiguous();
  const at::Tensor am = argmax.contiguous();
  const at::Tensor idx = index.contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const RowLaunch launch = row_launch(rows, channels);
  AT_DISPATCH_INDEX_TYPES(idx.scalar_type(), "scatter_max_backward_cuda_index", [&] {
    const index_t* idx_p = idx.data_ptr<index_t>();
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::kHalf, at::kBFloat16, go.scalar_type(), "scatter_max_backward_cuda", [&] {
          scatter_max_backward_kernel<scalar_t, index_t><<<launch.grid, launch.block, 0, stream>>>(
              go.data_ptr<scalar_t>(), am.data_ptr<int64_t>(), idx_p, rows, channels, segments,
              grad_src.data_ptr<scalar_t>());
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
  });
  return grad_src;
}

}  // namespace
}  // namespace pillar_ext

TORCH_LIBRARY_IMPL(pillar_ext, CUDA, m) {
  m.impl("scatter_max", &pillar_ext::scatter_max_cuda);
  m.impl("scatter_max_values", &pillar_ext::scatter_max_values_cuda);
  m.impl("scatter_max_backward", &pillar_ext::scatter_max_backward_cuda);
}
