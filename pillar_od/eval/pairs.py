"""Overlapping box pairs between two box sets, found without computing every IoU.

Evaluation only needs the overlap of pairs that can pass a threshold (IoU >= 0.7 for a Waymo
vehicle, IoU > 0.5 for a KITTI pedestrian, ...). :func:`overlapping_pairs` enumerates the pairs
that share a group key (frame, and class where classes never match), discards those whose
overlap provably stays below the threshold with a cheap bound (the intersection of the boxes'
axis-aligned hulls), and computes the exact rotated overlap with
:func:`pillar_ext.box_iou_bev` / :func:`pillar_ext.box_iou_3d` only for the rest, in one
vectorised call per chunk.

Boxes are ``(x, y, z, l, w, h, heading)`` with the geometric centre, as everywhere in pillar-od.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np
import torch

import pillar_ext

# Pairs enumerated per chunk before the bound filter (memory ~ 50 bytes per pair).
_PAIRS_PER_CHUNK = 2_000_000
# Pairs per exact-overlap call.
_IOU_PER_CALL = 1 << 18
# Slack of the bound filter, so that float rounding in the exact overlap never loses a pair.
_BOUND_SLACK = 1e-6

BOX_KINDS = ("bev", "3d")
MEASURES = ("iou", "cover_a")


def iter_group_pairs(keys_a: np.ndarray, keys_b: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yields chunks ``(ia, ib)`` of all index pairs with ``keys_a[ia] == keys_b[ib]``.

    Args:
        keys_a: ``[N]`` int64 group key of each row of the first set.
        keys_b: ``[M]`` int64 group key of each row of the second set.

    The chunks together hold every such pair exactly once; a chunk holds about
    ``_PAIRS_PER_CHUNK`` pairs (more only when a single group is larger).
    """
    order_a = np.argsort(keys_a, kind="stable")
    order_b = np.argsort(keys_b, kind="stable")
    sorted_a, sorted_b = keys_a[order_a], keys_b[order_b]
    common = np.intersect1d(sorted_a, sorted_b)
    if common.size == 0:
        return
    start_a = np.searchsorted(sorted_a, common, side="left")
    count_a = np.searchsorted(sorted_a, common, side="right") - start_a
    start_b = np.searchsorted(sorted_b, common, side="left")
    count_b = np.searchsorted(sorted_b, common, side="right") - start_b
    pairs = count_a * count_b
    cumulative = np.cumsum(pairs)
    first = 0
    while first < common.size:
        base = cumulative[first - 1] if first else 0
        last = int(np.searchsorted(cumulative, base + _PAIRS_PER_CHUNK, side="right"))
        last = max(last, first + 1)
        groups = np.arange(first, last)
        n_pairs = pairs[groups]
        group_of_pair = np.repeat(groups, n_pairs)
        offset = np.arange(int(n_pairs.sum())) - np.repeat(np.cumsum(n_pairs) - n_pairs, n_pairs)
        per_b = count_b[group_of_pair]
        ia = order_a[start_a[group_of_pair] + offset // per_b]
        ib = order_b[start_b[group_of_pair] + offset % per_b]
        yield ia, ib
        first = last


def _hull_half_extents(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes along x and y of the axis-aligned hull of rotated BEV rectangles."""
    cos, sin = np.abs(np.cos(boxes[:, 6])), np.abs(np.sin(boxes[:, 6]))
    half_l, half_w = boxes[:, 3] / 2, boxes[:, 4] / 2
    return half_l * cos + half_w * sin, half_l * sin + half_w * cos


def _interval_overlap(center_a, half_a, center_b, half_b) -> np.ndarray:
    low = np.maximum(center_a - half_a, center_b - half_b)
    high = np.minimum(center_a + half_a, center_b + half_b)
    return np.clip(high - low, 0.0, None)


def _sizes(boxes: np.ndarray, kind: str) -> np.ndarray:
    """Footprint areas (bev) or volumes (3d)."""
    size = boxes[:, 3] * boxes[:, 4]
    return size * boxes[:, 5] if kind == "3d" else size


def _upper_bound(a: np.ndarray, b: np.ndarray, kind: str, measure: str) -> np.ndarray:
    """An upper bound of the overlap of paired boxes ``a[i], b[i]`` (float64 ``[K, 7]``)."""
    ex_a, ey_a = _hull_half_extents(a)
    ex_b, ey_b = _hull_half_extents(b)
    inter = _interval_overlap(a[:, 0], ex_a, b[:, 0], ex_b) * _interval_overlap(a[:, 1], ey_a, b[:, 1], ey_b)
    if kind == "3d":
        inter = inter * _interval_overlap(a[:, 2], a[:, 5] / 2, b[:, 2], b[:, 5] / 2)
    size_a, size_b = _sizes(a, kind), _sizes(b, kind)
    inter = np.minimum(inter, np.minimum(size_a, size_b))
    with np.errstate(divide="ignore", invalid="ignore"):
        if measure == "iou":
            bound = inter / (size_a + size_b - inter)
        else:
            bound = inter / size_a
    return np.nan_to_num(bound, nan=0.0, posinf=0.0)


def exact_overlap(a: np.ndarray, b: np.ndarray, kind: str, measure: str = "iou") -> np.ndarray:
    """Exact overlap of paired boxes ``a[i], b[i]`` (``[K, 7]``), float64 ``[K]``.

    ``measure`` "iou": intersection over union (area for ``kind`` "bev", volume for "3d").
    "cover_a": intersection over the size of ``a`` (KITTI's overlap with DontCare regions).
    Boxes with a non-positive size overlap nothing.
    """
    if kind not in BOX_KINDS:
        raise ValueError(f"kind must be one of {BOX_KINDS}, got {kind!r}")
    if measure not in MEASURES:
        raise ValueError(f"measure must be one of {MEASURES}, got {measure!r}")
    iou_fn = pillar_ext.box_iou_3d if kind == "3d" else pillar_ext.box_iou_bev
    out = np.empty(a.shape[0], dtype=np.float64)
    for start in range(0, a.shape[0], _IOU_PER_CALL):
        stop = start + _IOU_PER_CALL
        ta = torch.from_numpy(np.ascontiguousarray(a[start:stop], dtype=np.float64))
        tb = torch.from_numpy(np.ascontiguousarray(b[start:stop], dtype=np.float64))
        out[start:stop] = iou_fn(ta, tb, aligned=True).numpy()
    if measure == "cover_a":
        # IoU = I / (A + B - I)  =>  I = IoU (A + B) / (1 + IoU).
        size_a, size_b = _sizes(a, kind), _sizes(b, kind)
        inter = out * (size_a + size_b) / (1.0 + out)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where(size_a > 0, inter / size_a, 0.0)
    return out


def overlapping_pairs(
    boxes_a: np.ndarray,
    keys_a: np.ndarray,
    boxes_b: np.ndarray,
    keys_b: np.ndarray,
    kind: str,
    min_overlap: float | np.ndarray,
    measure: str = "iou",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All pairs of the same group whose overlap may reach ``min_overlap``, with their overlap.

    Args:
        boxes_a: ``[N, 7]`` float64 boxes.
        keys_a: ``[N]`` int64 group keys; only pairs with equal keys are considered.
        boxes_b, keys_b: ``[M, 7]`` and ``[M]``, the second set.
        kind: "bev" (rotated footprint) or "3d" (footprint times z overlap).
        min_overlap: a scalar, or ``[N]`` per row of ``boxes_a``. Pairs whose overlap is
            certainly below it are dropped; pairs returned may still be below it (the caller
            applies its own comparison, ``>=`` or ``>``, to the exact value).
        measure: "iou" or "cover_a" (see :func:`exact_overlap`).

    Returns:
        ``(ia, ib, overlap)``: int64 ``[K]`` row indices into each set and float64 ``[K]``
        exact overlaps, ordered by ``ia`` then ``ib``.
    """
    threshold = np.broadcast_to(np.asarray(min_overlap, dtype=np.float64), (boxes_a.shape[0],))
    kept_a, kept_b = [], []
    for ia, ib in iter_group_pairs(keys_a, keys_b):
        bound = _upper_bound(boxes_a[ia], boxes_b[ib], kind, measure)
        keep = bound >= threshold[ia] - _BOUND_SLACK
        kept_a.append(ia[keep])
        kept_b.append(ib[keep])
    if not kept_a:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty.copy(), np.zeros(0, dtype=np.float64)
    ia, ib = np.concatenate(kept_a), np.concatenate(kept_b)
    order = np.lexsort((ib, ia))
    ia, ib = ia[order], ib[order]
    return ia, ib, exact_overlap(boxes_a[ia], boxes_b[ib], kind, measure)
