// batch_norm_relu on CUDA: training-mode BatchNorm over the rows of [N, C], then ReLU.
//
// Tuned for the detector's per-point MLPs (C = 128, bf16, N = 0.3-1.2M): every pass is
// memory-bound, so the forward reads x twice and writes out once, the backward reads x and
// grad_out twice and writes grad_input once, and nothing else of size N x C is touched (the
// ReLU mask is recomputed, never saved).
//
// Thread layout of every [N, C] pass: a thread owns VEC consecutive channels (one 16-byte
// load: 8 half / bf16, 4 float, 2 double) when C is a multiple of VEC and the rows are
// 16-byte aligned, else VEC = 1. threadIdx.x walks the channel vectors of a row (at most 64
// a block; grid.y takes more), threadIdx.y the rows in flight (256 threads a block), and
// each thread issues several rows' loads before using them (kUnroll; 2 in pass 6), to keep
// enough bytes in flight. Every grid is one wave of the blocks that fit on the GPU at once
// (the occupancy query), so no part-filled second wave trails.
//
//   1. stats_partials: grid.x row blocks (at most kMaxRowBlocks), each a contiguous range
//      of rows. Welford per thread (float; double for double input), Chan's merge over
//      threadIdx.y in shared memory, one (mean, M2) partial per row block and channel (a
//      block's count follows from the range).
//   2. stats_finalize: per channel, Chan's merge of the partials in double, in a fixed
//      order; writes mean, invstd and scale = weight * invstd.
//   3. apply: out = relu((x - mean) * scale + bias) (bn_pre: the roundings the backward
//      repeats to recompute the mask).
//   4. backward_partials: per row block, sums of g and g * (x - mean) (float; double for
//      double input), g = grad_out * (pre > 0).
//   5. backward_finalize: per channel, the partials summed in double; grad_weight,
//      grad_bias, and the coefficients of grad_input = scale * g - shift - slope * (x - mean).
//   6. backward_apply: grad_input, element-wise.
// batch_norm_add_relu: pass 3 adds the residual before the ReLU; pass 4 takes the mask
// from the forward's output (out > 0) instead of recomputing it, and stores
// g = grad_out * mask, which is grad_residual; pass 6 reads that g back instead of
// grad_out, so it needs no mask.
// No atomics: the results are deterministic. No host synchronisation; the small per-channel
// buffers come from torch's allocator; everything runs on the current stream (so CUDA graph
// capture works). Nothing newer than sm_70 is used.

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <tuple>
#include <vector>

#include "../batch_norm_relu_args.h"
#include "launch.cuh"

namespace pillar_ext {
namespace {

constexpr int kThreads = 256;
constexpr int kMaxVectorsPerBlock = 64;
// Rows whose loads a thread issues before using them. The backward's element-wise pass
// holds two tensors' rows (x and grad_out): 4 of each take 150 registers with bf16 (one
// block an SM), 2 leave room for three blocks, which keeps more bytes in flight.
constexpr int kUnroll = 4;
constexpr int kBackwardApplyUnroll = 2;
// Row blocks of the reductions: partials are [row blocks, C], merged per channel by pass 2
// or 5; more row blocks than this would only lengthen that merge.
constexpr int64_t kMaxRowBlocks = 1024;
// Pass 2 and 5: kFinalizeChannels channels a block, kFinalizeLanes threads each (enough
// lanes that each merges only a few partials: the Chan merge is a chain of divisions).
constexpr int kFinalizeChannels = 8;
constexpr int kFinalizeLanes = 32;

int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

__host__ __device__ __forceinline__ int64_t min64(int64_t a, int64_t b) { return a < b ? a : b; }

// The channel vectors of a block and the rows it has in flight.
struct ChannelLayout {
  int vec;          // channels a thread
  int64_t vectors;  // C / vec
  int groups;       // grid.y: blocks across the channels
  int bx;           // blockDim.x: channel vectors a block
  int by;           // blockDim.y: rows in flight
};

ChannelLayout channel_layout(int64_t channels, int vec) {
  ChannelLayout l;
  l.vec = vec;
  l.vectors = channels / vec;
  const int64_t groups = ceil_div(l.vectors, kMaxVectorsPerBlock);
  TORCH_CHECK(groups <= 65535, "batch_norm_relu: input has too many channels for CUDA (", channels,
              ")");
  l.groups = static_cast<int>(groups);
  l.bx = static_cast<int>(ceil_div(l.vectors, groups));  // balanced across the groups
  l.by = std::max(1, kThreads / l.bx);
  return l;
}

// The 16-byte vector when every [N, C] tensor given allows it, else scalars.
template <typename scalar_t>
int vector_width(int64_t channels, const void* a, const void* b) {
  constexpr int kVec = 16 / static_cast<int>(sizeof(scalar_t));
  const bool aligned = reinterpret_cast<uintptr_t>(a) % 16 == 0 &&
                       (b == nullptr || reinterpret_cast<uintptr_t>(b) % 16 == 0);
  return channels % kVec == 0 && aligned ? kVec : 1;
}

// Blocks of `kernel` (block threads, shared bytes) resident on the whole GPU at once: one
// full wave, so that a grid of that many leaves no part-filled second wave. Host-side
// queries only (no synchronisation; fine under graph capture).
template <typename Kernel>
int64_t resident_blocks(Kernel kernel, const at::Tensor& t, int threads, size_t shared) {
  int sms = 0, per_sm = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, t.get_device()));
  C10_CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kernel, threads, shared));
  return std::max<int64_t>(1, int64_t(sms) * std::max(1, per_sm));
}

