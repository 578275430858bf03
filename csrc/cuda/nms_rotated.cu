// nms_rotated on CUDA: greedy rotated NMS with the whole greedy pass on the device.
//
//   1. Sort the scores on the device (stable, descending: equal scores lower index first)
//      and gather boxes and labels in that order.
//   2. Mask kernel: for sorted boxes i < j, bit j of mask[i] says that box i would suppress
//      box j (same label, IoU > threshold), in words of 64 boxes; only the upper triangle
//      of 64 x 64 tiles is computed.
//   3. Resolve kernel, one thread block: walks the 64-box column blocks in order; for each,
//      the 'removed' word is final, so one thread resolves the block's own 64 boxes
//      serially in a register from the diagonal words, and then all threads OR the rows of
//      the boxes it kept into the shared 'removed' bitset of the later blocks (one word per
//      thread). It writes the kept indices and their count.
//   4. Only the count is copied to the host, to size the result; nms_rotated_padded skips
//      that copy and returns the whole [N] buffer, -1 after the kept indices.
// nms_rotated_padded treats rows with a negative score as padding: they sort last, so the
// live rows are a prefix of the sorted order whose length (counted on the device) both
// kernels read; the mask kernel skips every tile beyond it and the greedy pass stops there.
// The IoU is the shared geometry of box_geometry.h, compared as `double(iou) > threshold`,
// exactly as on the CPU, so both devices keep the same boxes.
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>

#include "../box_geometry.h"
#include "../geometry_args.h"

