"""KITTI 3D-object AP_R40 (3D, BEV and 2D image boxes) as the official devkit computes it.

This follows ``cpp/evaluate_object.cpp`` of the KITTI object development kit, with AP over
the 40 recall positions 1/40, ..., 1 (AP_R40, KITTI's metric since 2019; AP_R11 is returned
too). Per class (Car, Pedestrian, Cyclist) and difficulty (easy, moderate, hard):

- Ground truth of the class counts (a false negative when missed) unless it is too occluded,
  too truncated or too small for the difficulty (occlusion <= 0 / 1 / 2, truncation
  <= 0.15 / 0.3 / 0.5, 2D box height > 40 / 25 / 25 px); then, like the neighbouring class
  (Van for Car, Person_sitting for Pedestrian), it is "ignored": a detection matched to it
  is neither a true nor a false positive. Other classes play no part. Names compare
  case-insensitively.
- Detections of the class count; detections whose 2D box is shorter than the difficulty's
  minimum height (the height truncated to whole pixels, as the devkit does) are ignored
  whatever their class: they may be matched to ground truth but never count.
- Matching is greedy over ground truth in label order: for choosing score thresholds, each
  takes the highest-scored unassigned detection with overlap > the class minimum (0.7 / 0.5
  / 0.5); for precision at a threshold, the unassigned detection with the largest overlap,
  preferring counted over ignored detections.
- Score thresholds are the true positives' scores subsampled to recall steps of 1/40;
  precision at each is made monotone (the maximum to its right), and AP_R40 averages
  positions 1..40 (AP_R11: positions 0, 4, ..., 40).

DontCare: as in the official devkit, an unmatched detection is not a false positive when more
than the class minimum overlap of it lies inside a DontCare region, measured with the
metric's own overlap: 2D box area for "2d", rotated footprint area for "bev", volume for
"3d" (intersection over the detection's size). OpenPCDet's port (``kitti_object_eval_python``)
applies DontCare regions to the 2D metric only. With KITTI's own label files both agree,
because DontCare labels carry no 3D extent (dimensions -1, location -1000) and so swallow
nothing in BEV or 3D; they differ when DontCare rows come with real 3D boxes (ours then
applies them, like the devkit).

Boxes: 3D boxes are in pillar-od's convention ``(x, y, z, l, w, h, heading)`` (geometric
centre, heading about the up axis), compared with :func:`pillar_ext.box_iou_bev` /
:func:`pillar_ext.box_iou_3d`. A KITTI camera-frame label converts exactly (same IoU as the
devkit's camera-frame boxes) with :func:`camera_box_to_eval_box`; boxes already converted to
the LiDAR frame give the same overlaps up to the calibration's small tilt. 2D boxes are image
pixels ``(x1, y1, x2, y2)``; detections need them too (difficulty filter, 2D metric).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .pairs import iter_candidate_pairs, overlapping_pairs

CLASSES = ("Car", "Pedestrian", "Cyclist")
NEIGHBOUR_CLASSES = {"car": "van", "pedestrian": "person_sitting"}
MIN_OVERLAP = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT = (40, 25, 25)  # pixels
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
METRICS = ("3d", "bev", "2d")
N_SAMPLE_PTS = 41
DONT_CARE = "dontcare"


def _array(owner: str, name: str, value, shape_tail: tuple, dtype) -> np.ndarray:
    try:
        array = np.asarray(value.detach().cpu().numpy() if hasattr(value, "detach") else value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{owner}.{name} could not be read as {np.dtype(dtype).name} numbers: {exc}") from exc
    if array.size == 0:
        array = array.reshape((0, *shape_tail))
    if array.ndim != 1 + len(shape_tail) or array.shape[1:] != shape_tail:
        expected = "[K" + "".join(f", {n}" for n in shape_tail) + "]"
        raise ValueError(f"{owner}.{name} must have shape {expected}, got {array.shape}")
    return array


def _check_rows(owner: str, **arrays) -> int:
    lengths = {name: a.shape[0] for name, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"{owner}: every field needs one row per object, got lengths {lengths}")
    return next(iter(lengths.values()))


def _check_finite(owner: str, name: str, array: np.ndarray, rows: np.ndarray | None = None) -> None:
    bad = ~np.isfinite(array.reshape(array.shape[0], int(np.prod(array.shape[1:])))).all(axis=1)
    if rows is not None:
        bad &= rows
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{owner}.{name} has a NaN or infinite value in row {row}: {array[row].tolist()}")


def _read_fields(record, shapes: Mapping[str, tuple[int, ...]]) -> str:
    """Converts ``record.names`` to an object array of strings and each field named in
    ``shapes`` to float64 ``[K, *shape]`` (``_array``), in place, and checks that they all have
    one row per object; returns the class name that errors are prefixed with."""
    owner = type(record).__name__
    record.names = np.asarray([str(n) for n in record.names], dtype=object)
    for name, shape_tail in shapes.items():
        setattr(record, name, _array(owner, name, getattr(record, name), shape_tail, np.float64))
    _check_rows(owner, names=record.names, **{name: getattr(record, name) for name in shapes})
    return owner


@dataclass
class KittiLabels:
    """One frame's ground truth (every ``label_2`` row, DontCare included).

    Attributes:
        names: ``[N]`` class names as in the label files ("Car", "Van", "DontCare", ...).
        truncation: ``[N]`` float in [0, 1].
        occlusion: ``[N]`` int 0 (visible), 1 (partly), 2 (largely occluded), 3 (unknown).
        bbox: ``[N, 4]`` float 2D box ``(x1, y1, x2, y2)`` in image pixels.
        boxes: ``[N, 7]`` float 3D boxes ``(x, y, z, l, w, h, heading)``; DontCare rows may
            hold anything (non-finite or non-positive sizes mean no 3D extent).
    """

    names: Sequence[str] | np.ndarray  # stored as an object array
    truncation: np.ndarray
    occlusion: np.ndarray
    bbox: np.ndarray
    boxes: np.ndarray

    def __post_init__(self):
        owner = _read_fields(self, {"truncation": (), "occlusion": (), "bbox": (4,), "boxes": (7,)})
        self.occlusion = self.occlusion.astype(np.int64)
        cared = np.array([n.lower() != DONT_CARE for n in self.names], dtype=bool)
        _check_finite(owner, "bbox", self.bbox)
        _check_finite(owner, "boxes", self.boxes, rows=cared)
        _check_finite(owner, "truncation", self.truncation)


@dataclass
class KittiDetections:
    """One frame's detections.

    Attributes:
        names: ``[M]`` class names ("Car", "Pedestrian", "Cyclist", or any other).
        bbox: ``[M, 4]`` 2D boxes ``(x1, y1, x2, y2)`` in image pixels (project the 3D box).
        boxes: ``[M, 7]`` 3D boxes ``(x, y, z, l, w, h, heading)``.
        scores: ``[M]`` confidences (any finite values; higher is more confident).
    """

    names: Sequence[str] | np.ndarray  # stored as an object array
    bbox: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray

    def __post_init__(self):
        owner = _read_fields(self, {"bbox": (4,), "boxes": (7,), "scores": ()})
        for name in ("bbox", "boxes", "scores"):
            _check_finite(owner, name, getattr(self, name))


def camera_box_to_eval_box(location, dimensions, rotation_y) -> np.ndarray:
    """KITTI camera-frame labels as boxes whose pillar-od IoU equals the devkit's.

    Args:
        location: ``[K, 3]`` bottom centres ``(x, y, z)`` in the rectified camera frame
            (y down), metres.
        dimensions: ``[K, 3]`` ``(h, w, l)`` as in the label files.
        rotation_y: ``[K]`` rotation about the camera y axis, radians.

    Returns:
        ``[K, 7]`` float64 ``(x, -z, -y + h / 2, l, w, h, rotation_y)``: the same box in a
        mirrored, z-up frame (an isometry, so every overlap is unchanged), whose footprint
        is exactly the devkit's ``toPolygon`` rectangle.
    """
    loc = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    dim = np.asarray(dimensions, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    if not (loc.shape[0] == dim.shape[0] == ry.shape[0]):
        raise ValueError(
            f"location, dimensions and rotation_y need one row each, got {loc.shape[0]}, {dim.shape[0]}, {ry.shape[0]}"
        )
    h, w, l = dim[:, 0], dim[:, 1], dim[:, 2]
    return np.column_stack([loc[:, 0], -loc[:, 2], -loc[:, 1] + h / 2, l, w, h, ry])


@dataclass
class KittiResult:
    """Result of :func:`evaluate_kitti`; values in [0, 1].

    Attributes:
        ap_r40: ``{metric: {class: {difficulty: AP}}}``.
        ap_r11: the same with the 11-point average.
        precision: ``{metric: {class: {difficulty: [41] precision at recall i / 40}}}``
            (monotone; zero past the highest recall reached).
        recall: the recall actually reached at each of those positions, same layout.
    """

    ap_r40: dict[str, dict[str, dict[str, float]]]
    ap_r11: dict[str, dict[str, dict[str, float]]]
    precision: dict[str, dict[str, dict[str, np.ndarray]]] = field(repr=False)
    recall: dict[str, dict[str, dict[str, np.ndarray]]] = field(repr=False)

    def to_dict(self) -> dict[str, float]:
        """Flat ``{"Car_3d/moderate_R40": AP, "Car_3d/moderate_R11": AP, ...}`` (OpenPCDet's
        key style)."""
        flat = {}
        for metric, per_class in self.ap_r40.items():
            for cls, per_difficulty in per_class.items():
                for difficulty, value in per_difficulty.items():
                    flat[f"{cls}_{metric}/{difficulty}_R40"] = value
                    flat[f"{cls}_{metric}/{difficulty}_R11"] = self.ap_r11[metric][cls][difficulty]
        return flat


def format_kitti_table(result: KittiResult) -> str:
    """AP_R40 in percent, one row per class and metric, columns easy / moderate / hard."""
    lines = [f"{'AP_R40 (%)':<20}" + "".join(f"{d:>10}" for d in DIFFICULTIES)]
    for metric, per_class in result.ap_r40.items():
        for cls, per_difficulty in per_class.items():
            label = f"{cls} {metric.upper()}"
            lines.append(f"{label:<20}" + "".join(f"{100 * per_difficulty[d]:>10.2f}" for d in DIFFICULTIES))
    return "\n".join(lines) + "\n"


@dataclass
class _Flat:
    """All frames' objects concatenated, with the frame index of each row."""

    frame: np.ndarray
    names: np.ndarray  # lower case
    bbox: np.ndarray
    boxes: np.ndarray
    truncation: np.ndarray | None = None
    occlusion: np.ndarray | None = None
    scores: np.ndarray | None = None