// Contiguous row ranges of the reduction passes: one wave across the channel groups, every
// block non-empty.
struct RowBlocks {
  int64_t count;
  int64_t rows_per_block;
};

RowBlocks row_blocks(int64_t rows, const ChannelLayout& l, int64_t resident) {
  const int64_t wanted = std::max<int64_t>(1, resident / l.groups);
  const int64_t blocks = std::max<int64_t>(1,
                                           std::min({ceil_div(rows, l.by), wanted, kMaxRowBlocks}));
  const int64_t per_block = ceil_div(rows, blocks);
  return {ceil_div(rows, per_block), per_block};
}

// The element-wise passes stride over the rows with one wave of blocks.
dim3 apply_grid(int64_t rows, const ChannelLayout& l, int64_t resident, int unroll) {
  const int64_t wanted = std::max<int64_t>(1, resident / l.groups);
  const int64_t blocks = std::max<int64_t>(1, std::min(ceil_div(rows, l.by * unroll), wanted));
  return dim3(static_cast<unsigned>(blocks), static_cast<unsigned>(l.groups));
}

template <typename scalar_t, int VEC>
__device__ __forceinline__ Pack<scalar_t, VEC> load_pack(const scalar_t* p) {
  return *reinterpret_cast<const Pack<scalar_t, VEC>*>(p);
}

// (count, mean, M2) of a into a, merging b (Chan et al.); b empty leaves a as it is.
template <typename acc_t>
__device__ __forceinline__ void chan_merge(acc_t& count, acc_t& mean, acc_t& m2, acc_t count_b,
                                           acc_t mean_b, acc_t m2_b) {
  if (count_b == acc_t(0)) return;
  const acc_t total = count + count_b;
  const acc_t delta = mean_b - mean;
  const acc_t share = count_b / total;
  mean += delta * share;
  m2 += m2_b + delta * delta * count * share;
  count = total;
}

// The smallest power of two >= v (v >= 1): the first stride of the tree merges over
// threadIdx.y, which need not be a power of two.
__device__ __forceinline__ int tree_top(int v) {
  int p = 1;
  while (p < v) p <<= 1;
  return p;
}

// Pass 1. Dynamic shared memory: 2 * VEC + 1 acc_t per thread.
template <typename scalar_t, typename acc_t, int VEC>
__global__ void __launch_bounds__(kThreads)
    stats_partials_kernel(const scalar_t* __restrict__ x, int64_t rows, int64_t channels,
                          int64_t rows_per_block, acc_t* __restrict__ part_mean,
                          acc_t* __restrict__ part_m2) {
  extern __shared__ __align__(16) unsigned char shared_raw[];
  acc_t* shared = reinterpret_cast<acc_t*>(shared_raw);
  const int tx = threadIdx.x, ty = threadIdx.y, bx = blockDim.x, by = blockDim.y;
  const int64_t v = static_cast<int64_t>(blockIdx.y) * bx + tx;
  const bool active = v < channels / VEC;
  const int64_t c0 = v * VEC;
  const int64_t r0 = static_cast<int64_t>(blockIdx.x) * rows_per_block;
  const int64_t r1 = min64(rows, r0 + rows_per_block);

  acc_t count = 0;
  acc_t mean[VEC], m2[VEC];
#pragma unroll
  for (int j = 0; j < VEC; ++j) mean[j] = m2[j] = acc_t(0);
  if (active) {
    for (int64_t r = r0 + ty; r < r1; r += kUnroll * by) {
      Pack<scalar_t, VEC> p[kUnroll];
#pragma unroll
      for (int u = 0; u < kUnroll; ++u) {
        const int64_t row = r + int64_t(u) * by;
        if (row < r1) p[u] = load_pack<scalar_t, VEC>(x + row * channels + c0);
      }
#pragma unroll
      for (int u = 0; u < kUnroll; ++u) {
        if (r + int64_t(u) * by >= r1) break;
        count += acc_t(1);
        const acc_t inv = acc_t(1) / count;  // one division for the VEC channels
#pragma unroll
        for (int j = 0; j < VEC; ++j) {
          const acc_t value = static_cast<acc_t>(p[u].v[j]);
          const acc_t delta = value - mean[j];
          mean[j] += delta * inv;
          m2[j] += delta * (value - mean[j]);
        }
      }
    }
  }

  // Chan's merge over threadIdx.y. Layout [quantity][slot] with slot = ty * bx + tx, so that
  // neighbouring threads touch neighbouring words.
  const int slots = bx * by;
  const int slot = ty * bx + tx;
  acc_t* s_count = shared;
  acc_t* s_mean = shared + slots;
  acc_t* s_m2 = shared + slots * (1 + VEC);
  s_count[slot] = count;
#pragma unroll
  for (int j = 0; j < VEC; ++j) {
    s_mean[j * slots + slot] = mean[j];
    s_m2[j * slots + slot] = m2[j];
  }
  __syncthreads();
  for (int stride = tree_top(by) / 2; stride > 0; stride /= 2) {
    if (ty < stride && ty + stride < by) {
      const int other = slot + stride * bx;
      const acc_t count_b = s_count[other];
#pragma unroll
      for (int j = 0; j < VEC; ++j) {
        acc_t n = count;
        chan_merge(n, mean[j], m2[j], count_b, s_mean[j * slots + other], s_m2[j * slots + other]);
        s_mean[j * slots + slot] = mean[j];
        s_m2[j * slots + slot] = m2[j];
      }
      count += count_b;
      s_count[slot] = count;
    }
    __syncthreads();
  }
  if (ty == 0 && active) {
    const int64_t at = static_cast<int64_t>(blockIdx.x) * channels + c0;
#pragma unroll
    for (int j = 0; j < VEC; ++j) {
      part_mean[at + j] = mean[j];
      part_m2[at + j] = m2[j];
    }
  }
}