namespace pillar_ext {
namespace {

constexpr int kBlockBoxes = 64;  // boxes per mask word
// Threads of the single-block resolve kernel: enough to OR a block's kept rows into all
// later blocks in one or two rounds at N = 4,096 (64 blocks).
constexpr int kResolveThreads = 512;
// The resolve kernel keeps one 'removed' word per column block in shared memory; with the
// 48 KiB every GPU offers without opting in, that bounds N. (The mask itself needs
// N^2 / 8 bytes, 18 GiB at that bound: reduce detections with a score threshold or top-k.)
constexpr int64_t kMaxColumnBlocks = 5632;

template <typename T>
__global__ void nms_mask_kernel(const T* __restrict__ boxes, const int64_t* __restrict__ labels,
                                int64_t n, int64_t col_blocks, geometry::IouType type,
                                double iou_threshold, const int64_t* __restrict__ live,
                                uint64_t* __restrict__ mask) {
  const int64_t row_block = blockIdx.y, col_block = blockIdx.x;
  if (col_block < row_block) return;  // lower triangle: never read
  const int64_t row_start = row_block * kBlockBoxes, col_start = col_block * kBlockBoxes;
  const int rows = static_cast<int>(min(static_cast<int64_t>(kBlockBoxes), n - row_start));
  const int cols = static_cast<int>(min(static_cast<int64_t>(kBlockBoxes), n - col_start));

  __shared__ geometry::Box<T> col_boxes[kBlockBoxes];
  __shared__ int64_t col_labels[kBlockBoxes];
  const int t = threadIdx.x;
  if (t < cols) {
    col_boxes[t] = geometry::load_box(boxes + 7 * (col_start + t));
    col_labels[t] = labels ? labels[col_start + t] : 0;
  }
  __syncthreads();
  if (t >= rows) return;

  const int64_t i = row_start + t;
  if (live != nullptr && (row_start >= *live || col_start >= *live)) {
    // A tile of padding rows or columns: what it would say matters to no live box. Written
    // as zeros all the same, so that the greedy pass never reads unset memory.
    mask[i * col_blocks + col_block] = 0;
    return;
  }
  const geometry::Box<T> box = geometry::load_box(boxes + 7 * i);
  const int64_t label = labels ? labels[i] : 0;
  uint64_t bits = 0;
  for (int j = (row_block == col_block) ? t + 1 : 0; j < cols; ++j) {
    if (col_labels[j] != label) continue;
    const T iou = geometry::box_iou(box, col_boxes[j], type);
    if (static_cast<double>(iou) > iou_threshold) bits |= 1ull << j;
  }
  mask[i * col_blocks + col_block] = bits;
}

__global__ void nms_resolve_kernel(const uint64_t* __restrict__ mask, int64_t n, int64_t col_blocks,
                                   const int64_t* __restrict__ live,
                                   const int64_t* __restrict__ order, int64_t max_output,
                                   int64_t* __restrict__ keep, int64_t* __restrict__ count) {
  // removed[c], bit r: box 64 c + r (sorted order) is suppressed. unsigned long long for
  // atomicOr.
  extern __shared__ unsigned long long removed[];
  __shared__ uint64_t diagonal[kBlockBoxes];
  __shared__ int64_t block_order[kBlockBoxes];
  __shared__ int kept_rows[kBlockBoxes];
  __shared__ int kept_here;
  __shared__ int64_t kept;
  const int t = threadIdx.x;
  for (int64_t c = t; c < col_blocks; c += blockDim.x) removed[c] = 0;
  if (t == 0) kept = 0;
  __syncthreads();
  // Padded: the greedy pass ends at the first padding row (the same value for every thread).
  const int64_t end = live != nullptr ? min(*live, n) : n;

  for (int64_t b = 0; b < col_blocks; ++b) {
    const int64_t start = b * kBlockBoxes;
    if (start >= end) break;
    const int rows = static_cast<int>(min(static_cast<int64_t>(kBlockBoxes), end - start));
    if (t < rows) {
      diagonal[t] = mask[(start + t) * col_blocks + b];
      block_order[t] = order[start + t];
    }
    __syncthreads();
    if (t == 0) {
      // removed[b] is final: every earlier block has been ORed in. Resolve this block's
      // boxes in score order, in a register.
      uint64_t gone = removed[b];
      int64_t k = kept;
      int here = 0;
      for (int r = 0; r < rows; ++r) {
        if ((gone >> r) & 1ull) continue;
        if (max_output >= 0 && k >= max_output) break;
        kept_rows[here++] = r;
        keep[k++] = block_order[r];
        gone |= diagonal[r];
      }
      kept_here = here;
      kept = k;
    }
    __syncthreads();
    if (max_output >= 0 && kept >= max_output) break;  // the same for every thread
    // OR the kept boxes' rows into the later blocks: one (kept box, later block) word per
    // thread, so that the loads are issued together (and coalesced along a row).
    const int later = static_cast<int>(col_blocks - b - 1);
    const int words = kept_here * later;
    for (int w = t; w < words; w += blockDim.x) {
      const int r = kept_rows[w / later];
      const int64_t c = b + 1 + w % later;
      atomicOr(&removed[c], static_cast<unsigned long long>(mask[(start + r) * col_blocks + c]));
    }
    __syncthreads();
  }
  if (t == 0) *count = kept;
}

// The greedy pass. padded = false: the kept indices (one read-back of their count sizes the
// result); padded = true: all [N] slots, -1 after the kept indices, with no host read.
at::Tensor nms_rotated_impl(const at::Tensor& boxes, const at::Tensor& scores,
                            const c10::optional<at::Tensor>& labels, double iou_threshold,
                            c10::string_view iou_type, int64_t max_output, bool padded) {
  check_nms_args(boxes, scores, labels, iou_threshold, max_output, c10::DeviceType::CUDA);
  const geometry::IouType type = parse_iou_type(std::string(iou_type));
  const c10::cuda::CUDAGuard guard(boxes.device());
  const int64_t n = boxes.size(0);
  const at::TensorOptions index_options = boxes.options().dtype(at::kLong);
  if (n == 0 || max_output == 0) {
    return padded ? at::full({n}, -1, index_options) : at::empty({0}, index_options);
  }
  const int64_t col_blocks = (n + kBlockBoxes - 1) / kBlockBoxes;
  TORCH_CHECK(col_blocks <= kMaxColumnBlocks, "nms_rotated on CUDA takes at most ",
              kMaxColumnBlocks * kBlockBoxes, " boxes, got ", n,
              " (reduce them with a score threshold or top-k first)");

  const at::Tensor order = std::get<1>(
      scores.sort(/*stable=*/true, /*dim=*/0, /*descending=*/true));
  // Padded: the number of live rows (score not negative; NaN sorts first, so it is live),
  // counted on the device.
  at::Tensor live;
  if (padded) live = scores.lt(0).logical_not().sum().to(at::kLong);
  const int64_t* live_ptr = padded ? live.data_ptr<int64_t>() : nullptr;
  const at::Tensor sorted_boxes = boxes.index_select(0, order).contiguous();
  at::Tensor sorted_labels;
  if (labels.has_value()) sorted_labels = labels->index_select(0, order).contiguous();
  const int64_t* labels_ptr = labels.has_value() ? sorted_labels.data_ptr<int64_t>() : nullptr;

  at::Tensor mask = at::empty({n, col_blocks}, index_options);
  // Padded: the slots after the kept indices stay -1 (the resolve kernel writes only those).
  at::Tensor keep = padded ? at::full({n}, -1, index_options) : at::empty({n}, index_options);
  at::Tensor count = at::empty({1}, index_options);
  uint64_t* mask_ptr = reinterpret_cast<uint64_t*>(mask.data_ptr<int64_t>());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();

  const dim3 grid(static_cast<unsigned>(col_blocks), static_cast<unsigned>(col_blocks));
  AT_DISPATCH_FLOATING_TYPES(boxes.scalar_type(), "nms_rotated_cuda", [&] {
    nms_mask_kernel<scalar_t><<<grid, kBlockBoxes, 0, stream>>>(sorted_boxes.data_ptr<scalar_t>(),
                                                                labels_ptr, n, col_blocks, type,
                                                                iou_threshold, live_ptr, mask_ptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  nms_resolve_kernel<<<1, kResolveThreads, col_blocks * sizeof(unsigned long long), stream>>>(
      mask_ptr, n, col_blocks, live_ptr, order.data_ptr<int64_t>(), max_output,
      keep.data_ptr<int64_t>(), count.data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  if (padded) return keep;
  // The one host synchronisation: the number of kept boxes sizes the result.
  const int64_t kept = count.item<int64_t>();
  return keep.narrow(0, 0, kept);
}

at::Tensor nms_rotated_cuda(const at::Tensor& boxes, const at::Tensor& scores,
                            const c10::optional<at::Tensor>& labels, double iou_threshold,
                            c10::string_view iou_type, int64_t max_output) {
  return nms_rotated_impl(boxes, scores, labels, iou_threshold, iou_type, max_output, false);
}

at::Tensor nms_rotated_padded_cuda(const at::Tensor& boxes, const at::Tensor& scores,
                                   const c10::optional<at::Tensor>& labels, double iou_threshold,
                                   c10::string_view iou_type, int64_t max_output) {
  return nms_rotated_impl(boxes, scores, labels, iou_threshold, iou_type, max_output, true);
}

}  // namespace

TORCH_LIBRARY_IMPL(pillar_ext, CUDA, m) {
  m.impl("nms_rotated", &nms_rotated_cuda);
  m.impl("nms_rotated_padded", &nms_rotated_padded_cuda);
}

}  // namespace pillar_ext
