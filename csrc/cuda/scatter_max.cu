// scatter_max on CUDA: per-segment, per-channel maximum with the winning row;
// scatter_max_values: the same maximum without the row (inference);
// scatter_max_winners: the maximum and winners [N, C] bool, true where a source row holds its
// segment's maximum (the backward state of a differentiable scatter_max_values).
//
// float16 / bfloat16 / float32: rows sorted by segment, then reduced without atomics on the
// output. Each (row i, channel c) is compared by the key
//     (order_key(src[i, c]), lowest i first)
// where order_key maps floats to unsigned integers in the same order (NaN above +inf,
// -0 made +0): the largest key of a segment holds the maximum and, among equal values, the
// lowest row, whatever order the rows are visited in. So the result is deterministic.
//   1. counts[s]: valid rows per segment (one atomicAdd per row, into [segments] int64)
//   2. ends = inclusive cumsum of counts (segment s owns sorted slots [ends[s-1], ends[s]))
//   3. every valid row takes a slot of its segment (an atomic decrement of its count):
//      sorted_row[slot] = i, sorted_seg[slot] = s. The order within a segment is arbitrary.
//   4. out = 0 and argmax = -1 everywhere (dense fills, the only full-canvas traffic;
//      scatter_max_winners fills winners [N, C] with false instead of argmax)
//   5. the sorted slots are cut into chunks of kChunk rows, one thread group each, one
//      thread per vector of channels. A group keeps the running key of its current segment
//      and writes it out when the segment changes: straight into out / argmax when the
//      segment lies inside the chunk, else by a 64-bit atomicMax of
//      order_key << 32 | (0xFFFFFFFF - row) into spill[the chunk where the segment starts].
//   6. one group per chunk decodes the spill of the segment that starts in it and runs on
//      past its end.
// Where scatter_max writes argmax[s, c] = row (steps 5 and 6), scatter_max_winners writes
// winners[row, c] = true: the same row, so the same winner, in a buffer of N bytes a channel
// rather than S int64s (at batch 8 on 512 x 512, N = 1.2M points against S = 2.1M cells:
// 150 MB against 2.1 GB at C = 128); scatter_max_values keeps neither, nor the row.
// Every chunk holds kChunk rows, so a pillar of a thousand points costs no more than a
// thousand pillars of one (the work is balanced by rows, not segments). Before (until
// 2026-12-24) an 8-byte key was written and decoded at every canvas cell and channel:
// four times the bytes of a bf16 canvas, nearly all of them for empty cells.
//
// float64, two passes: atomicMax of the 64-bit order key into out (viewed as integers,
// zero-initialised), then rows equal to the maximum take atomicMin of their row into argmax
// (initialised to -1, the largest unsigned value), then out is decoded. (A 64-bit key leaves
// no room for the row; float64 is for gradcheck and tests, not speed.) scatter_max_values
// of float64 runs it and drops the argmax; scatter_max_winners marks the rows it names.
//
// Rows with a negative index, or an index >= num_segments, are skipped: the kernels never
// write out of bounds (the Python wrapper reports such indices before launching).
//
// Backward: a gather, grad_src[i, c] = argmax[s, c] == i ? grad_out[s, c] : 0 with
// s = index[i]; no atomics, no zero-fill, deterministic. The winners' backward is the same
// gather with winners[i, c] for the test, read in vectors beside grad_src's row, and reads
// grad_out only where a vector holds a winner.

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/cumsum.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/full.h>
#include <ATen/ops/zeros.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstdint>
#include <type_traits>

#include "../scatter_max_args.h"
#include "launch.cuh"