// Pass 2: one thread column per channel, kFinalizeLanes lanes merging the row blocks
// lane, lane + kFinalizeLanes, ... in double, then a fixed tree over the lanes.
template <typename acc_t>
__global__ void __launch_bounds__(kFinalizeChannels* kFinalizeLanes)
    stats_finalize_kernel(const acc_t* __restrict__ part_mean, const acc_t* __restrict__ part_m2,
                          int64_t blocks, int64_t rows_per_block, int64_t rows, int64_t channels,
                          double eps, const acc_t* __restrict__ weight, acc_t* __restrict__ mean,
                          acc_t* __restrict__ invstd, acc_t* __restrict__ scale) {
  __shared__ double s_count[kFinalizeLanes][kFinalizeChannels];
  __shared__ double s_mean[kFinalizeLanes][kFinalizeChannels];
  __shared__ double s_m2[kFinalizeLanes][kFinalizeChannels];
  const int tx = threadIdx.x, ty = threadIdx.y;
  const int64_t ch = static_cast<int64_t>(blockIdx.x) * kFinalizeChannels + tx;
  double count = 0, mu = 0, m2 = 0;
  if (ch < channels) {
    for (int64_t b = ty; b < blocks; b += kFinalizeLanes) {
      const double nb = static_cast<double>(min64(rows_per_block, rows - b * rows_per_block));
      chan_merge(count, mu, m2, nb, static_cast<double>(part_mean[b * channels + ch]),
                 static_cast<double>(part_m2[b * channels + ch]));
    }
  }
  s_count[ty][tx] = count;
  s_mean[ty][tx] = mu;
  s_m2[ty][tx] = m2;
  __syncthreads();
  for (int stride = kFinalizeLanes / 2; stride > 0; stride /= 2) {
    if (ty < stride) {
      chan_merge(count, mu, m2, s_count[ty + stride][tx], s_mean[ty + stride][tx],
                 s_m2[ty + stride][tx]);
      s_count[ty][tx] = count;
      s_mean[ty][tx] = mu;
      s_m2[ty][tx] = m2;
    }
    __syncthreads();
  }
  if (ty == 0 && ch < channels) {
    const double var = m2 / count;  // biased, as BatchNorm normalises
    const acc_t inv = static_cast<acc_t>(1.0 / sqrt(var + eps));
    mean[ch] = static_cast<acc_t>(mu);
    invstd[ch] = inv;
    scale[ch] = bn_mul(weight[ch], inv);
  }
}

// Pass 3. kResidual (batch_norm_add_relu): the [rows, channels] contiguous residual is
// added to the pre-activation before the ReLU.
template <typename scalar_t, typename acc_t, int VEC, int UNROLL, bool kResidual>
__global__ void __launch_bounds__(kThreads)
    apply_kernel(const scalar_t* __restrict__ x, int64_t rows, int64_t channels,
                 const acc_t* __restrict__ mean, const acc_t* __restrict__ scale,
                 const acc_t* __restrict__ bias, const scalar_t* __restrict__ residual,
                 scalar_t* __restrict__ out, int64_t out_ld) {
  const int64_t v = static_cast<int64_t>(blockIdx.y) * blockDim.x + threadIdx.x;
  if (v >= channels / VEC) return;
  const int64_t c0 = v * VEC;
  acc_t mu[VEC], k[VEC], b[VEC];
#pragma unroll
  for (int j = 0; j < VEC; ++j) {
    mu[j] = mean[c0 + j];
    k[j] = scale[c0 + j];
    b[j] = bias[c0 + j];
  }
  const int64_t stride = static_cast<int64_t>(gridDim.x) * blockDim.y;
  for (int64_t r = first_row(); r < rows; r += UNROLL * stride) {
    Pack<scalar_t, VEC> p[UNROLL];
    Pack<scalar_t, kResidual ? VEC : 1> pr[kResidual ? UNROLL : 1];
#pragma unroll
    for (int u = 0; u < UNROLL; ++u) {
      const int64_t row = r + u * stride;
      if (row < rows) {
        p[u] = load_pack<scalar_t, VEC>(x + row * channels + c0);
        if constexpr (kResidual) pr[u] = load_pack<scalar_t, VEC>(residual + row * channels + c0);
      }
    }
#pragma unroll
    for (int u = 0; u < UNROLL; ++u) {
      const int64_t row = r + u * stride;
      if (row >= rows) break;
      Pack<scalar_t, VEC> o;
#pragma unroll
      for (int j = 0; j < VEC; ++j) {
        acc_t pre = bn_pre(static_cast<acc_t>(p[u].v[j]), mu[j], k[j], b[j]);
        if constexpr (kResidual) pre = bn_add(pre, static_cast<acc_t>(pr[u].v[j]));
        o.v[j] = static_cast<scalar_t>(bn_relu(pre));
      }
      *reinterpret_cast<Pack<scalar_t, VEC>*>(out + row * out_ld + c0) = o;
    }
  }
}

