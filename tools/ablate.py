"""Reruns the paper's comparisons: trains and evaluates every row of an ablation table with
several seeds and prints the table in the paper's layout beside the paper's numbers.

    python tools/ablate.py table6                    # nearest vs bilinear, 2 seeds a row
    python tools/ablate.py table5 --seeds 3 --parallel 4
    python tools/ablate.py all --max-minutes 9       # every table; stop each run at 9 min
    python tools/ablate.py table3 precision --parallel 4   # both tables' runs share the 4 slots
    python tools/ablate.py table6 --tiny             # the same table at CPU scale
    python tools/ablate.py configs/ablations/my_table.yaml --report-only

Runs live in ``<out>/<table>/<row>/seed<k>`` (default ``runs/ablations``, or
``runs/ablations_tiny`` with ``--tiny``); finished runs are skipped and stopped ones resumed,
so repeating the command after an interruption (or on the next short GPU job) continues the
table. The rendered table is written to ``<out>/<table>/table.md``. Tables named together
train as one pool of runs (per preset), in the order given: ``--parallel`` slots are filled
from the next table when one runs out of rows, so a short GPU job can be packed full. Synthetic frames are
generated once, with every core, into ``<out>/frames`` before the runs start, and a row
equal to one of another table is not trained twice (see :mod:`pillar_od.ablation`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pillar_od.ablation import (
    ABLATION_DIR,
    collect,
    execute,
    frame_cache_overrides,
    load_table,
    plan,
    prepare_frames,
    render,
)
from pillar_od.configtools import ConfigError


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "tables",
        nargs="+",
        metavar="table",
        help="table names in configs/ablations/ (table1, table3, table5, table6, precision, ...), 'all' "
        "(the paper's tables), or YAML paths",
    )
    parser.add_argument("--seeds", type=int, default=2, help="seeds per row (default 2)")
    parser.add_argument("--tiny", action="store_true", help="train the table's CPU-scale preset")
    parser.add_argument("--out", type=Path, help="where the runs go (default runs/ablations[_tiny])")
    parser.add_argument("--parallel", type=int, default=1, help="runs trained at once (they share the device)")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda")
    parser.add_argument(
        "--max-minutes", type=float, help="time budget of each run in this invocation (train.max_minutes)"
    )
    parser.add_argument("--threads", type=int, help="CPU threads per run (OMP_NUM_THREADS)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra override for every run")
    parser.add_argument(
        "--no-frame-cache",
        action="store_true",
        help="let each run generate its synthetic frames (default: one cache under --out, filled first)",
    )
    parser.add_argument(
        "--frame-workers", type=int, help="processes filling the frame cache (default: all cores, at most 16)"
    )
    parser.add_argument("--report-only", action="store_true", help="train nothing; render what has finished")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.seeds < 1 or args.parallel < 1 or (args.frame_workers is not None and args.frame_workers < 1):
        raise ConfigError("--seeds, --parallel and --frame-workers must be positive")
    names: list[str] = []
    for name in args.tables:
        expanded = sorted(p.stem for p in ABLATION_DIR.glob("table*.yaml")) if name == "all" else [name]
        names += [n for n in expanded if n not in names]
    tables = [load_table(name) for name in names]  # every name checked before anything trains
    out = args.out or Path("runs") / ("ablations_tiny" if args.tiny else "ablations")
    # The time budget does not change what a run trains (it resumes); --set overrides do.
    budget = (f"train.max_minutes={args.max_minutes}",) if args.max_minutes else ()
    planned = {table.name: plan(table, args.seeds, out) for table in tables}
    if not args.report_only:
        # One pool of runs per preset, in the tables' order: a row shared by two tables (or
        # equal to a finished one) trains once, and the slots never idle between tables.
        presets: dict[str, list] = {}
        for table in tables:
            presets.setdefault(table.tiny_preset if args.tiny else table.preset, []).extend(planned[table.name])
        for preset, runs in presets.items():
            shared = (() if args.no_frame_cache else frame_cache_overrides(preset, out)) + tuple(args.set)
            prepare_frames(runs, preset, shared, args.frame_workers)
            execute(runs, preset, args.parallel, budget, args.device, args.threads, shared=shared, root=out)
    complete = True
    for table in tables:
        runs = planned[table.name]
        text = render(table, collect(table, runs), args.seeds)
        (out / table.name).mkdir(parents=True, exist_ok=True)
        (out / table.name / "table.md").write_text(text)
        print(text)
        complete &= all(r.finished for r in runs)
    if not complete:
        print("some runs have not finished: run the same command again to continue them")
    return 0 if complete or args.report_only else 3


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
