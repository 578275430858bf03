"""Scores 3D detections with the Waymo metric (AP and APH; 3D and BEV; LEVEL_1 and LEVEL_2;
by type and by range), printing the paper's table.

    python tools/eval.py --gt GT.csv --pred PRED.csv                   # 3D boxes
    python tools/eval.py --gt GT.csv --pred PRED.csv --box-type both --json out.json --plots plots/

The CSV files have the columns ``frame,type,cx,cy,cz,length,width,height,heading,score,
num_points,difficulty`` (one box per row, vehicle frame, metres and radians; type 1 vehicle,
2 pedestrian, 3 sign, 4 cyclist; difficulty 0 = not set), the format of the official metric
fixture. ``score`` is ignored for ground truth, ``num_points`` and ``difficulty`` for
predictions. ``--json`` writes ``{name: {"AP": ..., "APH": ...}}`` with the official names
(``{"3d": {...}, "bev": {...}}`` for ``--box-type both``).

Each source of ground truth and predictions is one function returning the two column dicts
(see ``columns_from_csv``); everything after that is shared.
"""

from __future__ import annotations

import argparse
import sys

from pillar_od.eval.report import waymo_report
from pillar_od.eval.waymo import read_waymo_csv

BOX_TYPE_CHOICES = {"3d": ("3d",), "bev": ("bev",), "both": ("bev", "3d")}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_argument_group("detections from CSV files")
    source.add_argument("--gt", required=True, help="ground-truth CSV file")
    source.add_argument("--pred", required=True, help="predictions CSV file")
    parser.add_argument("--box-type", choices=sorted(BOX_TYPE_CHOICES), default="3d", help="IoU in 3D, in BEV, or both (default 3d)")
    parser.add_argument("--json", help="write the metrics to this JSON file")
    parser.add_argument("--plots", help="write precision-recall PNGs per class to this folder")
    parser.add_argument("--classes", nargs="+", help="classes of the table and plots (default: those present)")
    return parser.parse_args(argv)


def columns_from_csv(args: argparse.Namespace) -> tuple[dict, dict]:
    """Ground truth and predictions from the ``--gt`` and ``--pred`` CSV files."""
    return read_waymo_csv(args.gt), read_waymo_csv(args.pred)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        gt, pred = columns_from_csv(args)
        report = waymo_report(
            gt,
            pred,
            BOX_TYPE_CHOICES[args.box_type],
            classes=args.classes,
            json_path=args.json,
            plots_dir=args.plots,
        )
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(report.table, end="")
    for path in report.written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