// Pass 4. Dynamic shared memory: 2 * VEC acc_t per thread. kFromOutput
// (batch_norm_add_relu): the mask is out > 0, read from the forward's output
// ([rows, channels] contiguous) instead of recomputed, and g is stored to g_store
// ([rows, channels] contiguous: the residual's gradient, which pass 6 then reads as its g).
template <typename scalar_t, typename acc_t, int VEC, bool kFromOutput>
__global__ void __launch_bounds__(kThreads)
    backward_partials_kernel(const scalar_t* __restrict__ grad_out, int64_t go_ld,
                             const scalar_t* __restrict__ x, int64_t rows, int64_t channels,
                             int64_t rows_per_block, const acc_t* __restrict__ weight,
                             const acc_t* __restrict__ bias, const acc_t* __restrict__ mean,
                             const acc_t* __restrict__ invstd, const scalar_t* __restrict__ out,
                             scalar_t* __restrict__ g_store, acc_t* __restrict__ part_g,
                             acc_t* __restrict__ part_gx) {
  extern __shared__ __align__(16) unsigned char shared_raw[];
  acc_t* shared = reinterpret_cast<acc_t*>(shared_raw);
  const int tx = threadIdx.x, ty = threadIdx.y, bx = blockDim.x, by = blockDim.y;
  const int64_t v = static_cast<int64_t>(blockIdx.y) * bx + tx;
  const bool active = v < channels / VEC;
  const int64_t c0 = v * VEC;
  const int64_t r0 = static_cast<int64_t>(blockIdx.x) * rows_per_block;
  const int64_t r1 = min64(rows, r0 + rows_per_block);

  acc_t sg[VEC], sgx[VEC];
#pragma unroll
  for (int j = 0; j < VEC; ++j) sg[j] = sgx[j] = acc_t(0);
  if (active) {
    acc_t mu[VEC], k[VEC], b[VEC];
#pragma unroll
    for (int j = 0; j < VEC; ++j) {
      mu[j] = mean[c0 + j];
      k[j] = bn_mul(weight[c0 + j], invstd[c0 + j]);  // as the forward's pass 2
      b[j] = bias[c0 + j];
    }
    for (int64_t r = r0 + ty; r < r1; r += kUnroll * by) {
      Pack<scalar_t, VEC> px[kUnroll], pg[kUnroll];
      Pack<scalar_t, kFromOutput ? VEC : 1> po[kFromOutput ? kUnroll : 1];
#pragma unroll
      for (int u = 0; u < kUnroll; ++u) {
        const int64_t row = r + int64_t(u) * by;
        if (row < r1) {
          px[u] = load_pack<scalar_t, VEC>(x + row * channels + c0);
          pg[u] = load_pack<scalar_t, VEC>(grad_out + row * go_ld + c0);
          if constexpr (kFromOutput) po[u] = load_pack<scalar_t, VEC>(out + row * channels + c0);
        }
      }
#pragma unroll
      for (int u = 0; u < kUnroll; ++u) {
        const int64_t row = r + int64_t(u) * by;
        if (row >= r1) break;
        Pack<scalar_t, kFromOutput ? VEC : 1> masked;
#pragma unroll
        for (int j = 0; j < VEC; ++j) {
          const acc_t centred = bn_sub(static_cast<acc_t>(px[u].v[j]), mu[j]);
          bool on;
          if constexpr (kFromOutput) {
            on = static_cast<acc_t>(po[u].v[j]) > acc_t(0);
          } else {
            on = bn_add(bn_mul(centred, k[j]), b[j]) > acc_t(0);
          }
          const acc_t g = on ? static_cast<acc_t>(pg[u].v[j]) : acc_t(0);
          if constexpr (kFromOutput) masked.v[j] = static_cast<scalar_t>(g);  // exact
          sg[j] += g;
          sgx[j] += g * centred;
        }
        if constexpr (kFromOutput)
          *reinterpret_cast<Pack<scalar_t, VEC>*>(g_store + row * channels + c0) = masked;
      }
    }
  }

  const int slots = bx * by;
  const int slot = ty * bx + tx;
  acc_t* s_g = shared;
  acc_t* s_gx = shared + slots * VEC;
#pragma unroll
  for (int j = 0; j < VEC; ++j) {
    s_g[j * slots + slot] = sg[j];
    s_gx[j * slots + slot] = sgx[j];
  }
  __syncthreads();
  for (int stride = tree_top(by) / 2; stride > 0; stride /= 2) {
    if (ty < stride && ty + stride < by) {
      const int other = slot + stride * bx;
#pragma unroll
      for (int j = 0; j < VEC; ++j) {
        sg[j] += s_g[j * slots + other];
        sgx[j] += s_gx[j * slots + other];
        s_g[j * slots + slot] = sg[j];
        s_gx[j * slots + slot] = sgx[j];
      }
    }
    __syncthreads();
  }
  if (ty == 0 && active) {
    const int64_t at = static_cast<int64_t>(blockIdx.x) * channels + c0;
#pragma unroll
    for (int j = 0; j < VEC; ++j) {
      part_g[at + j] = sg[j];
      part_gx[at + j] = sgx[j];
    }
  }
}