namespace pillar_ext {
namespace {

using u32 = uint32_t;
using u64 = unsigned long long;  // the type CUDA's 64-bit atomics take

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

// Rows of one chunk of the sorted slots (step 5): small enough that the chunks outnumber
// the GPU's thread groups several times over at Waymo scale (154k points: ~9.6k chunks),
// large enough that a crowded segment spills once per chunk rather than once per row.
constexpr int64_t kChunk = 16;

// Steps 1 and 3 of the sorted path: count the valid rows of every segment, then hand each
// row a slot of its segment by counting back down (ends[s] - old count: the slots
// ends[s] - counts[s] ... ends[s] - 1, in whatever order the rows arrive).
template <typename index_t>
__global__ void count_rows_kernel(const index_t* __restrict__ index, int64_t rows, int64_t segments,
                                  u64* __restrict__ counts) {
  for (int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x; i < rows;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t s = index[i];
    if (s >= 0 && s < segments) atomicAdd(counts + s, u64(1));
  }
}

template <typename index_t>
__global__ void sort_rows_kernel(const index_t* __restrict__ index, int64_t rows, int64_t segments,
                                 const int64_t* __restrict__ ends, u64* __restrict__ counts,
                                 int64_t* __restrict__ sorted_row,
                                 int64_t* __restrict__ sorted_seg) {
  for (int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x; i < rows;
       i += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t s = index[i];
    if (s < 0 || s >= segments) continue;
    const int64_t slot = ends[s] - static_cast<int64_t>(atomicAdd(counts + s, ~u64(0)));  // -1
    sorted_row[slot] = i;
    sorted_seg[slot] = s;
  }
}

// What a forward keeps beside out: nothing (scatter_max_values), argmax [S, C]
// (scatter_max) or winners [N, C] (scatter_max_winners).
enum class Keep { kValues, kArgmax, kWinners };

// The first sorted slot of segment s (its end is ends[s]).
__device__ __forceinline__ int64_t segment_begin(const int64_t* ends, int64_t s) {
  return s == 0 ? 0 : ends[s - 1];
}

// Step 5. One thread group per chunk, one thread per VEC channels. For Keep::kValues the
// rows are not tracked and spill keys carry no row.
template <typename scalar_t, int VEC, Keep kKeep>
__global__ void chunk_max_kernel(const scalar_t* __restrict__ src,
                                 const int64_t* __restrict__ sorted_row,
                                 const int64_t* __restrict__ sorted_seg,
                                 const int64_t* __restrict__ ends, int64_t segments,
                                 int64_t channels, int64_t chunks, u64* __restrict__ spill,
                                 scalar_t* __restrict__ out, int64_t* __restrict__ argmax,
                                 bool* __restrict__ winners) {
  constexpr bool kRows = kKeep != Keep::kValues;
  const int64_t total = ends[segments - 1];  // valid rows
  const int64_t vectors = channels / VEC;
  for (int64_t chunk = first_row(); chunk < chunks; chunk += row_stride()) {
    const int64_t begin = chunk * kChunk;
    if (begin >= total) break;  // later chunks of this thread begin later still
    const int64_t limit = begin + kChunk;
    const int64_t stop = limit < total ? limit : total;
    for (int64_t g = threadIdx.x; g < vectors; g += blockDim.x) {
      const int64_t c0 = g * VEC;
      u32 key[VEC];
      int64_t row[VEC];
      int64_t current = sorted_seg[begin];
      // Writes the running maximum of segment `current` (the whole segment when it lies in
      // this chunk, else this chunk's part of it, merged by atomicMax), then resets it.
      auto flush = [&]() {
        const int64_t first = segment_begin(ends, current);
        const int64_t at = current * channels + c0;
        if (first >= begin && ends[current] <= limit) {
          Pack<scalar_t, VEC> values;
#pragma unroll
          for (int j = 0; j < VEC; ++j) {
            values.v[j] = static_cast<scalar_t>(from_order_key(key[j]));
            if constexpr (kKeep == Keep::kArgmax) argmax[at + j] = row[j];
            if constexpr (kKeep == Keep::kWinners) winners[row[j] * channels + c0 + j] = true;
          }
          *reinterpret_cast<Pack<scalar_t, VEC>*>(out + at) = values;
        } else {
          u64* dst = spill + (first / kChunk) * channels + c0;
#pragma unroll
          for (int j = 0; j < VEC; ++j) {
            const u64 tag = kRows ? u64(kRowTagMax - static_cast<u32>(row[j])) : 0;
            atomicMax(dst + j, (static_cast<u64>(key[j]) << 32) | tag);
          }
        }
#pragma unroll
        for (int j = 0; j < VEC; ++j) {
          key[j] = 0;  // below every real key
          row[j] = INT64_MAX;
        }
      };
#pragma unroll
      for (int j = 0; j < VEC; ++j) {
        key[j] = 0;
        row[j] = INT64_MAX;
      }
      for (int64_t k = begin; k < stop; ++k) {
        const int64_t s = sorted_seg[k];
        const int64_t r = sorted_row[k];
        if (s != current) {
          flush();
          current = s;
        }
        const Pack<scalar_t, VEC> values = *reinterpret_cast<const Pack<scalar_t, VEC>*>(
            src + r * channels + c0);
#pragma unroll
        for (int j = 0; j < VEC; ++j) {
          const u32 kj = order_key(static_cast<float>(values.v[j]));
          if (kj > key[j] || (kRows && kj == key[j] && r < row[j])) {
            key[j] = kj;
            row[j] = r;
          }
        }
      }
      flush();
    }
  }
}

// Step 6: the segment that starts in a chunk and runs past its end (at most one: the
// chunk's last) takes its maximum from the chunk's spill.
template <typename scalar_t, Keep kKeep>
__global__ void decode_spill_kernel(const int64_t* __restrict__ sorted_seg,
                                    const int64_t* __restrict__ ends, int64_t segments,
                                    int64_t channels, int64_t chunks, const u64* __restrict__ spill,
                                    scalar_t* __restrict__ out, int64_t* __restrict__ argmax,
                                    bool* __restrict__ winners) {
  const int64_t total = ends[segments - 1];
  for (int64_t chunk = first_row(); chunk < chunks; chunk += row_stride()) {
    const int64_t begin = chunk * kChunk;
    if (begin >= total) break;
    const int64_t limit = begin + kChunk;
    const int64_t last = (limit < total ? limit : total) - 1;
    const int64_t s = sorted_seg[last];
    if (segment_begin(ends, s) < begin || ends[s] <= limit) continue;
    for (int64_t c = threadIdx.x; c < channels; c += blockDim.x) {
      const u64 key = spill[chunk * channels + c];
      out[s * channels + c] = static_cast<scalar_t>(from_order_key(static_cast<u32>(key >> 32)));
      const int64_t row = static_cast<int64_t>(kRowTagMax - static_cast<u32>(key));
      if constexpr (kKeep == Keep::kArgmax) argmax[s * channels + c] = row;
      if constexpr (kKeep == Keep::kWinners) winners[row * channels + c] = true;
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

// float64's winners: the rows its argmax names (argmax [S, C], -1 where empty).
__global__ void winners_from_argmax_kernel(const int64_t* __restrict__ argmax, int64_t count,
                                           int64_t channels, bool* __restrict__ winners) {
  for (int64_t k = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x; k < count;
       k += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t row = argmax[k];
    if (row >= 0) winners[row * channels + k % channels] = true;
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

// VEC winner bytes read as one unsigned integer (byte j is channel c0 + j).
template <int VEC>
struct WinnerBits;
template <>
struct WinnerBits<1> {
  using type = uint8_t;
};
template <>
struct WinnerBits<2> {
  using type = uint16_t;
};
template <>
struct WinnerBits<4> {
  using type = uint32_t;
};
template <>
struct WinnerBits<8> {
  using type = uint64_t;
};

// grad_src[i, c] = winners[i, c] ? grad_out[index[i], c] : 0, VEC channels a thread: one
// load of VEC winner bytes, grad_out's vector read only when one of them is set (a pillar of
// k points has one winner per channel among them), one store.
template <typename scalar_t, typename index_t, int VEC>
__global__ void scatter_max_winners_backward_kernel(const scalar_t* __restrict__ grad_out,
                                                    const bool* __restrict__ winners,
                                                    const index_t* __restrict__ index, int64_t rows,
                                                    int64_t channels, int64_t segments,
                                                    scalar_t* __restrict__ grad_src) {
  using bits_t = typename WinnerBits<VEC>::type;
  const int64_t vectors = channels / VEC;
  for (int64_t i = first_row(); i < rows; i += row_stride()) {
    const int64_t s = index[i];
    const bool valid = s >= 0 && s < segments;
    for (int64_t g = threadIdx.x; g < vectors; g += blockDim.x) {
      const int64_t c0 = g * VEC;
      Pack<scalar_t, VEC> values;
#pragma unroll
      for (int j = 0; j < VEC; ++j) values.v[j] = scalar_t(0);
      const bits_t won = valid ? *reinterpret_cast<const bits_t*>(winners + i * channels + c0) : 0;
      if (won != 0) {
        const Pack<scalar_t, VEC> upstream = *reinterpret_cast<const Pack<scalar_t, VEC>*>(
            grad_out + s * channels + c0);
#pragma unroll
        for (int j = 0; j < VEC; ++j)
          if ((won >> (8 * j)) & 0xFF) values.v[j] = upstream.v[j];
      }
      *reinterpret_cast<Pack<scalar_t, VEC>*>(grad_src + i * channels + c0) = values;
    }
  }
}

// The dtypes of the sorted path (a 32-bit order key fits beside a 32-bit row tag).
#define SORTED_TYPES(...)                      \
  AT_DISPATCH_CASE(at::kHalf, __VA_ARGS__)     \
  AT_DISPATCH_CASE(at::kBFloat16, __VA_ARGS__) \
  AT_DISPATCH_CASE(at::kFloat, __VA_ARGS__)

dim3 flat_blocks(int64_t count, int threads) {
  return dim3(static_cast<unsigned>(
      std::max<int64_t>(1, std::min<int64_t>((count + threads - 1) / threads, int64_t(1) << 20))));
}

// The widest vector (at most 16 bytes) that divides the channels and that src's first row
// is aligned to; out, a fresh allocation, is aligned to anything.
template <typename scalar_t>
int vector_width(const scalar_t* src, int64_t channels) {
  int vec = 16 / static_cast<int>(sizeof(scalar_t));
  while (vec > 1 &&
         (channels % vec != 0 || reinterpret_cast<uintptr_t>(src) % (vec * sizeof(scalar_t)) != 0))
    vec /= 2;
  return vec;
}

// Halves vec until p, an array of elements of `bytes` bytes, is aligned to vec of them.
int aligned_width(int vec, const void* p, int bytes) {
  while (vec > 1 && reinterpret_cast<uintptr_t>(p) % (vec * bytes) != 0) vec /= 2;
  return vec;
}

// Steps 1-3 and 5-6 of the sorted path (the caller has filled out with 0, argmax with -1
// for Keep::kArgmax, winners with false for Keep::kWinners). src contiguous
// [rows, channels], rows >= 1, segments >= 1.
template <typename scalar_t, typename index_t, Keep kKeep>
void sorted_segment_max(const scalar_t* src, const index_t* index, int64_t rows, int64_t channels,
                        int64_t segments, const at::TensorOptions& options, scalar_t* out,
                        int64_t* argmax, bool* winners, cudaStream_t stream) {
  const at::TensorOptions as_long = options.dtype(at::kLong);
  at::Tensor counts = at::zeros({segments}, as_long);
  u64* counts_p = reinterpret_cast<u64*>(counts.data_ptr<int64_t>());
  count_rows_kernel<index_t>
      <<<flat_blocks(rows, 256), 256, 0, stream>>>(index, rows, segments, counts_p);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  const at::Tensor ends = at::cumsum(counts, 0);
  at::Tensor sorted_row = at::empty({rows}, as_long);
  at::Tensor sorted_seg = at::empty({rows}, as_long);
  const int64_t* ends_p = ends.data_ptr<int64_t>();
  sort_rows_kernel<index_t><<<flat_blocks(rows, 256), 256, 0, stream>>>(
      index, rows, segments, ends_p, counts_p, sorted_row.data_ptr<int64_t>(),
      sorted_seg.data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();

  const int64_t chunks = (rows + kChunk - 1) / kChunk;  // the valid rows need no more
  at::Tensor spill = at::zeros({chunks, channels}, as_long);
  u64* spill_p = reinterpret_cast<u64*>(spill.data_ptr<int64_t>());
  const int vec = vector_width(src, channels);
  const RowLaunch by_chunk = row_launch(chunks, channels / vec);
  auto launch = [&](auto width) {
    constexpr int VEC = decltype(width)::value;
    chunk_max_kernel<scalar_t, VEC, kKeep><<<by_chunk.grid, by_chunk.block, 0, stream>>>(
        src, sorted_row.data_ptr<int64_t>(), sorted_seg.data_ptr<int64_t>(), ends_p, segments,
        channels, chunks, spill_p, out, argmax, winners);
  };
  with_vector_width(vec, launch);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  const RowLaunch by_chunk_channel = row_launch(chunks, channels);
  decode_spill_kernel<scalar_t, kKeep>
      <<<by_chunk_channel.grid, by_chunk_channel.block, 0, stream>>>(
          sorted_seg.data_ptr<int64_t>(), ends_p, segments, channels, chunks, spill_p, out, argmax,
          winners);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// float64 (two passes over atomics; see the top of the file). out zero-filled, argmax -1.
template <typename index_t>
void f64_segment_max(const double* src, const index_t* index, int64_t rows, int64_t channels,
                     int64_t segments, double* out, int64_t* argmax, cudaStream_t stream) {
  u64* best = reinterpret_cast<u64*>(out);
  const RowLaunch by_row = row_launch(rows, channels);
  max_values_f64_kernel<index_t>
      <<<by_row.grid, by_row.block, 0, stream>>>(src, index, rows, channels, segments, best);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  lowest_winner_f64_kernel<index_t><<<by_row.grid, by_row.block, 0, stream>>>(
      src, index, rows, channels, segments, best, reinterpret_cast<u64*>(argmax));
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  decode_f64_kernel<<<flat_blocks(segments * channels, 256), 256, 0, stream>>>(segments * channels,
                                                                               best);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// The three forwards: (out, argmax) for Keep::kArgmax, (out, winners) for Keep::kWinners,
// (out, undefined) for Keep::kValues. float64 computes its argmax in every case.
std::tuple<at::Tensor, at::Tensor> segment_max_cuda(const at::Tensor& src, const at::Tensor& index,
                                                    int64_t num_segments, Keep keep) {
  const int64_t rows = src.size(0);
  const int64_t channels = src.size(1);
  const bool f64 = src.scalar_type() == at::kDouble;
  c10::cuda::CUDAGuard guard(src.device());
  at::Tensor out = at::zeros({num_segments, channels}, src.options());
  at::Tensor argmax, winners;
  if (keep == Keep::kArgmax || f64)
    argmax = at::full({num_segments, channels}, -1, src.options().dtype(at::kLong));
  if (keep == Keep::kWinners) winners = at::zeros({rows, channels}, src.options().dtype(at::kBool));
  const at::Tensor kept = keep == Keep::kWinners ? winners : argmax;
  if (rows == 0 || num_segments * channels == 0) return {out, kept};

  const at::Tensor src_c = src.contiguous();
  const at::Tensor idx = index.contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  int64_t* argmax_p = argmax.defined() ? argmax.data_ptr<int64_t>() : nullptr;
  bool* winners_p = winners.defined() ? winners.data_ptr<bool>() : nullptr;
  AT_DISPATCH_INDEX_TYPES(idx.scalar_type(), "scatter_max_cuda_index", [&] {
    const index_t* idx_p = idx.data_ptr<index_t>();
    if (f64) {
      f64_segment_max<index_t>(src_c.data_ptr<double>(), idx_p, rows, channels, num_segments,
                               out.data_ptr<double>(), argmax_p, stream);
      if (keep == Keep::kWinners) {
        const int64_t count = num_segments * channels;
        winners_from_argmax_kernel<<<flat_blocks(count, 256), 256, 0, stream>>>(
            argmax_p, count, channels, winners_p);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      }
      return;
    }
    AT_DISPATCH_SWITCH(src.scalar_type(), "scatter_max_cuda", SORTED_TYPES([&] {
                         const scalar_t* src_p = src_c.data_ptr<scalar_t>();
                         scalar_t* out_p = out.data_ptr<scalar_t>();
                         switch (keep) {
                           case Keep::kValues:
                             sorted_segment_max<scalar_t, index_t, Keep::kValues>(
                                 src_p, idx_p, rows, channels, num_segments, src.options(), out_p,
                                 nullptr, nullptr, stream);
                             break;
                           case Keep::kArgmax:
                             sorted_segment_max<scalar_t, index_t, Keep::kArgmax>(
                                 src_p, idx_p, rows, channels, num_segments, src.options(), out_p,
                                 argmax_p, nullptr, stream);
                             break;
                           case Keep::kWinners:
                             sorted_segment_max<scalar_t, index_t, Keep::kWinners>(
                                 src_p, idx_p, rows, channels, num_segments, src.options(), out_p,
                                 nullptr, winners_p, stream);
                             break;
                         }
                       }));
  });
  return {out, kept};
}

// The sorted path tags spilled keys with a 32-bit row.
void check_row_count(const at::Tensor& src, const char* op) {
  TORCH_CHECK(src.scalar_type() == at::kDouble || src.size(0) <= int64_t(kRowTagMax), op,
              ": src may have at most 2^32 - 1 rows on CUDA for 16- and 32-bit floats, got ",
              src.size(0));
}

std::tuple<at::Tensor, at::Tensor> scatter_max_cuda(const at::Tensor& src, const at::Tensor& index,
                                                    int64_t num_segments) {
  check_scatter_max_args(src, index, num_segments, "scatter_max");
  check_row_count(src, "scatter_max");
  return segment_max_cuda(src, index, num_segments, Keep::kArgmax);
}

at::Tensor scatter_max_values_cuda(const at::Tensor& src, const at::Tensor& index,
                                   int64_t num_segments) {
  check_scatter_max_args(src, index, num_segments, "scatter_max_values");
  return std::get<0>(segment_max_cuda(src, index, num_segments, Keep::kValues));
}

std::tuple<at::Tensor, at::Tensor> scatter_max_winners_cuda(const at::Tensor& src,
                                                            const at::Tensor& index,
                                                            int64_t num_segments) {
  check_scatter_max_args(src, index, num_segments, "scatter_max_winners");
  check_row_count(src, "scatter_max_winners");
  return segment_max_cuda(src, index, num_segments, Keep::kWinners);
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

at::Tensor scatter_max_winners_backward_cuda(const at::Tensor& grad_out, const at::Tensor& winners,
                                             const at::Tensor& index) {
  check_scatter_max_winners_backward_args(grad_out, winners, index);
  const int64_t rows = index.size(0);
  const int64_t segments = grad_out.size(0);
  const int64_t channels = grad_out.size(1);
  c10::cuda::CUDAGuard guard(grad_out.device());
  at::Tensor grad_src = at::empty({rows, channels}, grad_out.options());
  if (rows == 0 || channels == 0) return grad_src;

  const at::Tensor go = grad_out.contiguous();
  const at::Tensor won = winners.contiguous();
  const at::Tensor idx = index.contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_INDEX_TYPES(idx.scalar_type(), "scatter_max_winners_backward_cuda_index", [&] {
    const index_t* idx_p = idx.data_ptr<index_t>();
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::kHalf, at::kBFloat16, go.scalar_type(), "scatter_max_winners_backward_cuda", [&] {
          const scalar_t* go_p = go.data_ptr<scalar_t>();
          const bool* won_p = won.data_ptr<bool>();
          // grad_src is fresh; grad_out and winners may be views at any offset.
          const int vec = aligned_width(vector_width(go_p, channels), won_p, 1);
          const RowLaunch launch = row_launch(rows, channels / vec);
          auto run = [&](auto width) {
            constexpr int VEC = decltype(width)::value;
            // vector_width never exceeds 16 bytes: wider instantiations are not compiled.
            if constexpr (VEC * sizeof(scalar_t) <= 16) {
              scatter_max_winners_backward_kernel<scalar_t, index_t, VEC>
                  <<<launch.grid, launch.block, 0, stream>>>(
                      go_p, won_p, idx_p, rows, channels, segments, grad_src.data_ptr<scalar_t>());
            }
          };
          with_vector_width(vec, run);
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
  m.impl("scatter_max_winners", &pillar_ext::scatter_max_winners_cuda);
  m.impl("scatter_max_winners_backward", &pillar_ext::scatter_max_winners_backward_cuda);
}