def _flatten(frames, is_gt: bool) -> _Flat:
    counts = [len(f.names) for f in frames]

    def cat(attr, tail):
        return np.concatenate([getattr(f, attr) for f in frames]) if frames else np.zeros((0, *tail))

    flat = _Flat(
        frame=np.repeat(np.arange(len(frames)), counts),
        names=np.asarray([n.lower() for f in frames for n in f.names], dtype=object),
        bbox=cat("bbox", (4,)).reshape(-1, 4),
        boxes=cat("boxes", (7,)).reshape(-1, 7),
    )
    if is_gt:
        flat.truncation, flat.occlusion = cat("truncation", ()), cat("occlusion", ()).astype(np.int64)
    else:
        flat.scores = cat("scores", ())
    return flat


def _image_overlap(det_bbox, gt_bbox, ia, ib, measure: str) -> np.ndarray:
    a, b = det_bbox[ia], gt_bbox[ib]
    w = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    h = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    inter = np.where((w > 0) & (h > 0), w * h, 0.0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        value = inter / (area_a + area_b - inter) if measure == "iou" else inter / area_a
    return np.where(inter > 0, np.nan_to_num(value, nan=0.0, posinf=0.0), 0.0)


def _overlaps(det: _Flat, gt: _Flat, gt_rows: np.ndarray, metric: str, measure: str, floor: float):
    """Pairs (detection, ground-truth row among ``gt_rows``) in the same frame with overlap
    that may exceed ``floor``; returns (det index, gt index, overlap)."""
    gt_index = np.flatnonzero(gt_rows)
    if metric == "2d":
        ia_all, ib_all = [], []
        for ia, ib in iter_candidate_pairs(
            det.frame, det.bbox[:, 0], det.bbox[:, 2], gt.frame[gt_index], gt.bbox[gt_index, 0], gt.bbox[gt_index, 2]
        ):
            ia_all.append(ia)
            ib_all.append(ib)
        if not ia_all:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        ia, ib = np.concatenate(ia_all), np.concatenate(ib_all)
        value = _image_overlap(det.bbox, gt.bbox[gt_index], ia, ib, measure)
        keep = value > floor
        return ia[keep], gt_index[ib[keep]], value[keep]
    ia, ib, value = overlapping_pairs(
        det.boxes, det.frame, gt.boxes[gt_index], gt.frame[gt_index], metric, floor, measure=measure
    )
    return ia, gt_index[ib], value


def _thresholds(scores: np.ndarray, n_gt: int) -> np.ndarray:
    """The devkit's ``getThresholds``: true-positive scores subsampled at recall steps."""
    v = np.sort(scores)[::-1]
    chosen = []
    current = 0.0
    for i in range(v.size):
        left = (i + 1) / n_gt
        right = (i + 2) / n_gt if i < v.size - 1 else left
        if (right - current) < (current - left) and i < v.size - 1:
            continue
        chosen.append(v[i])
        current += 1.0 / (N_SAMPLE_PTS - 1.0)
    return np.asarray(chosen, dtype=np.float64)


@dataclass
class _Problem:
    """One (class, difficulty, metric) evaluation, reduced to what the greedy loop needs."""

    gt_ignored: np.ndarray  # [G] 0 counted, 1 ignored, -1 not involved
    det_ignored: np.ndarray  # [D] 0 counted, 1 ignored, -1 not involved
    swallowed: np.ndarray  # [D] inside a DontCare region
    edge_det: np.ndarray
    edge_gt: np.ndarray
    edge_overlap: np.ndarray


def _padded(problem: _Problem, det: _Flat, gt: _Flat):
    """Dense per-frame arrays over the frames, ground truth and detections that have edges.

    Ground-truth slots and detection columns keep label / file order, which the greedy
    matching depends on (rows of the flattened inputs are in frame, then file order).
    """
    frames = np.unique(det.frame[problem.edge_det])
    frame_slot = np.full(int(max(det.frame.max(), gt.frame.max())) + 1, -1)
    frame_slot[frames] = np.arange(frames.size)

    def slots(index: np.ndarray, frame_of: np.ndarray):
        """Rows taking part, their frame slot and their position within the frame."""
        rows = np.unique(index)  # ascending row = (frame, file order)
        slot = frame_slot[frame_of[rows]]
        local = np.arange(rows.size) - np.searchsorted(slot, slot, side="left")
        return rows, slot, local, int(local.max()) + 1

    g_rows, g_slot, g_local, n_g = slots(problem.edge_gt, gt.frame)
    d_rows, d_slot, d_local, n_d = slots(problem.edge_det, det.frame)
    e_frame = frame_slot[det.frame[problem.edge_det]]
    e_g = g_local[np.searchsorted(g_rows, problem.edge_gt)]
    e_d = d_local[np.searchsorted(d_rows, problem.edge_det)]
    overlap = np.full((frames.size, n_g, n_d), -np.inf)
    overlap[e_frame, e_g, e_d] = problem.edge_overlap
    gt_ig = np.full((frames.size, n_g), -1)
    gt_ig[g_slot, g_local] = problem.gt_ignored[g_rows]
    det_ig = np.full((frames.size, n_d), -1)
    det_ig[d_slot, d_local] = problem.det_ignored[d_rows]
    score = np.full((frames.size, n_d), -np.inf)
    assert det.scores is not None  # a detections _Flat
    score[d_slot, d_local] = det.scores[d_rows]
    swallowed = np.zeros((frames.size, n_d), dtype=bool)
    swallowed[d_slot, d_local] = problem.swallowed[d_rows]
    in_loop = np.zeros(det.frame.shape[0], dtype=bool)
    in_loop[d_rows] = True
    return overlap, gt_ig, det_ig, score, swallowed, in_loop


def _solve(problem: _Problem, det: _Flat, gt: _Flat) -> tuple[np.ndarray, np.ndarray]:
    """Precision and recall at the 41 sample positions for one class, difficulty, metric."""
    n_gt = int((problem.gt_ignored == 0).sum())
    counted_det = problem.det_ignored == 0
    if problem.edge_det.size:
        overlap, gt_ig, det_ig, score, swallowed, in_loop = _padded(problem, det, gt)
    else:
        overlap = np.zeros((0, 0, 0))
        gt_ig = det_ig = np.zeros((0, 0), dtype=np.int64)
        score = np.zeros((0, 0))
        swallowed = np.zeros((0, 0), dtype=bool)
        in_loop = np.zeros(det.frame.shape[0], dtype=bool)
    n_frames, n_slots, _ = overlap.shape
    rows = np.arange(n_frames)

    # Pass 1: the highest-scored candidate per ground truth; true positives' scores.
    assigned = np.zeros(score.shape, dtype=bool)
    tp_scores = []
    for g in range(n_slots):
        candidate = np.isfinite(overlap[:, g, :]) & ~assigned
        j = np.argmax(np.where(candidate, score, -np.inf), axis=1)
        has = candidate.any(axis=1)
        tp = has & (gt_ig[:, g] == 0) & (det_ig[rows, j] == 0)
        tp_scores.append(score[rows[tp], j[tp]])
        assigned[rows[has], j[has]] = True
    thresholds = _thresholds(np.concatenate(tp_scores) if tp_scores else np.zeros(0), n_gt) if n_gt else np.zeros(0)

    precision = np.zeros(N_SAMPLE_PTS)
    recall = np.zeros(N_SAMPLE_PTS)
    if thresholds.size == 0:
        return precision, recall
    n_t = thresholds.size
    # Pass 2: per threshold, the largest-overlap candidate, counted detections first.
    present = score[:, None, :] >= thresholds[None, :, None]  # [F, T, D]
    assigned = np.zeros(present.shape, dtype=bool)
    tp = np.zeros(n_t, dtype=np.int64)
    fn = np.zeros(n_t, dtype=np.int64)
    for g in range(n_slots):
        edge = np.isfinite(overlap[:, g, :])[:, None, :]
        candidate = edge & ~assigned & present
        counted = candidate & (det_ig == 0)[:, None, :]
        ignored = candidate & (det_ig == 1)[:, None, :]
        best_counted = np.argmax(np.where(counted, overlap[:, None, g, :], -np.inf), axis=2)
        first_ignored = np.argmax(ignored, axis=2)
        has_counted = counted.any(axis=2)
        j = np.where(has_counted, best_counted, first_ignored)
        has = has_counted | ignored.any(axis=2)
        ig = gt_ig[:, g][:, None]
        fn += (~has & (ig == 0)).sum(axis=0)
        tp += (has & (ig == 0) & (det_ig[rows[:, None], j] == 0)).sum(axis=0)
        f_sel, t_sel = np.nonzero(has)
        assigned[f_sel, t_sel, j[f_sel, t_sel]] = True
    # Counted ground truth without any candidate is always missed.
    fn += n_gt - int((gt_ig == 0).sum())
    # False positives: counted, present, unassigned, outside DontCare regions.
    fp = ((det_ig == 0) & ~swallowed)[:, None, :] & present & ~assigned
    fp = fp.sum(axis=(0, 2))
    free = counted_det & ~problem.swallowed & ~in_loop
    assert det.scores is not None  # a detections _Flat
    free_scores = np.sort(det.scores[free])
    fp += free_scores.size - np.searchsorted(free_scores, thresholds, side="left")

    with np.errstate(divide="ignore", invalid="ignore"):
        prec = np.where(tp + fp > 0, tp / (tp + fp), 0.0)
        rec = np.where(tp + fn > 0, tp / (tp + fn), 0.0)
    precision[:n_t] = np.maximum.accumulate(prec[::-1])[::-1]
    recall[:n_t] = rec
    return precision, recall


def evaluate_kitti(
    gt_frames: Sequence[KittiLabels],
    det_frames: Sequence[KittiDetections],
    *,
    classes: Sequence[str] = CLASSES,
    metrics: Sequence[str] = ("3d", "bev"),
    min_overlaps: Mapping[str, float] | None = None,
) -> KittiResult:
    """KITTI AP_R40 of detections against labels (see the module docstring).

    Args:
        gt_frames: per frame, its :class:`KittiLabels`.
        det_frames: per frame (same order and length), its :class:`KittiDetections`.
        classes: any of "Car", "Pedestrian", "Cyclist".
        metrics: any of "3d", "bev", "2d".
        min_overlaps: ``{class: minimum overlap}`` overriding 0.7 / 0.5 / 0.5.

    Returns:
        A :class:`KittiResult` (AP as fractions; a class never detected has AP 0).
    """
    if len(gt_frames) != len(det_frames):
        raise ValueError(
            f"gt_frames and det_frames must have one entry per frame, got {len(gt_frames)} and {len(det_frames)}"
        )
    for i, f in enumerate(gt_frames):
        if not isinstance(f, KittiLabels):
            raise ValueError(f"gt_frames[{i}] must be a KittiLabels, got {type(f).__name__}")
    for i, det_frame in enumerate(det_frames):
        if not isinstance(det_frame, KittiDetections):
            raise ValueError(f"det_frames[{i}] must be a KittiDetections, got {type(det_frame).__name__}")
    for cls in classes:
        if cls not in CLASSES:
            raise ValueError(f"classes must be drawn from {CLASSES}, got {cls!r}")
    for metric in metrics:
        if metric not in METRICS:
            raise ValueError(f"metrics must be drawn from {METRICS}, got {metric!r}")
    overlaps = dict(MIN_OVERLAP)
    for cls, value in (min_overlaps or {}).items():
        if cls not in CLASSES or not (0.0 <= float(value) < 1.0):
            raise ValueError(f"min_overlaps must map classes {CLASSES} to values in [0, 1), got {cls}: {value}")
        overlaps[cls] = float(value)

    gt, det = _flatten(gt_frames, is_gt=True), _flatten(det_frames, is_gt=False)
    assert gt.truncation is not None and gt.occlusion is not None  # a ground-truth _Flat
    dont_care = gt.names == DONT_CARE
    gt_height = gt.bbox[:, 3] - gt.bbox[:, 1]
    # The devkit stores detection heights in an int32: whole pixels, truncated.
    det_height = np.trunc(np.abs(det.bbox[:, 1] - det.bbox[:, 3]))
    floor = min(overlaps[c] for c in classes) if classes else 0.0

    ap_r40: dict[str, dict[str, dict]] = {}
    ap_r11: dict[str, dict[str, dict]] = {}
    precisions: dict[str, dict[str, dict]] = {}
    recalls: dict[str, dict[str, dict]] = {}
    for metric in metrics:
        ed, eg, ev = _overlaps(det, gt, ~dont_care, metric, "iou", floor)
        cd, _, cv = _overlaps(det, gt, dont_care, metric, "cover_a", floor)
        dc_cover = np.zeros(det.frame.shape[0])
        np.maximum.at(dc_cover, cd, cv)
        for out in (ap_r40, ap_r11, precisions, recalls):
            out[metric] = {}
        for cls in classes:
            name = cls.lower()
            neighbour = NEIGHBOUR_CLASSES.get(name)
            min_overlap = overlaps[cls]
            for out in (ap_r40, ap_r11, precisions, recalls):
                out[metric][cls] = {}
            detected = bool((det.names == name).any())
            for d, difficulty in enumerate(DIFFICULTIES):
                valid = np.where(gt.names == name, 1, np.where(gt.names == neighbour, 0, -1))
                hard = (
                    (gt.occlusion > MAX_OCCLUSION[d])
                    | (gt.truncation > MAX_TRUNCATION[d])
                    | (gt_height <= MIN_HEIGHT[d])
                )
                gt_ig = np.where((valid == 1) & ~hard, 0, np.where((valid == 0) | ((valid == 1) & hard), 1, -1))
                det_ig = np.where(det_height < MIN_HEIGHT[d], 1, np.where(det.names == name, 0, -1))
                keep = (ev > min_overlap) & (gt_ig[eg] != -1) & (det_ig[ed] != -1)
                problem = _Problem(gt_ig, det_ig, dc_cover > min_overlap, ed[keep], eg[keep], ev[keep])
                if detected:
                    precision, recall = _solve(problem, det, gt)
                else:
                    precision, recall = np.zeros(N_SAMPLE_PTS), np.zeros(N_SAMPLE_PTS)
                precisions[metric][cls][difficulty] = precision
                recalls[metric][cls][difficulty] = recall
                ap_r40[metric][cls][difficulty] = float(precision[1:].sum() / (N_SAMPLE_PTS - 1))
                ap_r11[metric][cls][difficulty] = float(precision[::4].sum() / 11)
    return KittiResult(ap_r40, ap_r11, precisions, recalls)


__all__ = [
    "CLASSES",
    "DIFFICULTIES",
    "KittiDetections",
    "KittiLabels",
    "KittiResult",
    "MIN_OVERLAP",
    "camera_box_to_eval_box",
    "evaluate_kitti",
    "format_kitti_table",
]