// Pass 5. coef [3, C]: scale, shift = scale * grad_bias / N, slope = scale * invstd *
// grad_weight / N, for grad_input = scale * g - shift - slope * (x - mean).
template <typename acc_t>
__global__ void __launch_bounds__(kFinalizeChannels* kFinalizeLanes)
    backward_finalize_kernel(const acc_t* __restrict__ part_g, const acc_t* __restrict__ part_gx,
                             int64_t blocks, int64_t rows, int64_t channels,
                             const acc_t* __restrict__ weight, const acc_t* __restrict__ invstd,
                             acc_t* __restrict__ grad_weight, acc_t* __restrict__ grad_bias,
                             acc_t* __restrict__ coef) {
  __shared__ double s_g[kFinalizeLanes][kFinalizeChannels];
  __shared__ double s_gx[kFinalizeLanes][kFinalizeChannels];
  const int tx = threadIdx.x, ty = threadIdx.y;
  const int64_t ch = static_cast<int64_t>(blockIdx.x) * kFinalizeChannels + tx;
  double sg = 0, sgx = 0;
  if (ch < channels) {
    for (int64_t b = ty; b < blocks; b += kFinalizeLanes) {
      sg += static_cast<double>(part_g[b * channels + ch]);
      sgx += static_cast<double>(part_gx[b * channels + ch]);
    }
  }
  s_g[ty][tx] = sg;
  s_gx[ty][tx] = sgx;
  __syncthreads();
  for (int stride = kFinalizeLanes / 2; stride > 0; stride /= 2) {
    if (ty < stride) {
      sg += s_g[ty + stride][tx];
      sgx += s_gx[ty + stride][tx];
      s_g[ty][tx] = sg;
      s_gx[ty][tx] = sgx;
    }
    __syncthreads();
  }
  if (ty == 0 && ch < channels) {
    const double inv = static_cast<double>(invstd[ch]);
    const acc_t k = bn_mul(weight[ch], invstd[ch]);
    const double gw = sgx * inv;  // sum of g * xhat
    const double n = static_cast<double>(rows);
    grad_bias[ch] = static_cast<acc_t>(sg);
    grad_weight[ch] = static_cast<acc_t>(gw);
    coef[ch] = k;
    coef[channels + ch] = static_cast<acc_t>(static_cast<double>(k) * sg / n);
    coef[2 * channels + ch] = static_cast<acc_t>(static_cast<double>(k) * inv * gw / n);
  }
}

// Pass 6. kMasked (batch_norm_add_relu): grad_out is pass 4's stored g, already masked.
template <typename scalar_t, typename acc_t, int VEC, int UNROLL, bool kMasked>
__global__ void __launch_bounds__(kThreads)
    backward_apply_kernel(const scalar_t* __restrict__ grad_out, int64_t go_ld,
                          const scalar_t* __restrict__ x, int64_t rows, int64_t channels,
                          const acc_t* __restrict__ mean, const acc_t* __restrict__ bias,
                          const acc_t* __restrict__ coef, scalar_t* __restrict__ grad_input) {
  const int64_t v = static_cast<int64_t>(blockIdx.y) * blockDim.x + threadIdx.x;
  if (v >= channels / VEC) return;
  const int64_t c0 = v * VEC;
  acc_t mu[VEC], b[VEC], k[VEC], shift[VEC], slope[VEC];
#pragma unroll
  for (int j = 0; j < VEC; ++j) {
    mu[j] = mean[c0 + j];
    b[j] = bias[c0 + j];
    k[j] = coef[c0 + j];
    shift[j] = coef[channels + c0 + j];
    slope[j] = coef[2 * channels + c0 + j];
  }
  const int64_t stride = static_cast<int64_t>(gridDim.x) * blockDim.y;
  for (int64_t r = first_row(); r < rows; r += UNROLL * stride) {
    Pack<scalar_t, VEC> px[UNROLL], pg[UNROLL];
#pragma unroll
    for (int u = 0; u < UNROLL; ++u) {
      const int64_t row = r + u * stride;
      if (row < rows) {
        px[u] = load_pack<scalar_t, VEC>(x + row * channels + c0);
        pg[u] = load_pack<scalar_t, VEC>(grad_out + row * go_ld + c0);
      }
    }
#pragma unroll
    for (int u = 0; u < UNROLL; ++u) {
      const int64_t row = r + u * stride;
      if (row >= rows) break;
      Pack<scalar_t, VEC> o;
#pragma unroll
      for (int j = 0; j < VEC; ++j) {
        const acc_t centred = bn_sub(static_cast<acc_t>(px[u].v[j]), mu[j]);
        acc_t g = static_cast<acc_t>(pg[u].v[j]);
        if constexpr (!kMasked) {
          if (!(bn_add(bn_mul(centred, k[j]), b[j]) > acc_t(0))) g = acc_t(0);
        }
        o.v[j] = static_cast<scalar_t>(k[j] * g - shift[j] - slope[j] * centred);
      }
      *reinterpret_cast<Pack<scalar_t, VEC>*>(grad_input + row * channels + c0) = o;
    }
  }
}

