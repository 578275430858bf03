"""Small builders for hand-made Waymo evaluation cases."""

from __future__ import annotations

import numpy as np

VEHICLE, PEDESTRIAN, SIGN, CYCLIST = 1, 2, 3, 4
SIZES = {VEHICLE: (4.0, 2.0, 1.5), PEDESTRIAN: (1.0, 1.0, 1.8), SIGN: (0.5, 0.5, 1.0), CYCLIST: (2.0, 1.0, 1.7)}


def box(x, y=0.0, kind=VEHICLE, heading=0.0, size=None, z=None) -> list[float]:
    l, w, h = size if size is not None else SIZES[kind]
    return [x, y, h / 2 if z is None else z, l, w, h, heading]


def ground_truth(rows, frame="f0"):
    """rows: [(box, type, num_points[, difficulty][, frame])]."""
    out = {"frame": [], "type": [], "boxes": [], "num_points": [], "difficulty": []}
    for row in rows:
        b, t, n = row[:3]
        difficulty = row[3] if len(row) > 3 else 0
        out["frame"].append(row[4] if len(row) > 4 else frame)
        out["type"].append(t)
        out["boxes"].append(b)
        out["num_points"].append(n)
        out["difficulty"].append(difficulty)
    out["boxes"] = np.asarray(out["boxes"], dtype=np.float64).reshape(-1, 7)
    return out


def predictions(rows, frame="f0"):
    """rows: [(box, type, score[, no_label_zone][, frame])]."""
    out = {"frame": [], "type": [], "boxes": [], "score": [], "no_label_zone": []}
    for row in rows:
        b, t, s = row[:3]
        out["frame"].append(row[4] if len(row) > 4 else frame)
        out["type"].append(t)
        out["boxes"].append(b)
        out["score"].append(s)
        out["no_label_zone"].append(row[3] if len(row) > 3 else False)
    out["boxes"] = np.asarray(out["boxes"], dtype=np.float64).reshape(-1, 7)
    return out
