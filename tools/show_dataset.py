"""Draws frames of a real dataset in bird's-eye view with their labels: look before training.

    python tools/show_dataset.py kitti /data/kitti --frames 000008 000134 --out pictures/
    python tools/show_dataset.py waymo /data/waymo_npz/validation --count 3 --x-range -75 75 --y-range -75 75
    python tools/show_dataset.py custom my_data --class-map car=1 pedestrian=2 --count 5

Boxes are coloured by class (vehicle orange, pedestrian magenta, cyclist yellow) with a
heading mark; with ``--show-ignore``, ignore regions (KITTI DontCare, custom "ignore") are
drawn in green. The boxes should sit on their objects' points. One PNG per frame:
``<out>/<kind>_<frame>.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pillar_od.data import CustomDataset, KittiDataset, WaymoDataset
from pillar_od.visualize import render_bev


def parse_class_map(items: list[str]) -> dict[str, int | str]:
    mapping = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"show_dataset: --class-map entries are NAME=ID or NAME=ignore, got {item!r}")
        mapping[name] = value if value == "ignore" else int(value)
    return mapping


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("kind", choices=["kitti", "waymo", "custom"])
    parser.add_argument("root", type=Path)
    parser.add_argument("--frames", nargs="*", help="frame ids (KITTI, custom) or dataset keys (Waymo); default the first --count")
    parser.add_argument("--count", type=int, default=4)
    parser.add_argument("--class-map", nargs="*", default=["car=1", "pedestrian=2", "cyclist=4"], help="custom data: NAME=ID")
    parser.add_argument("--x-range", type=float, nargs=2, help="metres shown along x (KITTI default 0 70.4, else -60 60)")
    parser.add_argument("--y-range", type=float, nargs=2, help="metres shown along y (KITTI default -40 40, else -60 60)")
    parser.add_argument("--z-range", type=float, nargs=2, help="heights of the colour map's ends (KITTI default -2.2 1, else -0.5 3.5)")
    parser.add_argument("--ppm", type=float, default=10.0, help="pixels per metre")
    parser.add_argument("--show-ignore", action="store_true", help="draw ignore regions too (green)")
    parser.add_argument("--out", type=Path, default=Path("."))
    args = parser.parse_args(argv)

    if args.kind == "kitti":
        dataset = KittiDataset(args.root, frame_ids=args.frames or None)
    elif args.kind == "waymo":
        dataset = WaymoDataset(args.root)
    else:
        dataset = CustomDataset(args.root, parse_class_map(args.class_map), frame_ids=args.frames or None)
    keys = args.frames if args.frames and args.kind == "waymo" else dataset.frame_ids[: args.count]
    # KITTI's origin is the LiDAR, 1.73 m above the road; Waymo's and most vehicles' is the ground.
    kitti = args.kind == "kitti"
    x_range = args.x_range or ((0.0, 70.4) if kitti else (-60.0, 60.0))
    y_range = args.y_range or ((-40.0, 40.0) if kitti else (-60.0, 60.0))
    z_range = args.z_range or ((-2.2, 1.0) if kitti else (-0.5, 3.5))
    args.out.mkdir(parents=True, exist_ok=True)
    for key in keys:
        frame = dataset.load(key)
        path = args.out / f"{args.kind}_{frame.frame_id}.png"
        render_bev(
            frame.points, frame.boxes, frame.ignore_boxes if args.show_ignore else None, labels=frame.labels,
            x_range=x_range, y_range=y_range, z_range=z_range, pixels_per_metre=args.ppm, path=path,
        )
        print(f"{path}: {frame.points.shape[0]} points, {frame.boxes.shape[0]} boxes, "
              f"{0 if frame.ignore_boxes is None else frame.ignore_boxes.shape[0]} ignore regions")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