// One segment's pointers: x [n, c] contiguous; out (forward) or grad_out (backward) with
// rows `ld` apart (c for batch_norm_relu, the concatenation's width for a segment of
// batch_norm_relu_cat); the per-channel vectors [c] at the segment's offset. residual
// (forward) and out + grad_residual (backward): batch_norm_add_relu's [n, c] contiguous
// tensors (ld == c then), null for batch_norm_relu.
template <typename scalar_t, typename acc_t, int VEC>
void forward_launch(const at::Tensor& like, const scalar_t* x, int64_t n, int64_t c,
                    const acc_t* weight, const acc_t* bias, double eps, scalar_t* out, int64_t ld,
                    acc_t* mean, acc_t* invstd, const scalar_t* residual, cudaStream_t stream) {
  const ChannelLayout l = channel_layout(c, VEC);
  const dim3 block(l.bx, l.by);
  const int threads = l.bx * l.by;
  const size_t shared = sizeof(acc_t) * threads * (2 * VEC + 1);
  const auto stats = stats_partials_kernel<scalar_t, acc_t, VEC>;
  // With a residual the apply pass holds two tensors' rows: the backward apply's unroll.
  const bool add = residual != nullptr;
  const auto apply = add ? apply_kernel<scalar_t, acc_t, VEC, kBackwardApplyUnroll, true>
                         : apply_kernel<scalar_t, acc_t, VEC, kUnroll, false>;
  const RowBlocks rb = row_blocks(n, l, resident_blocks(stats, like, threads, shared));
  const dim3 apply_blocks = apply_grid(n, l, resident_blocks(apply, like, threads, 0),
                                       add ? kBackwardApplyUnroll : kUnroll);
  const at::TensorOptions acc = like.options().dtype(c10::CppTypeToScalarType<acc_t>::value);
  at::Tensor part = at::empty({2, rb.count, c}, acc);
  at::Tensor scale = at::empty({c}, acc);
  acc_t* part_p = part.data_ptr<acc_t>();
  stats<<<dim3(static_cast<unsigned>(rb.count), l.groups), block, shared, stream>>>(
      x, n, c, rb.rows_per_block, part_p, part_p + rb.count * c);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  stats_finalize_kernel<acc_t><<<dim3(static_cast<unsigned>(ceil_div(c, kFinalizeChannels))),
                                 dim3(kFinalizeChannels, kFinalizeLanes), 0, stream>>>(
      part_p, part_p + rb.count * c, rb.count, rb.rows_per_block, n, c, eps, weight, mean, invstd,
      scale.data_ptr<acc_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  apply<<<apply_blocks, block, 0, stream>>>(x, n, c, mean, scale.data_ptr<acc_t>(), bias, residual,
                                            out, ld);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename scalar_t, typename acc_t, int VEC>
void backward_launch(const at::Tensor& like, const scalar_t* go, int64_t ld, const scalar_t* x,
                     int64_t n, int64_t c, const acc_t* weight, const acc_t* bias,
                     const acc_t* mean, const acc_t* invstd, const scalar_t* out,
                     scalar_t* grad_residual, scalar_t* grad_input, acc_t* grad_weight,
                     acc_t* grad_bias, cudaStream_t stream) {
  const ChannelLayout l = channel_layout(c, VEC);
  const dim3 block(l.bx, l.by);
  const int threads = l.bx * l.by;
  const size_t shared = sizeof(acc_t) * threads * 2 * VEC;
  const bool add = out != nullptr;
  const auto partials = add ? backward_partials_kernel<scalar_t, acc_t, VEC, true>
                            : backward_partials_kernel<scalar_t, acc_t, VEC, false>;
  const auto apply = add ? backward_apply_kernel<scalar_t, acc_t, VEC, kBackwardApplyUnroll, true>
                         : backward_apply_kernel<scalar_t, acc_t, VEC, kBackwardApplyUnroll, false>;
  const RowBlocks rb = row_blocks(n, l, resident_blocks(partials, like, threads, shared));
  const dim3 apply_blocks = apply_grid(n, l, resident_blocks(apply, like, threads, 0),
                                       kBackwardApplyUnroll);
  const at::TensorOptions acc = like.options().dtype(c10::CppTypeToScalarType<acc_t>::value);
  at::Tensor part = at::empty({2, rb.count, c}, acc);
  at::Tensor coef = at::empty({3, c}, acc);
  acc_t* part_p = part.data_ptr<acc_t>();
  partials<<<dim3(static_cast<unsigned>(rb.count), l.groups), block, shared, stream>>>(
      go, ld, x, n, c, rb.rows_per_block, weight, bias, mean, invstd, out, grad_residual, part_p,
      part_p + rb.count * c);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  backward_finalize_kernel<acc_t><<<dim3(static_cast<unsigned>(ceil_div(c, kFinalizeChannels))),
                                    dim3(kFinalizeChannels, kFinalizeLanes), 0, stream>>>(
      part_p, part_p + rb.count * c, rb.count, n, c, weight, invstd, grad_weight, grad_bias,
      coef.data_ptr<acc_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  // batch_norm_add_relu's apply reads the masked g that the partials stored, rows c apart.
  apply<<<apply_blocks, block, 0, stream>>>(add ? grad_residual : go, add ? c : ld, x, n, c, mean,
                                            bias, coef.data_ptr<acc_t>(), grad_input);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// Whether a segment's rows allow the 16-byte vector: c and the row stride ld multiples of
// it, and every given tensor's segment start 16-byte aligned (a null `extra` passes).
template <typename scalar_t>
bool vectorised(int64_t c, int64_t ld, const void* a, const void* b, const void* extra = nullptr) {
  constexpr int kVec = 16 / static_cast<int>(sizeof(scalar_t));
  return ld % kVec == 0 && vector_width<scalar_t>(c, a, b) == kVec &&
         reinterpret_cast<uintptr_t>(extra) % 16 == 0;
}

template <typename scalar_t, typename acc_t>
void forward_segment(const at::Tensor& like, const scalar_t* x, int64_t n, int64_t c,
                     const acc_t* weight, const acc_t* bias, double eps, scalar_t* out, int64_t ld,
                     acc_t* mean, acc_t* invstd, cudaStream_t stream,
                     const scalar_t* residual = nullptr) {
  constexpr int kVec = 16 / sizeof(scalar_t);
  if (vectorised<scalar_t>(c, ld, x, out, residual))
    forward_launch<scalar_t, acc_t, kVec>(like, x, n, c, weight, bias, eps, out, ld, mean, invstd,
                                          residual, stream);
  else
    forward_launch<scalar_t, acc_t, 1>(like, x, n, c, weight, bias, eps, out, ld, mean, invstd,
                                       residual, stream);
}

template <typename scalar_t, typename acc_t>
void backward_segment(const at::Tensor& like, const scalar_t* go, int64_t ld, const scalar_t* x,
                      int64_t n, int64_t c, const acc_t* weight, const acc_t* bias,
                      const acc_t* mean, const acc_t* invstd, scalar_t* grad_input,
                      acc_t* grad_weight, acc_t* grad_bias, cudaStream_t stream,
                      const scalar_t* out = nullptr, scalar_t* grad_residual = nullptr) {
  constexpr int kVec = 16 / sizeof(scalar_t);
  // grad_input and grad_residual are fresh from the allocator (aligned); x, grad_out and
  // out decide.
  if (vectorised<scalar_t>(c, ld, x, go, out))
    backward_launch<scalar_t, acc_t, kVec>(like, go, ld, x, n, c, weight, bias, mean, invstd, out,
                                           grad_residual, grad_input, grad_weight, grad_bias,
                                           stream);
  else
    backward_launch<scalar_t, acc_t, 1>(like, go, ld, x, n, c, weight, bias, mean, invstd, out,
                                        grad_residual, grad_input, grad_weight, grad_bias, stream);
}

// batch_norm_relu's and batch_norm_add_relu's forward, their arguments checked; residual
// undefined for batch_norm_relu.
std::tuple<at::Tensor, at::Tensor, at::Tensor> forward_op(const at::Tensor& input,
                                                          const at::Tensor& residual,
                                                          const at::Tensor& weight,
                                                          const at::Tensor& bias, double eps) {
  c10::cuda::CUDAGuard guard(input.device());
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
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, x.scalar_type(), "batch_norm_relu_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        forward_segment<scalar_t, acc_t>(x, x.data_ptr<scalar_t>(), n, c, w.data_ptr<acc_t>(),
                                         b.data_ptr<acc_t>(), eps, out.data_ptr<scalar_t>(), c,
                                         mean.data_ptr<acc_t>(), invstd.data_ptr<acc_t>(), stream,
                                         r.defined() ? r.data_ptr<scalar_t>() : nullptr);
      });
  return {out, mean, invstd};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_relu_cuda(const at::Tensor& input,
                                                                    const at::Tensor& weight,
                                                                    const at::Tensor& bias,
                                                                    double eps) {
  check_batch_norm_relu_args(input, weight, bias, eps);
  return forward_op(input, at::Tensor(), weight, bias, eps);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_add_relu_cuda(const at::Tensor& input,
                                                                        const at::Tensor& residual,
                                                                        const at::Tensor& weight,
                                                                        const at::Tensor& bias,
                                                                        double eps) {
  check_batch_norm_add_relu_args(input, residual, weight, bias, eps);
  return forward_op(input, residual, weight, bias, eps);
}

// batch_norm_relu's and batch_norm_add_relu's backward, their arguments checked:
// (grad_input, grad_residual, grad_weight, grad_bias), out and grad_residual undefined for
// batch_norm_relu.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> backward_op(
    const at::Tensor& grad_out, const at::Tensor& out, const at::Tensor& input,
    const at::Tensor& weight, const at::Tensor& bias, const at::Tensor& mean,
    const at::Tensor& invstd) {
  c10::cuda::CUDAGuard guard(input.device());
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
  const at::Tensor w = weight.contiguous();
  const at::Tensor b = bias.contiguous();
  const at::Tensor mu = mean.contiguous();
  const at::Tensor inv = invstd.contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, x.scalar_type(), "batch_norm_relu_backward_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        backward_segment<scalar_t, acc_t>(
            x, go.data_ptr<scalar_t>(), c, x.data_ptr<scalar_t>(), n, c, w.data_ptr<acc_t>(),
            b.data_ptr<acc_t>(), mu.data_ptr<acc_t>(), inv.data_ptr<acc_t>(),
            grad_input.data_ptr<scalar_t>(), grad_weight.data_ptr<acc_t>(),
            grad_bias.data_ptr<acc_t>(), stream, o.defined() ? o.data_ptr<scalar_t>() : nullptr,
            grad_residual.defined() ? grad_residual.data_ptr<scalar_t>() : nullptr);
      });
  return {grad_input, grad_residual, grad_weight, grad_bias};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_relu_backward_cuda(
    const at::Tensor& grad_out, const at::Tensor& input, const at::Tensor& weight,
    const at::Tensor& bias, const at::Tensor& mean, const at::Tensor& invstd) {
  check_batch_norm_relu_backward_args(grad_out, input, weight, bias, mean, invstd);
  const auto grads = backward_op(grad_out, at::Tensor(), input, weight, bias, mean, invstd);
  return {std::get<0>(grads), std::get<2>(grads), std::get<3>(grads)};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> batch_norm_add_relu_backward_cuda(
    const at::Tensor& grad_out, const at::Tensor& out, const at::Tensor& input,
    const at::Tensor& weight, const at::Tensor& bias, const at::Tensor& mean,
    const at::Tensor& invstd) {
  check_batch_norm_add_relu_backward_args(grad_out, out, input, weight, bias, mean, invstd);
  return backward_op(grad_out, out, input, weight, bias, mean, invstd);
}

// batch_norm_relu_cat: each input is its own segment of the output's columns (and of
// weight, bias, mean, invstd), normalised as batch_norm_relu would it, and written into
// the concatenation in place (the apply pass's stores take the concatenation's row stride).
std::tuple<at::Tensor, at::Tensor, at::Tensor> batch_norm_relu_cat_cuda(at::TensorList inputs,
                                                                        const at::Tensor& weight,
                                                                        const at::Tensor& bias,
                                                                        double eps) {
  const int64_t total = check_batch_norm_relu_cat_args(inputs, weight, bias, eps);
  const at::Tensor& first = inputs[0];
  c10::cuda::CUDAGuard guard(first.device());
  const int64_t n = first.size(0);
  const at::TensorOptions acc = first.options().dtype(batch_norm_acc_type(first.scalar_type()));
  at::Tensor out = at::empty({n, total}, first.options());
  at::Tensor mean = at::empty({total}, acc);
  at::Tensor invstd = at::empty({total}, acc);
  const at::Tensor w = weight.contiguous();
  const at::Tensor b = bias.contiguous();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, first.scalar_type(), "batch_norm_relu_cat_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        int64_t offset = 0;
        for (const at::Tensor& input : inputs) {
          const int64_t c = input.size(1);
          if (c == 0) continue;
          const at::Tensor x = input.contiguous();
          forward_segment<scalar_t, acc_t>(
              x, x.data_ptr<scalar_t>(), n, c, w.data_ptr<acc_t>() + offset,
              b.data_ptr<acc_t>() + offset, eps, out.data_ptr<scalar_t>() + offset, total,
              mean.data_ptr<acc_t>() + offset, invstd.data_ptr<acc_t>() + offset, stream);
          offset += c;
        }
      });
  return {out, mean, invstd};
}

