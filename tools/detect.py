"""Runs a trained detector on a point-cloud file and writes the boxes (JSON) and a BEV picture.

    python tools/detect.py runs/synthetic_tiny/last.pt cloud.bin            # KITTI/Waymo-style float32 N x 4 or N x 5
    python tools/detect.py CKPT cloud.npy --out detections/                  # [N, 3 + F] array
    python tools/detect.py CKPT cloud.npz --key points --score-threshold 0.3

Point files: ``.bin`` raw float32 rows of x, y, z and 1 or 2 features (``--bin-columns``,
default: the model's width when the file size allows it, else the other of 4 and 5);
``.npy`` a 2D array; ``.npz`` the array under ``--key`` (default: ``points``, or the only
array). Writes ``<stem>.json`` (``{"boxes": [[x, y, z, l, w, h, heading], ...], "scores":
[...], "labels": [...], "label_names": [...]}``) and ``<stem>_bev.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pillar_od.checkpoint import CheckpointError
from pillar_od.data.frame import TYPE_NAMES
from pillar_od.inference import Detector
from pillar_od.visualize import render_bev


def read_points(path: Path, model_columns: int, bin_columns: int | None = None, key: str | None = None) -> np.ndarray:
    """``[N, C]`` float32 points of a ``.bin``, ``.npy`` or ``.npz`` file."""
    if not path.is_file():
        raise ValueError(f"point file {path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        raw = np.fromfile(path, dtype=np.float32)
        if bin_columns is None:
            candidates = [c for c in (model_columns, 4, 5) if raw.size % c == 0]
            if not candidates:
                raise ValueError(f"{path}: {raw.size} float32 values is not a whole number of 4- or 5-column rows")
            bin_columns = candidates[0]
        if raw.size % bin_columns:
            raise ValueError(f"{path}: {raw.size} float32 values is not a whole number of {bin_columns}-column rows")
        return raw.reshape(-1, bin_columns)
    if suffix == ".npy":
        array = np.load(path, allow_pickle=False)
    elif suffix == ".npz":
        with np.load(path, allow_pickle=False) as archive:
            names = list(archive.keys())
            if key is None:
                key = "points" if "points" in names else (names[0] if len(names) == 1 else None)
            if key is None or key not in names:
                raise ValueError(f"{path}: choose the point array with --key (arrays: {', '.join(names)})")
            array = archive[key]
    else:
        raise ValueError(f"{path}: unknown point file type {suffix!r} (expected .bin, .npy or .npz)")
    if array.ndim != 2 or array.shape[1] < 3:
        raise ValueError(f"{path}: expected a 2D array of x, y, z (and features), got shape {array.shape}")
    return array.astype(np.float32, copy=False)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="a checkpoint written by tools/train.py")
    parser.add_argument("points", help="point file: .bin (float32 N x 4 or N x 5), .npy or .npz")
    parser.add_argument("--out", default=".", help="output folder (default: the current one)")
    parser.add_argument("--device", help="cpu or cuda (default: CUDA when available)")
    parser.add_argument("--bin-columns", type=int, choices=(4, 5), help="columns of a .bin file")
    parser.add_argument("--key", help="array name in a .npz file")
    parser.add_argument("--score-threshold", type=float, default=0.3, help="boxes drawn and written above this score (default 0.3)")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        detector = Detector.from_checkpoint(args.checkpoint, device=args.device)
        grid = detector.config.model.grid
        points = read_points(Path(args.points), 3 + detector.config.model.point_features, args.bin_columns, args.key)
    except (CheckpointError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    boxes, scores, labels = detector.detect(points)
    keep = scores >= args.score_threshold
    boxes, scores, labels = boxes[keep], scores[keep], labels[keep]

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = Path(args.points).stem
    record = {
        "points_file": str(args.points),
        "checkpoint": str(args.checkpoint),
        "boxes": boxes.round(4).tolist(),
        "scores": scores.round(4).tolist(),
        "labels": labels.tolist(),
        "label_names": [TYPE_NAMES[int(t)] for t in labels],
    }
    json_path = out / f"{stem}.json"
    json_path.write_text(json.dumps(record, indent=1) + "\n")
    finite = np.isfinite(points).all(axis=1)
    picture = out / f"{stem}_bev.png"
    render_bev(
        points[finite],
        pred_boxes=boxes,
        x_range=grid.x_range,
        y_range=grid.y_range,
        pixels_per_metre=max(4.0, 1024 / (grid.x_range[1] - grid.x_range[0])),
        path=picture,
    )
    print(f"{len(scores)} boxes with score >= {args.score_threshold}; wrote {json_path} and {picture}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
