// nms_rotated on the CPU: greedy rotated NMS with lazily computed IoU.
//
// Boxes are visited by decreasing score (stable: equal scores lower index first). Each kept
// box suppresses, in parallel, the later boxes that are still alive and overlap it by more
// than the threshold; the IoU of a pair is computed only when both are alive, and the pass
// stops at max_output kept boxes. The IoU is the shared geometry of box_geometry.h and the
// comparison is `double(iou) > iou_threshold`, as on CUDA, so both devices keep the same boxes.
// nms_rotated_padded treats rows with a negative score as padding: they sort last and the
// pass stops before them.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <vector>

#include "../box_geometry.h"
#include "../geometry_args.h"

namespace pillar_ext {
namespace {

// Later boxes tested against one kept box per task. Most pairs are rejected by the bounding
// circle test in a few nanoseconds, so a task needs a few thousand to be worth a thread.
constexpr int64_t kBoxesPerTask = 4096;

template <typename T>
std::vector<int64_t> greedy_nms(const T* sorted_boxes, const int64_t* sorted_labels, int64_t n,
                                geometry::IouType type, double iou_threshold, int64_t max_output) {
  std::vector<geometry::Box<T>> boxes(n);
  std::vector<geometry::BoxReach<T>> reach(n);
  for (int64_t i = 0; i < n; ++i) {
    boxes[i] = geometry::load_box(sorted_boxes + 7 * i);
    reach[i] = geometry::make_box_reach(boxes[i]);
  }
  // Far-apart pairs have IoU 0, which suppresses only under a negative threshold; skipping
  // them with the geometry's own first test changes no result.
  const bool skip_far = iou_threshold >= 0;
  std::vector<uint8_t> removed(n, 0);
  std::vector<int64_t> kept;  // positions in the sorted order
  for (int64_t i = 0; i < n; ++i) {
    if (removed[i]) continue;
    kept.push_back(i);
    if (max_output >= 0 && static_cast<int64_t>(kept.size()) >= max_output) break;
    const geometry::Box<T> box = boxes[i];
    const geometry::BoxReach<T> box_reach = reach[i];
    const int64_t label = sorted_labels ? sorted_labels[i] : 0;
    at::parallel_for(i + 1, n, kBoxesPerTask, [&](int64_t begin, int64_t end) {
      for (int64_t j = begin; j < end; ++j) {
        if (removed[j] || (sorted_labels && sorted_labels[j] != label)) continue;
        if (skip_far && geometry::circles_apart(box_reach, reach[j])) continue;
        const T iou = geometry::box_iou(box, boxes[j], type);
        if (static_cast<double>(iou) > iou_threshold) removed[j] = 1;
      }
    });
  }
  return kept;
}

// The kept indices; padded: of the live rows only (see the top of the file).
at::Tensor nms_rotated_impl(const at::Tensor& boxes, const at::Tensor& scores,
                            const c10::optional<at::Tensor>& labels, double iou_threshold,
                            c10::string_view iou_type, int64_t max_output, bool padded) {
  check_nms_args(boxes, scores, labels, iou_threshold, max_output, c10::DeviceType::CPU);
  const geometry::IouType type = parse_iou_type(std::string(iou_type));
  const int64_t n = boxes.size(0);
  const at::TensorOptions index_options = boxes.options().dtype(at::kLong);
  if (n == 0 || max_output == 0) return at::empty({0}, index_options);

  const at::Tensor order = std::get<1>(
      scores.sort(/*stable=*/true, /*dim=*/0, /*descending=*/true));
  const at::Tensor sorted_boxes = boxes.index_select(0, order).contiguous();
  at::Tensor sorted_labels;
  if (labels.has_value()) sorted_labels = labels->index_select(0, order).contiguous();
  // Live rows (score not negative; NaN sorts first, so it is live) come first in the order.
  const int64_t live = padded ? scores.lt(0).logical_not().sum().item<int64_t>() : n;

  std::vector<int64_t> kept;
  AT_DISPATCH_FLOATING_TYPES(boxes.scalar_type(), "nms_rotated_cpu", [&] {
    kept = greedy_nms<scalar_t>(sorted_boxes.data_ptr<scalar_t>(),
                                labels.has_value() ? sorted_labels.data_ptr<int64_t>() : nullptr,
                                live, type, iou_threshold, max_output);
  });
  const int64_t count = static_cast<int64_t>(kept.size());
  at::Tensor positions = at::empty({count}, index_options);
  std::copy(kept.begin(), kept.end(), positions.data_ptr<int64_t>());
  return order.index_select(0, positions);
}

at::Tensor nms_rotated_cpu(const at::Tensor& boxes, const at::Tensor& scores,
                           const c10::optional<at::Tensor>& labels, double iou_threshold,
                           c10::string_view iou_type, int64_t max_output) {
  return nms_rotated_impl(boxes, scores, labels, iou_threshold, iou_type, max_output, false);
}

// The kept indices of the live rows in an [N] buffer, -1 after them (the CUDA kernel's shape).
at::Tensor nms_rotated_padded_cpu(const at::Tensor& boxes, const at::Tensor& scores,
                                  const c10::optional<at::Tensor>& labels, double iou_threshold,
                                  c10::string_view iou_type, int64_t max_output) {
  const at::Tensor keep = nms_rotated_impl(boxes, scores, labels, iou_threshold, iou_type,
                                           max_output, true);
  at::Tensor padded = at::full({boxes.size(0)}, -1, keep.options());
  padded.narrow(0, 0, keep.size(0)).copy_(keep);
  return padded;
}

}  // namespace

TORCH_LIBRARY_IMPL(pillar_ext, CPU, m) {
  m.impl("nms_rotated", &nms_rotated_cpu);
  m.impl("nms_rotated_padded", &nms_rotated_padded_cpu);
}

}  // namespace pillar_ext