std::tuple<std::vector<at::Tensor>, at::Tensor, at::Tensor> batch_norm_relu_cat_backward_cuda(
    const at::Tensor& grad_out, at::TensorList inputs, const at::Tensor& weight,
    const at::Tensor& bias, const at::Tensor& mean, const at::Tensor& invstd) {
  const int64_t total = check_batch_norm_relu_cat_backward_args(grad_out, inputs, weight, bias,
                                                                mean, invstd);
  const at::Tensor& first = inputs[0];
  c10::cuda::CUDAGuard guard(first.device());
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
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(
      at::kHalf, at::kBFloat16, first.scalar_type(), "batch_norm_relu_cat_backward_cuda", [&] {
        using acc_t = at::opmath_type<scalar_t>;
        int64_t offset = 0;
        for (size_t i = 0; i < inputs.size(); ++i) {
          const int64_t c = inputs[i].size(1);
          if (c == 0) continue;
          const at::Tensor x = inputs[i].contiguous();
          backward_segment<scalar_t, acc_t>(
              x, go.data_ptr<scalar_t>() + offset, total, x.data_ptr<scalar_t>(), n, c,
              w.data_ptr<acc_t>() + offset, b.data_ptr<acc_t>() + offset,
              mu.data_ptr<acc_t>() + offset, inv.data_ptr<acc_t>() + offset,
              grad_inputs[i].data_ptr<scalar_t>(), grad_weight.data_ptr<acc_t>() + offset,
              grad_bias.data_ptr<acc_t>() + offset, stream);
          offset += c;
        }
      });
  return {grad_inputs, grad_weight, grad_bias};
}

}  // namespace
}  // namespace pillar_ext

TORCH_LIBRARY_IMPL(pillar_ext, CUDA, m) {
  m.impl("batch_norm_relu", &pillar_ext::batch_norm_relu_cuda);
  m.impl("batch_norm_relu_backward", &pillar_ext::batch_norm_relu_backward_cuda);
  m.impl("batch_norm_relu_cat", &pillar_ext::batch_norm_relu_cat_cuda);
  m.impl("batch_norm_relu_cat_backward", &pillar_ext::batch_norm_relu_cat_backward_cuda);
  m.impl("batch_norm_add_relu", &pillar_ext::batch_norm_add_relu_cuda);
  m.impl("batch_norm_add_relu_backward", &pillar_ext::batch_norm_add_relu_backward_cuda);
}
