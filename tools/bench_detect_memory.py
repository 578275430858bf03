"""Peak memory (RSS) of ``tools/detect.py`` on large point clouds, on the CPU.

    python tools/bench_detect_memory.py --points 1000000 10000000
    python tools/bench_detect_memory.py --checkpoint runs/synthetic_tiny/last.pt --layout wide

Each measurement runs ``tools/detect.py CKPT cloud.npy --device cpu`` in a fresh process and
reads that process's own peak resident set size (``os.wait4``: ``ru_maxrss``), so the numbers
include Python, torch and the file read, as a user sees them. The cloud is ``[N, 5]``
float32 (x, y, z, intensity, elongation) from a fixed seed, in one of two layouts:

- ``in_range``: every point over the model's BEV grid with z in [0, 3) m (the worst case:
  cropping removes nothing, every point goes through the network);
- ``wide``: x and y over four times the grid's extent each way (a map-sized cloud; about
  1/16 of the points lie over the grid).

Without ``--checkpoint`` a tiny model is trained for two steps first (the unit tests'
``synthetic_tiny`` variant: a 32 m x 32 m grid of 32 x 32 cells, the ``micro`` network): its
memory per point is the detector's input handling, which is what this benchmark watches.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pillar_od.tiny_run import TINY_RUN

TOOLS = Path(__file__).resolve().parent

# The unit tests' tiny run, two steps, generating its data in the training process.
TRAINING_RUN = [*TINY_RUN, "train.steps=2", "data.num_workers=0"]


def tiny_checkpoint(folder: Path) -> Path:
    args = [sys.executable, str(TOOLS / "train.py"), "--out", str(folder)]
    for override in TRAINING_RUN:
        args += ["--set", override]
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL)
    return folder / "last.pt"


def make_cloud(n: int, layout: str, x_range, y_range, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    widen = 1.0 if layout == "in_range" else 4.0
    cloud = np.empty((n, 5), np.float32)
    for col, (lo, hi) in enumerate((x_range, y_range)):
        mid, half = (lo + hi) / 2, (hi - lo) / 2 * widen
        cloud[:, col] = rng.uniform(mid - half, mid + half, n)
    cloud[:, 2] = rng.uniform(0.0, 3.0, n)
    cloud[:, 3:] = rng.uniform(0.0, 1.0, (n, 2))
    return cloud


def peak_rss_of(args: list[str]) -> tuple[float, float, int]:
    """``(peak RSS in GiB, wall seconds, exit status)`` of one child process."""
    start = time.perf_counter()
    child = subprocess.Popen(args, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    return usage.ru_maxrss / 2**20, time.perf_counter() - start, child.returncode  # ru_maxrss: KiB on Linux


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, nargs="+", default=[1_000_000, 10_000_000])
    parser.add_argument("--layout", choices=["in_range", "wide"], nargs="+", default=["in_range", "wide"])
    parser.add_argument("--checkpoint", help="default: a tiny model trained here for two steps")
    parser.add_argument(
        "--point-chunk",
        type=int,
        nargs="+",
        default=[0, 1 << 20],
        help="tools/detect.py --point-chunk values to measure (0: the whole cloud at once; default 0 and 1048576)",
    )
    args = parser.parse_args(argv)

    import torch  # after the argument parsing: --help stays fast

    from pillar_od.checkpoint import load_checkpoint

    with tempfile.TemporaryDirectory(prefix="bench_detect_memory_") as tmp:
        tmp = Path(tmp)
        checkpoint = Path(args.checkpoint) if args.checkpoint else tiny_checkpoint(tmp / "run")
        grid = load_checkpoint(checkpoint)["config"]["model"]["grid"]
        print(f"checkpoint {checkpoint}: grid x {grid['x_range']}, y {grid['y_range']}; torch {torch.__version__}")
        print(f"{'points':>12} {'layout':>9} {'chunk':>9} {'peak RSS GiB':>13} {'bytes/point':>12} {'seconds':>8}")
        for layout in args.layout:
            for n in args.points:
                cloud_path = tmp / "cloud.npy"
                np.save(cloud_path, make_cloud(n, layout, grid["x_range"], grid["y_range"]))
                for chunk in args.point_chunk:
                    rss, seconds, code = peak_rss_of(
                        [
                            sys.executable,
                            str(TOOLS / "detect.py"),
                            str(checkpoint),
                            str(cloud_path),
                            "--device",
                            "cpu",
                            "--out",
                            str(tmp / "out"),
                            "--score-threshold",
                            "0.5",
                            "--point-chunk",
                            str(chunk),
                        ]
                    )
                    status = "" if code == 0 else f"  (exit status {code})"
                    print(
                        f"{n:>12,} {layout:>9} {chunk:>9} {rss:>13.2f} {rss * 2**30 / n:>12.0f} {seconds:>8.1f}{status}",
                        flush=True,
                    )
                cloud_path.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
