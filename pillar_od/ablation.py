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

Two things keep a table's device time down:

- **One frame cache.** Every run of a synthetic preset reads its frames from one disk cache
  (``<out>/frames``, :func:`frame_cache_overrides`), filled once by :func:`prepare_frames`
  with every CPU core before the runs start, instead of each run's loader workers
  generating every frame again every epoch beside the other runs.
- **No run twice.** A run's identity is its resolved configuration and seed
  (:meth:`Run.key`). A row that equals a row of another table (table 6's "Bilinear" is
  table 3's "Pillar-based", table 1's "Ours" and table 5's "BEV + CYV") takes over that
  run's finished metrics (``same_as.txt`` says from where) instead of training again.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import torch

from .config import config_to_dict, load_config
from .configtools import ConfigError, named_yaml, read_yaml
from .data.synthetic.cache import FrameCache
from .data.synthetic.generate import generate_frame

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


# Config fields added after GPU runs were recorded, each with the value that trains what the
# code did before the field existed: at that value they are left out of a run's key, so that
# finished runs keep their identity (and are still adopted across tables) when a field is
# added. A field whose default changes what is trained must not be listed.
KEY_NEUTRAL_DEFAULTS: dict[tuple[str, str], object] = {
    ("loss", "center_region"): 1.0,
    ("train", "compile_mode"): "default",
    ("train", "compile_point_mlps"): False,
    # Where the targets are assigned, not what they are: the same either way.
    ("train", "targets_in_loader"): True,
    ("train", "crop_in_loader"): True,
    # How the view CNNs' branch batch norms are computed, not what: off is the old path.
    ("train", "branch_norm_cat"): False,
    ("train", "fused_residual_norm"): False,
}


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

    def key(self, preset: str, shared: tuple[str, ...] = ()) -> str:
        """A digest of the run's resolved configuration (``preset`` + the row's overrides +
        ``shared``, the overrides every run of the invocation gets that change what is
        trained) and seed: two runs with the same key train the same thing."""
        config = config_to_dict(load_config(preset, [*self.row.overrides, *shared, f"train.seed={self.seed}"]))
        config.pop("name", None)
        # Where the frame cache lives changes nothing that is trained (frames are keyed by
        # their generator's settings inside it), and it differs between machines: a run
        # finished on one GPU machine is then still found by the next one's.
        config["data"]["synthetic"].pop("cache_dir", None)
        for (section, name), neutral in KEY_NEUTRAL_DEFAULTS.items():
            if config[section].get(name) == neutral:
                del config[section][name]
        text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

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


def frame_cache_overrides(preset: str, out_dir: Path) -> tuple[str, ...]:
    """``data.synthetic.cache_dir=<out_dir>/frames`` when ``preset`` trains on synthetic
    frames and names no cache of its own; nothing otherwise. Frames are keyed by their
    generator settings inside the cache, so rows that change the data never share frames."""
    data = load_config(preset).data
    if data.dataset != "synthetic" or data.synthetic.cache_dir:
        return ()
    return (f"data.synthetic.cache_dir={Path(out_dir).resolve() / 'frames'}",)


THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _one_thread() -> None:
    torch.set_num_threads(1)


def _cache_frames(job: tuple) -> int:
    """Generates and caches frames ``indices`` of ``split`` (one worker's share)."""
    config, split, indices = job
    assert config.cache_dir, "prepare_frames passes cached configurations only"
    cache = FrameCache(config.cache_dir, config.cache_key())
    for index in indices:
        if not cache.path(split, index).is_file():
            cache.save(split, index, generate_frame(config, split, index))
    return len(indices)


def prepare_frames(runs: list[Run], preset: str, shared: tuple[str, ...], workers: int | None = None) -> int:
    """Fills the frame cache of every distinct synthetic dataset the unfinished ``runs`` train
    and evaluate on, ``workers`` processes at once (default: every CPU core, at most 16), so that the
    runs read frames instead of generating them. Returns how many frames were missing."""
    configs = {}
    for run in runs:
        if run.finished:
            continue
        data = load_config(preset, [*run.row.overrides, *shared]).data
        if data.dataset == "synthetic" and data.synthetic.cache_dir:
            configs[data.synthetic.cache_key()] = data.synthetic
    jobs = []
    # Each worker is a fresh interpreter with torch (a few hundred MB): at most 16 by default.
    workers = workers or min(os.cpu_count() or 1, 16)
    for config in configs.values():
        assert config.cache_dir  # only cached datasets were collected
        cache = FrameCache(config.cache_dir, config.cache_key())
        for split in ("train", "val"):
            missing = [i for i in range(config.num_frames(split)) if not cache.path(split, i).is_file()]
            jobs += [(config, split, missing[k::workers]) for k in range(workers) if missing[k::workers]]
    if not jobs:
        return 0
    started = time.monotonic()
    if workers == 1:
        count = sum(map(_cache_frames, jobs))
    else:
        # spawn, not fork: a fork of a process with running threads (torch's) can deadlock.
        # One thread per worker: 16 workers of 16 threads each on 16 cores took 186 s for
        # 900 Waymo-like frames on the H100 machine (oversubscribed), instead of seconds.
        # The thread pools read these when the child imports numpy and torch.
        context = multiprocessing.get_context("spawn")
        pool_size = min(workers, len(jobs))
        saved = {name: os.environ.get(name) for name in THREAD_VARIABLES}
        os.environ.update(dict.fromkeys(THREAD_VARIABLES, "1"))
        try:
            with ProcessPoolExecutor(max_workers=pool_size, mp_context=context, initializer=_one_thread) as pool:
                count = sum(pool.map(_cache_frames, jobs))
        finally:
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value
    print(f"cached {count} synthetic frames in {time.monotonic() - started:.0f} s", flush=True)
    return count


def _finished_by_key(root: Path) -> dict[str, Path]:
    """``{key: run directory}`` of every finished run under ``root`` (all tables)."""
    found: dict[str, Path] = {}
    for key_file in sorted(Path(root).glob("*/*/seed*/key.txt")):
        if (key_file.parent / "metrics.json").is_file():
            found.setdefault(key_file.read_text().strip(), key_file.parent)
    return found


def _adopt(run: Run, source: Path, key: str) -> None:
    """Gives ``run`` the metrics of the finished run ``source`` of the same configuration."""
    run.directory.mkdir(parents=True, exist_ok=True)
    (run.directory / "key.txt").write_text(key + "\n")
    (run.directory / "same_as.txt").write_text(f"{source}\n")
    shutil.copyfile(source / "metrics.json", run.directory / "metrics.json")


def execute(
    runs: list[Run],
    preset: str,
    parallel: int = 1,
    extra: tuple[str, ...] = (),
    device: str = "auto",
    threads_per_run: int | None = None,
    poll_s: float = 2.0,
    shared: tuple[str, ...] = (),
    root: Path | None = None,
) -> dict[Path, int]:
    """Runs the unfinished ``runs``, ``parallel`` at a time, each logging to
    ``<run>/train.log``. Returns each started run's exit code (0: finished or stopped with a
    checkpoint; a run stopped by its time budget is resumed by the next call).

    ``shared`` are overrides every fresh run gets that change what it trains (the frame
    cache); ``extra`` are per-invocation ones that do not (the time budget). A run whose
    :meth:`Run.key` matches a finished run under ``root`` (every table's runs) adopts its
    metrics; two pending runs of one key train once."""
    keys = {r.directory: r.key(preset, shared) for r in runs}
    finished = _finished_by_key(root) if root is not None else {}
    for run in runs:
        if run.finished and not (run.directory / "key.txt").is_file():
            (run.directory / "key.txt").write_text(keys[run.directory] + "\n")
        if run.finished:
            finished.setdefault(keys[run.directory], run.directory)
    pending = [r for r in runs if not r.finished]
    active: list[tuple[Run, subprocess.Popen, TextIO]] = []
    codes: dict[Path, int] = {}
    env = dict(os.environ)
    if threads_per_run:
        env["OMP_NUM_THREADS"] = str(threads_per_run)
    while pending or active:
        while pending and len(active) < parallel:
            training = {keys[r.directory] for r, _, _ in active}
            ready = [r for r in pending if keys[r.directory] not in training]
            if not ready:
                break  # the rest wait for a run of their own configuration to finish
            run = ready[0]
            pending.remove(run)
            key = keys[run.directory]
            if key in finished:
                _adopt(run, finished[key], key)
                print(f"same as {finished[key]}: {run.row.name} seed {run.seed}", flush=True)
                continue
            run.directory.mkdir(parents=True, exist_ok=True)
            (run.directory / "key.txt").write_text(key + "\n")
            # Stays open while the run's subprocess writes to it; closed when the run ends below.
            log: TextIO = open(run.directory / "train.log", "a")  # noqa: SIM115
            command = run.command(preset, shared + extra, device)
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
            if run.finished:
                finished.setdefault(keys[run.directory], run.directory)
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
