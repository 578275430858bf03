"""Ablation tables: train and evaluate each row of a table with several seeds, resumably,
and render the result in the paper's layout beside the paper's numbers.

A table is a YAML file in ``configs/ablations/`` (or any path)::

    caption: Comparing bilinear interpolation and nearest neighbour projection (paper Table 6)
    class: vehicle                       # whose LEVEL_1 AP is reported
    preset: ablation_vehicle             # the config every row starts from ...
    tiny_preset: ablation_tiny           # ... or with --tiny (CPU scale)
    rows:
      - name: Nearest neighbor
        set: [model.interpolation=nearest]
        paper: {bev: [84.67, 94.42, 79.2, 65.77], 3d: [64.76, 85.55, 59.21, 35.63]}
      - name: Bilinear
        set: []
        paper: {...}

Each (row, seed) is one run directory ``<out>/<row slug>/seed<k>`` trained by
``tools/train.py`` in its own process (several at once share one GPU: a table's rows are
small next to an H100). A run with ``metrics.json`` is finished and skipped; one with a
``last.pt`` but no metrics is resumed (``--resume``), so a table is built up over several
short jobs (preemptible GPUs) by repeating one command.
"""

from __future__ import annotations

import json
import math
import os
import re
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from .configtools import ConfigError, named_yaml, read_yaml

ABLATION_DIR = Path(__file__).resolve().parents[1] / "configs" / "ablations"
TRAIN_SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "train.py"
RANGE_NAMES = ("[0, 30)", "[30, 50)", "[50, +inf)")
COLUMNS = ("Overall", "0 - 30m", "30 - 50m", "50m - Inf")
BOX_TYPES = ("bev", "3d")


@dataclass(frozen=True)
class Row:
    """One variant: its name, the ``--set`` overrides on the table's preset, the paper's
    LEVEL_1 AP (``{"bev" | "3d": [overall, 0-30, 30-50, 50-inf]}``, percent) if it has one."""

    name: str
    overrides: tuple[str, ...] = ()
    paper: dict = field(default_factory=dict)

    @property
    def slug(self) -> str:
        return re.sub(r"[^a-z0-9]+", "_", self.name.lower()).strip("_")


@dataclass(frozen=True)
class Table:
    name: str
    caption: str
    class_name: str
    preset: str
    tiny_preset: str
    rows: tuple[Row, ...]


def table_path(name: str | Path) -> Path:
    path = Path(name)
    if path.suffix in (".yaml", ".yml"):
        return path
    return named_yaml(ABLATION_DIR, name, "ablation table", known_as="known")


def load_table(name: str | Path) -> Table:
    """Reads a table definition; raises :class:`ConfigError` naming what is wrong."""
    path = table_path(name)
    data = read_yaml(path)
    for key in ("caption", "class", "preset", "rows"):
        if key not in data:
            raise ConfigError(f"{path}: missing key {key!r}")
    rows = []
    for i, row in enumerate(data["rows"]):
        if "name" not in row:
            raise ConfigError(f"{path}: rows[{i}] has no name")
        paper = row.get("paper") or {}
        for box_type, values in paper.items():
            if box_type not in BOX_TYPES or len(values) != len(COLUMNS):
                raise ConfigError(
                    f"{path}: rows[{i}].paper.{box_type} must be one of {BOX_TYPES} with {len(COLUMNS)} numbers"
                )
        rows.append(Row(name=str(row["name"]), overrides=tuple(row.get("set") or ()), paper=paper))
    slugs = [r.slug for r in rows]
    if len(set(slugs)) != len(slugs):
        raise ConfigError(f"{path}: row names must differ after lower-casing, got {[r.name for r in rows]}")
    return Table(
        name=path.stem,
        caption=str(data["caption"]),
        class_name=str(data["class"]).upper(),
        preset=str(data["preset"]),
        tiny_preset=str(data.get("tiny_preset", data["preset"])),
        rows=tuple(rows),
    )


@dataclass(frozen=True)
class Run:
    """One (row, seed) training run and its directory."""

    row: Row
    seed: int
    directory: Path

    @property
    def finished(self) -> bool:
        return (self.directory / "metrics.json").is_file()

    @property
    def started(self) -> bool:
        return (self.directory / "last.pt").is_file()

    def command(self, preset: str, extra: tuple[str, ...] = (), device: str = "auto") -> list[str]:
        """The ``tools/train.py`` command line of this run (resuming when it has started)."""
        settings = [*self.row.overrides, f"train.seed={self.seed}", *extra]
        command = [sys.executable, str(TRAIN_SCRIPT), "--device", device, "--out", str(self.directory)]
        if self.started:
            command += ["--resume", str(self.directory / "last.pt")]
            settings = list(extra)  # the checkpoint holds the run's own config
        else:
            command += ["--config", preset]
        for s in settings:
            command += ["--set", s]
        return command


def plan(table: Table, seeds: int, out_dir: Path) -> list[Run]:
    """Every (row, seed) of ``table`` under ``out_dir / table.name``."""
    root = Path(out_dir) / table.name
    return [Run(row, seed, root / row.slug / f"seed{seed}") for row in table.rows for seed in range(seeds)]


def execute(
    runs: list[Run],
    preset: str,
    parallel: int = 1,
    extra: tuple[str, ...] = (),
    device: str = "auto",
    threads_per_run: int | None = None,
    poll_s: float = 2.0,
) -> dict[Path, int]:
    """Runs the unfinished ``runs``, ``parallel`` at a time, each logging to
    ``<run>/train.log``. Returns each started run's exit code (0: finished or stopped with a
    checkpoint; a run stopped by its time budget is resumed by the next call)."""
    pending = [r for r in runs if not r.finished]
    active: list[tuple[Run, subprocess.Popen, TextIO]] = []
    codes: dict[Path, int] = {}
    env = dict(os.environ)
    if threads_per_run:
        env["OMP_NUM_THREADS"] = str(threads_per_run)
    while pending or active:
        while pending and len(active) < parallel:
            run = pending.pop(0)
            run.directory.mkdir(parents=True, exist_ok=True)
            # Stays open while the run's subprocess writes to it; closed when the run ends below.
            log: TextIO = open(run.directory / "train.log", "a")  # noqa: SIM115
            command = run.command(preset, extra, device)
            log.write("$ " + " ".join(command) + "\n")
            log.flush()
            active.append((run, subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env), log))
            print(f"started {run.row.name} seed {run.seed} -> {run.directory}", flush=True)
        time.sleep(poll_s)
        still: list[tuple[Run, subprocess.Popen, TextIO]] = []
        for run, process, log in active:
            code = process.poll()
            if code is None:
                still.append((run, process, log))
                continue
            log.close()
            codes[run.directory] = code
            state = "finished" if run.finished else f"stopped (exit {code})"
            print(f"{state}: {run.row.name} seed {run.seed}", flush=True)
        active = still
    return codes


def _ap(metrics: dict, box_type: str, class_name: str) -> list[float]:
    """LEVEL_1 AP (percent) overall and per range of one run's ``metrics.json``."""
    shard = metrics[box_type]
    names = [f"OBJECT_TYPE_TYPE_{class_name}_LEVEL_1"] + [f"RANGE_TYPE_{class_name}_{r}_LEVEL_1" for r in RANGE_NAMES]
    return [100.0 * shard[n]["AP"] if n in shard else math.nan for n in names]


@dataclass
class RowResult:
    row: Row
    seeds: list[int]
    ap: dict  # box type -> [seed][column]

    def mean(self, box_type: str) -> list[float]:
        return [statistics.fmean(column) for column in zip(*self.ap[box_type])] if self.seeds else []

    def spread(self, box_type: str) -> list[float]:
        """Half the range (max - min) / 2 over seeds, per column: with two seeds, each seed's
        distance from the mean."""
        if len(self.seeds) < 2:
            return [math.nan] * len(COLUMNS)
        return [(max(c) - min(c)) / 2 for c in zip(*self.ap[box_type])]


def collect(table: Table, runs: list[Run]) -> list[RowResult]:
    """The finished runs' LEVEL_1 AP per row."""
    results = []
    for row in table.rows:
        mine = [r for r in runs if r.row == row and r.finished]
        ap: dict[str, list[list[float]]] = {t: [] for t in BOX_TYPES}
        for run in mine:
            metrics = json.loads((run.directory / "metrics.json").read_text())
            for t in BOX_TYPES:
                ap[t].append(_ap(metrics, t, table.class_name))
        results.append(RowResult(row, [r.seed for r in mine], ap))
    return results


def _cell(mean: float, spread: float) -> str:
    if math.isnan(mean):
        return "-"
    return f"{mean:.2f}" if math.isnan(spread) else f"{mean:.2f} ± {spread:.2f}"


def render(table: Table, results: list[RowResult], seeds: int) -> str:
    """A Markdown table in the paper's layout: BEV and 3D LEVEL_1 AP, overall and per range,
    mean ± half-range over seeds, and the paper's numbers in a second row per variant."""
    header = ["Method", "seeds"] + [f"BEV {c}" for c in COLUMNS] + [f"3D {c}" for c in COLUMNS]
    lines = [
        f"### {table.caption}",
        "",
        f"{table.class_name} LEVEL_1 AP (%), mean ± half the range over seeds.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for result in results:
        cells = [result.row.name, f"{len(result.seeds)}/{seeds}"]
        for t in BOX_TYPES:
            if result.seeds:
                cells += [_cell(m, s) for m, s in zip(result.mean(t), result.spread(t))]
            else:
                cells += ["-"] * len(COLUMNS)
        lines.append("| " + " | ".join(cells) + " |")
        if result.row.paper:
            paper = ["(paper)", ""] + [
                f"{v:.2f}" for t in BOX_TYPES for v in result.row.paper.get(t, [math.nan] * len(COLUMNS))
            ]
            lines.append("| " + " | ".join(paper).replace("nan", "-") + " |")
    return "\n".join(lines) + "\n"
