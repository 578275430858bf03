"""Training a PillarOD detector as a library call; ``tools/train.py`` is its command line.

    from pillar_od.config import load_config
    from pillar_od.training import train

    result = train(load_config("synthetic_tiny"), "runs/tiny")
    result.run_dir, result.step, result.evaluation.headline("VEHICLE", "bev")

A run directory holds ``config.yaml`` (the resolved config), ``last.pt`` (the checkpoint:
model, EMA, optimizer, scheduler, grad scaler, RNG states, step, schedule length, training
time; see :func:`checkpoint_content`), ``log.jsonl``, ``tensorboard/``, and after the final
evaluation ``metrics.json``, ``table.txt`` and ``bev_*.png``.

The module reads top to bottom in the order a run happens: processes and seeds, data (built
before the run directory, so a bad dataset leaves nothing behind), the run directory, the
model and its optimisation, then the loop (one step, its logging, the time budget, the
checkpoints, the stop decision), then the final evaluation.

Resuming is exact: with the same config a resumed run produces bitwise the weights of the
uninterrupted one, time budget included (the checkpoint carries the training time so far
and the fitted schedule; :class:`pillar_od.schedule.TimeBudget`). Ctrl-C (SIGINT) or SIGTERM
during a step is deferred to the end of that step, which is then checkpointed; a second
Ctrl-C stops at once.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset

from .checkpoint import capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint
from .config import Config, ConfigError, apply_overrides, config_from_dict, config_to_dict, save_config
from .configtools import merge_overrides
from .data.build import build_augmentation, build_dataset
from .data.frame import Batch, collate
from .data.prefetch import device_prefetch
from .data.sampling import EpochSampler, TrainingFrames
from .devices import autocast, autocast_dtype
from .distributed import (
    DistInfo,
    all_reduce_mean,
    broadcast_object,
    cleanup_distributed,
    convert_sync_batchnorm,
    init_distributed,
)
from .ema import ModelEMA, warn_if_too_short
from .evaluation import EvalResult, evaluate_detector
from .model import PillarOD, PointRange, output_grid
from .model.view_net import set_branch_norm_cat, set_fused_residual_norm
from .progress import Progress
from .schedule import TimeBudget, WarmupCosine
from .task import DetectionTask, build_task

Clock = Callable[[], float]


# ---- what a run returns, and what it resumes from ----


@dataclass
class TrainResult:
    """Attributes: ``run_dir``; ``step`` reached of ``total_steps`` (the schedule's length,
    fitted to the time budget where there is one); ``stopped``: why training ended ("end of
    training", "out of time", "stopped early", "interrupted"); ``signal``: the signal number
    that interrupted it, else None; ``evaluation``: the final evaluation on the main process
    (None elsewhere, when interrupted or with ``train.evaluate=false``)."""

    run_dir: Path
    step: int
    total_steps: int
    stopped: str
    signal: int | None = None
    evaluation: EvalResult | None = None

    @property
    def exit_code(self) -> int:
        """0, or 128 + the signal number for an interrupted run (130 for Ctrl-C)."""
        return 0 if self.signal is None else 128 + self.signal


@dataclass(frozen=True)
class Resume:
    """A checkpoint to continue from, read (and verified) once: its ``path`` and ``content``."""

    path: Path
    content: dict

    @classmethod
    def load(cls, path: str | Path) -> Resume:
        return cls(Path(path), load_checkpoint(path))

    def config(self, overrides: Sequence[str] = ()) -> Config:
        """The checkpoint's own config with ``"a.b=value"`` overrides applied."""
        config = config_from_dict(self.content["config"])
        return apply_overrides(config, merge_overrides(overrides)) if overrides else config


# ---- processes and data ----


def seed_everything(seed: int) -> None:
    """The same initial weights on every process, and reproducible global generators."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def ignore_interrupts_in_worker(worker_id: int) -> None:
    """DataLoader workers leave Ctrl-C to the main process (which defers it to the end of a
    step); a worker that took it would die and break the step being finished."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@dataclass
class TrainingData:
    train_set: Dataset
    val_set: Dataset
    sampler: EpochSampler
    loader: DataLoader
    steps_per_epoch: int


def build_split(cfg: Config, split: str) -> Dataset:
    """One split of the configured dataset; a dataset that cannot be built (a missing root, a
    malformed file) is a :class:`ConfigError` naming the dataset and split."""
    try:
        return build_dataset(cfg.data, split)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"data.dataset={cfg.data.dataset}, split {split!r}: {exc}") from exc


class TrainingCollate:
    """A DataLoader ``collate_fn`` for training: :func:`~pillar_od.data.frame.collate`, then,
    in the worker that made the batch, on the CPU:

    - ``crop``: the points the detector would drop removed, by the model's own predicate
      (:class:`~pillar_od.model.PointRange`), and ``Batch.points_in_range`` set, so the
      forward skips its crop and the read-back of the kept count (a host synchronisation
      per step: ``train.crop_in_loader``);
    - ``targets``: the task's targets in ``Batch.targets``, for a task whose targets do not
      depend on the forward (:meth:`~pillar_od.task.base.DetectionTask.targets_before_forward`;
      ``train.targets_in_loader``). They are assigned on the uncropped batch, as the step
      would: they read boxes only.

    The step moves both to its device with the batch. Picklable: the workers build the task
    and the range from the config."""

    def __init__(self, cfg: Config, targets: bool, crop: bool):
        if not (targets or crop):
            raise ValueError("TrainingCollate with neither targets nor crop is the plain collate: use that")
        self.cfg, self.targets, self.crop = cfg, targets, crop
        self.grid = output_grid(cfg.model)
        self._task: DetectionTask | None = None
        self._range: PointRange | None = None

    def __call__(self, frames) -> Batch:
        batch = collate(frames)
        if self.targets:
            if self._task is None:
                self._task = build_task(self.cfg)
            batch.targets = self._task.targets_before_forward(batch, self.grid)
        if self.crop:
            if self._range is None:
                self._range = PointRange.of(self.cfg.model)
            kept = torch.nonzero(self._range(batch.points)).squeeze(1)
            batch.points, batch.point_batch = batch.points[kept], batch.point_batch[kept]
            batch.points_in_range = True
        return batch

    def __getstate__(self):
        return {**self.__dict__, "_task": None, "_range": None}


def training_collate(cfg: Config) -> Callable[[list], Batch]:
    """The training loader's ``collate_fn``: :class:`TrainingCollate` where its workers have
    work to do (``data.num_workers > 0``, and ``train.targets_in_loader`` for a task whose
    targets do not depend on the forward, or ``train.crop_in_loader``); else the plain
    :func:`~pillar_od.data.frame.collate`, and the step does both on its device."""
    if cfg.data.num_workers == 0:
        return collate
    targets = cfg.train.targets_in_loader and build_task(cfg).targets_known_before_forward
    if not (targets or cfg.train.crop_in_loader):
        return collate
    return TrainingCollate(cfg, targets=targets, crop=cfg.train.crop_in_loader)


def build_data(cfg: Config, dist: DistInfo) -> TrainingData:
    """The splits and the training loader: (seed, epoch, index) decides every frame and its
    augmentation, whatever the number of workers and processes."""
    tc = cfg.train
    train_set, val_set = build_split(cfg, cfg.data.train_split), build_split(cfg, cfg.data.val_split)
    # torch's Dataset stub declares no __len__; every map-style dataset here has one.
    sampler = EpochSampler(len(train_set), tc.seed, dist.rank, dist.world_size)  # type: ignore[arg-type]
    workers = cfg.data.num_workers
    loader = DataLoader(
        TrainingFrames(train_set, build_augmentation(cfg.data.augment), tc.seed),
        batch_size=tc.batch_size,
        sampler=sampler,
        collate_fn=training_collate(cfg),
        num_workers=workers,
        persistent_workers=workers > 0,
        pin_memory=dist.device.type == "cuda",
        drop_last=True,
        worker_init_fn=ignore_interrupts_in_worker if workers > 0 else None,
    )
    steps_per_epoch = len(sampler) // tc.batch_size
    if steps_per_epoch == 0:
        raise ConfigError(f"train.batch_size {tc.batch_size} exceeds the {len(sampler)} training frames per process")
    return TrainingData(train_set, val_set, sampler, loader, steps_per_epoch)


# ---- the run directory ----


def fresh_run_dir(base: Path) -> Path:
    """``base``, or ``base-2``, ``base-3``... if ``base`` already holds a run."""
    candidate, n = base, 1
    while (candidate / "last.pt").exists() or (candidate / "config.yaml").exists():
        n += 1
        candidate = base.with_name(f"{base.name}-{n}")
    return candidate


def prepare_run_dir(cfg: Config, out_dir: str | Path | None, resume: Resume | None, dist: DistInfo) -> Path:
    """The checkpoint's directory when resuming (or ``out_dir``), else a fresh ``out_dir``
    (default ``runs/<name>``, never an old run's); writes ``config.yaml`` there."""
    if resume is not None:
        run_dir = Path(out_dir) if out_dir is not None else resume.path.parent
    else:
        base = Path(out_dir) if out_dir is not None else Path("runs") / cfg.name
        run_dir = fresh_run_dir(base) if dist.is_main else base
    if dist.distributed:
        run_dir = Path(broadcast_object(str(run_dir)))
    if dist.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, run_dir / "config.yaml")
    return run_dir


# ---- the model and its optimisation ----


class LossWatch:
    """Remembers, on the device, the first step whose loss was not finite, so that a step
    needs no host synchronisation to look at its loss. :meth:`check` raises for it. The loop
    checks every step on the CPU (where looking costs nothing), and on a GPU at every log
    line, before every checkpoint and evaluation and at the end: a run that diverges stops
    within ``train.log_every`` steps and never writes the diverged weights."""

    def __init__(self, device: torch.device):
        self.every_step = device.type == "cpu"
        self.first_bad = torch.full((), -1, dtype=torch.int64, device=device)
        self.first_value = torch.zeros((), dtype=torch.float32, device=device)

    def record(self, loss: torch.Tensor, step: int) -> None:
        new = ~torch.isfinite(loss.detach()) & (self.first_bad < 0)
        self.first_bad = torch.where(new, step, self.first_bad)
        self.first_value = torch.where(new, loss.detach().float(), self.first_value)
        if self.every_step:
            self.check()

    def check(self) -> None:
        step = int(self.first_bad)
        if step >= 0:
            raise RuntimeError(
                f"the loss is {float(self.first_value)} at step {step}; lower train.lr_peak or check the data"
            )


@dataclass
class TrainingState:
    """Everything a step changes and a checkpoint holds. ``trained`` is ``model`` itself or
    its DistributedDataParallel wrapper; ``schedule.total_steps`` is the fitted length."""

    model: PillarOD
    trained: torch.nn.Module
    ema: ModelEMA
    optimizer: torch.optim.Optimizer
    schedule: WarmupCosine
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    budget: TimeBudget
    task: DetectionTask
    loss_watch: LossWatch
    step: int = 0

    @property
    def total_steps(self) -> int:
        return self.schedule.total_steps


def configured_steps(cfg: Config, steps_per_epoch: int) -> int:
    return cfg.train.steps or cfg.train.epochs * steps_per_epoch


def build_state(cfg: Config, dist: DistInfo, steps_per_epoch: int, amp_dtype: torch.dtype | None) -> TrainingState:
    """A fresh model (from the seeded generator), its EMA, Adam, the warm-up + cosine
    schedule, the grad scaler (fp16 only) and the time budget."""
    tc, device = cfg.train, dist.device
    model = PillarOD(cfg.model)
    if dist.distributed:
        model = cast(PillarOD, convert_sync_batchnorm(model, device))  # converts the BatchNorms inside, in place
    model.channels_last = tc.channels_last
    set_branch_norm_cat(model, tc.branch_norm_cat)
    set_fused_residual_norm(model, tc.fused_residual_norm)
    # Module.to takes memory_format (torch's overloads for it omit the keyword).
    model = model.to(device, memory_format=torch.channels_last if tc.channels_last else torch.contiguous_format)  # type: ignore[call-overload]
    ema = ModelEMA(model, tc.ema_decay)
    if tc.compile:
        # After the EMA's copy: evaluation runs the average eagerly.
        model.compile_dense(**({} if tc.compile_mode == "default" else {"mode": tc.compile_mode}))
    if tc.compile_point_mlps:
        model.compile_point_mlps()
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = tc.cudnn_benchmark
    lr_start, lr_peak, lr_end = tc.learning_rates(dist.world_size)
    # The fused kernel on a GPU: one launch for every parameter's update instead of a few per
    # tensor. The CPU keeps torch's default implementation.
    optimizer = torch.optim.Adam(
        model.parameters(), lr=lr_peak, weight_decay=tc.weight_decay, fused=device.type == "cuda" or None
    )
    total = configured_steps(cfg, steps_per_epoch)
    warmup = tc.warmup_steps if tc.warmup_steps is not None else round(tc.warmup_epochs * steps_per_epoch)
    schedule = WarmupCosine(total, min(warmup, total - 1), lr_start, lr_peak, lr_end)
    if dist.is_main:
        warn_if_too_short(tc.ema_decay, total)
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16)
    max_seconds = tc.max_minutes * 60 if tc.max_minutes is not None else None
    budget = TimeBudget(max_seconds, total, tc.calibration_steps)
    trained = (
        DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
        if dist.distributed
        else model
    )
    return TrainingState(
        model,
        trained,
        ema,
        optimizer,
        schedule,
        schedule.scheduler(optimizer),
        scaler,
        budget,
        build_task(cfg),
        LossWatch(device),
    )


def restore_state(state: TrainingState, cfg: Config, content: dict) -> None:
    """Continues from a checkpoint. The fitted schedule and the budget's clock carry over
    unless ``--set`` changed the schedule's length (steps, epochs or batch size): then the
    configured length applies and the pace is measured afresh."""
    state.model.load_state_dict(content["model"])
    state.ema.load_state_dict(content["ema"])
    state.optimizer.load_state_dict(content["optimizer"])
    state.scheduler.load_state_dict(content["scheduler"])
    state.scaler.load_state_dict(content["scaler"])
    restore_rng_state(content["rng"])
    state.step = content["step"]
    if content.get("budget") is not None:
        state.budget.load_state_dict(content["budget"])
    saved, tc = content["config"]["train"], cfg.train
    if (saved["steps"], saved["epochs"], saved["batch_size"]) == (tc.steps, tc.epochs, tc.batch_size):
        state.schedule.total_steps = content["total_steps"]
    else:
        state.budget.restart_pace(state.step)


def checkpoint_content(cfg: Config, state: TrainingState, steps_per_epoch: int) -> dict:
    """What ``last.pt`` holds: enough to continue bitwise where the run stands."""
    return {
        "step": state.step,
        "epoch": state.step // steps_per_epoch,
        "total_steps": state.total_steps,
        "budget": state.budget.state_dict(),
        "config": config_to_dict(cfg),
        "model": state.model.state_dict(),
        "ema": state.ema.state_dict(),
        "optimizer": state.optimizer.state_dict(),
        "scheduler": state.scheduler.state_dict(),
        "scaler": state.scaler.state_dict(),
        "rng": capture_rng_state(),
    }


# ---- one step ----


def compute_loss(task: DetectionTask, output, batch, targets=None):
    """The detection loss of a batch (``LossTerms``: total, cls, reg, num_positives): the
    head's task assigns the targets (unless given: ``targets``, from
    :meth:`~pillar_od.task.base.DetectionTask.targets_before_forward`) and computes the loss
    (:mod:`pillar_od.task`)."""
    return task.loss(output, batch, targets)


def train_step(state: TrainingState, batch, cfg: Config, device: torch.device, amp_dtype: torch.dtype | None):
    """One optimisation step on ``batch`` (forward, loss, backward, clipping, Adam, the
    schedule, the EMA); returns the loss terms and the gradient norm before clipping."""
    batch = batch.to(device, non_blocking=True)
    # Made by the loader's workers (TrainingCollate), or here before the forward where
    # they can be: see DetectionTask.targets_before_forward.
    targets = batch.targets
    if targets is None:
        targets = state.task.targets_before_forward(batch, state.model.output_grid)
    with autocast(device, amp_dtype):
        # Cropped by the workers (TrainingCollate): no crop, and no read-back, in the forward.
        output = state.trained(batch.points, batch.point_batch, batch.batch_size, points_in_range=batch.points_in_range)
    loss = compute_loss(state.task, output, batch, targets)
    state.loss_watch.record(loss.total, state.step)
    state.optimizer.zero_grad(set_to_none=True)
    state.scaler.scale(loss.total).backward()
    state.scaler.unscale_(state.optimizer)  # clip the true gradients, not the fp16-scaled ones
    grad_norm = torch.nn.utils.clip_grad_norm_(state.model.parameters(), cfg.train.grad_clip_norm or math.inf)
    state.scaler.step(state.optimizer)
    state.scaler.update()
    state.scheduler.step()
    state.ema.update(state.model)
    state.step += 1
    return loss, grad_norm


# ---- logging ----


def open_tensorboard(path: Path, resumed_at: int = 0):
    """A SummaryWriter, or None with one warning when TensorBoard is not installed. A run
    resumed from step ``resumed_at`` purges the events logged after it (by the process that
    ran on past its last checkpoint): they are trained, and logged, again."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        warnings.warn(f"TensorBoard is not available ({exc}); logging to log.jsonl only", RuntimeWarning, stacklevel=2)
        return None
    return SummaryWriter(str(path), purge_step=resumed_at + 1 if resumed_at else None)


def _record_step(line: str) -> int | None:
    """The step of one ``log.jsonl`` line; None for a line that is not a whole record (the
    last one of a process killed while writing it)."""
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return None


def drop_records_after(path: Path, step: int) -> None:
    """Rewrites the JSONL log ``path`` without its records of steps after ``step`` (a run
    resumed from the checkpoint of ``step`` trains and logs those steps again, so a killed
    run's log would hold them twice) and without torn lines. Atomic: a crash leaves the old
    or the new file."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    kept = [line for line in lines if (s := _record_step(line)) is not None and s <= step and line.endswith("\n")]
    if len(kept) == len(lines):
        return
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(kept))
    os.replace(tmp, path)


class RunLog:
    """``log.jsonl``, TensorBoard and the console (a bar on a terminal, a plain line every
    ``train.log_every`` steps elsewhere); writes on the main process only, but every process
    calls :meth:`step` (the logged losses are averaged over processes)."""

    def __init__(self, cfg: Config, run_dir: Path, state: TrainingState, dist: DistInfo, interactive: bool | None):
        self.cfg, self.main, self.world_size = cfg, dist.is_main, dist.world_size
        self.writer = open_tensorboard(run_dir / "tensorboard", state.step) if self.main else None
        if self.main:
            drop_records_after(run_dir / "log.jsonl", state.step)
        # Open for the run's lifetime (appended every log_every steps); closed by close().
        self.file = open(run_dir / "log.jsonl", "a") if self.main else None  # noqa: SIM115
        self.progress = Progress(
            state.total_steps,
            cfg.name,
            initial=state.step,
            every=cfg.train.log_every,
            enabled=self.main,
            interactive=interactive,
        )
        self.window_start: float | None = None
        self.window_frames = 0

    def start(self, now: float) -> None:
        self.window_start, self.window_frames = now, 0

    def write(self, message: str) -> None:
        self.progress.write(message)

    def step(self, state: TrainingState, loss, grad_norm, frames: int, now: float, steps_per_epoch: int) -> None:
        """After a step: one JSONL record (and TensorBoard scalars) every ``log_every`` steps
        and at the end; ``now`` is the step's clock reading."""
        self.window_frames += frames * self.world_size
        step = state.step
        if not (step % self.cfg.train.log_every == 0 or step == state.total_steps):
            self.progress.update(1)
            return
        state.loss_watch.check()  # this line synchronises anyway
        terms = [loss.total.detach(), loss.cls, loss.reg] + ([] if loss.iou is None else [loss.iou])
        values = all_reduce_mean(torch.stack(terms).float()).tolist()
        assert self.window_start is not None, "RunLog.start() comes before step()"
        record = {
            "step": step,
            "epoch": step / steps_per_epoch,
            "loss": values[0],
            "cls": values[1],
            "reg": values[2],
            **({"iou": values[3]} if loss.iou is not None else {}),
            "positives": loss.num_positives,
            "lr": state.optimizer.param_groups[0]["lr"],
            "grad_norm": float(grad_norm),
            "frames_per_s": self.window_frames / max(now - self.window_start, 1e-9),
            "time_s": state.budget.elapsed_s,
        }
        self.start(now)
        self.progress.update(
            1,
            {"loss": f"{record['loss']:.3f}", "lr": f"{record['lr']:.2e}", "frames/s": f"{record['frames_per_s']:.1f}"},
        )
        if self.main:
            assert self.file is not None  # opened on the main process
            self.file.write(json.dumps(record) + "\n")
            self.file.flush()
            if self.writer is not None:
                for key in ("loss", "cls", "reg", "lr", "grad_norm", "frames_per_s"):
                    self.writer.add_scalar(f"train/{key}", record[key], step)

    def evaluation(self, result: EvalResult, step: int) -> None:
        self.write(f"validation at step {step} (EMA weights):\n{result.table}")
        if self.writer is not None:
            for box_type, metrics in result.metrics.items():
                for name, values in metrics.items():
                    if name.startswith("OBJECT_TYPE"):
                        self.writer.add_scalar(f"val_{box_type}/{name}_AP", values["AP"], step)

    def close(self) -> None:
        self.progress.close()
        if self.file is not None:
            self.file.close()
        if self.writer is not None:
            self.writer.close()


# ---- interrupts ----


class DeferredInterrupt:
    """While active, SIGINT (Ctrl-C) and SIGTERM (a preemption notice) only set
    :attr:`signal`; the loop looks at it after each step. A second SIGINT raises
    KeyboardInterrupt at once. Signal handlers exist only in the main thread: elsewhere this
    does nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signal: int | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        if self.signal == signal.SIGINT and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = signum

    def __enter__(self) -> DeferredInterrupt:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}


# ---- the loop ----


@dataclass
class Run:
    """What the loop works with: the config, the processes, the data, the state, the run
    directory and its log, and the clock (seconds; injectable so tests do not depend on speed)."""

    cfg: Config
    dist: DistInfo
    data: TrainingData
    state: TrainingState
    run_dir: Path
    log: RunLog
    amp_dtype: torch.dtype | None
    clock: Clock

    def save(self, reason: str) -> None:
        self.state.loss_watch.check()  # never a checkpoint of diverged weights
        if self.dist.is_main:
            path = save_checkpoint(
                self.run_dir / "last.pt", checkpoint_content(self.cfg, self.state, self.data.steps_per_epoch)
            )
            self.log.write(f"checkpoint {path} at step {self.state.step} ({reason})")

    def evaluate(self, final: bool) -> EvalResult | None:
        """Validation of the EMA weights on the main process; the others wait."""
        self.state.loss_watch.check()
        result = None
        if self.dist.is_main:
            tc = self.cfg.train
            result = evaluate_detector(
                self.state.ema.module,
                self.data.val_set,
                self.cfg,
                self.dist.device,
                out_dir=self.run_dir,
                pictures=tc.val_pictures if final else 0,
                batch_size=tc.batch_size,
                num_workers=self.cfg.data.num_workers,
                amp_dtype=self.amp_dtype,
                step=self.state.step,
                progress=True,
                breakdown=final,
            )
            self.log.evaluation(result, self.state.step)
        if self.dist.distributed:
            torch.distributed.barrier()
        return result


def refit_schedule(run: Run) -> None:
    """Fits the schedule's length to the time budget when a refit is due (see TimeBudget);
    every process takes the main process's length."""
    state, tc = run.state, run.cfg.train
    if not state.budget.refit_due(state.step):
        return
    fits = max(int(broadcast_object(state.budget.fit(state.step))), state.step)
    if fits == state.total_steps:
        return
    if abs(fits - state.total_steps) > 0.02 * state.total_steps:
        pace = (state.budget.elapsed_s - state.budget.pace_anchor[0]) / max(state.step - state.budget.pace_anchor[1], 1)
        run.log.write(
            f"{pace:.3f} s per step: the schedule now ends at step {fits} to fit train.max_minutes={tc.max_minutes}"
        )
    state.schedule.total_steps = fits
    run.log.progress.set_total(fits)


def after_step(run: Run) -> None:
    """The step's bookkeeping in an order a resumed run repeats: the schedule is fitted and
    a periodic evaluation done before a periodic checkpoint, so the checkpoint holds their effects."""
    state, tc, spe = run.state, run.cfg.train, run.data.steps_per_epoch
    refit_schedule(run)
    if state.step >= state.total_steps:
        return
    if tc.eval_every_epochs and state.step % spe == 0 and (state.step // spe) % tc.eval_every_epochs == 0:
        run.evaluate(final=False)
        state.model.train()
    if state.step % tc.checkpoint_every == 0:
        run.save("periodic")


def stop_reason(run: Run, interrupt: DeferredInterrupt, stop_at_step: int | None) -> str | None:
    """Why training stops after this step, if it does; every process decides the same
    (an interrupt or the budget's end on any process stops them all)."""
    state = run.state
    interrupted, out_of_time = interrupt.signal is not None, state.budget.out_of_time()
    if run.dist.distributed:
        flags = torch.tensor([float(interrupted), float(out_of_time)], device=run.dist.device)
        interrupted, out_of_time = (bool(f > 0) for f in all_reduce_mean(flags).tolist())
    if interrupted:
        interrupt.signal = interrupt.signal or signal.SIGINT  # the same exit status on every process
        return "interrupted"
    if state.step >= state.total_steps:
        return "end of training"
    if out_of_time:
        return "out of time"
    if stop_at_step is not None and state.step >= stop_at_step:
        return "stopped early"
    return None


def train_loop(run: Run, interrupt: DeferredInterrupt, stop_at_step: int | None) -> str:
    """Trains until the schedule ends or something stops it; returns why it stopped. The
    clock is read once when the loop starts and once at the end of every step."""
    state, tc, spe = run.state, run.cfg.train, run.data.steps_per_epoch
    state.model.train()
    last = run.clock()
    run.log.start(last)
    while state.step < state.total_steps:
        epoch, offset = divmod(state.step, spe)
        run.data.sampler.set_epoch(epoch, start=offset * tc.batch_size)
        # Each batch is copied to the device while the step before it computes.
        for batch in device_prefetch(run.data.loader, run.dist.device):
            loss, grad_norm = train_step(state, batch, run.cfg, run.dist.device, run.amp_dtype)
            now = run.clock()
            state.budget.record(state.step, now - last)
            last = now
            run.log.step(state, loss, grad_norm, batch.batch_size, now, spe)
            after_step(run)
            reason = stop_reason(run, interrupt, stop_at_step)
            if reason is not None:
                return reason
    return "end of training"


# ---- the whole run ----


def start_run(
    cfg: Config, out_dir, resume: Resume | None, dist: DistInfo, interactive: bool | None, clock: Clock
) -> Run:
    """Seeds, data, run directory, model and optimisation (from the checkpoint when
    resuming), log: everything before the first step."""
    tc = cfg.train
    if dist.device.type == "cpu" and tc.cpu_threads:
        torch.set_num_threads(tc.cpu_threads)
    amp_dtype = autocast_dtype(tc.amp, dist.device)
    seed_everything(tc.seed)
    data = build_data(cfg, dist)
    run_dir = prepare_run_dir(cfg, out_dir, resume, dist)
    state = build_state(cfg, dist, data.steps_per_epoch, amp_dtype)
    if resume is not None:
        restore_state(state, cfg, resume.content)
    run = Run(cfg, dist, data, state, run_dir, RunLog(cfg, run_dir, state, dist, interactive), amp_dtype, clock)
    tc, schedule = cfg.train, state.schedule
    scaled = (
        ""
        if tc.lr_scaling == "none"
        else f" ({tc.lr_scaling} scaling from a batch of {tc.lr_reference_batch} to {tc.batch_size * dist.world_size})"
    )
    run.log.write(
        f"run directory {run_dir}; device {dist.device}; autocast {amp_dtype or 'off'}; {dist.world_size} process(es); "
        f"learning rate {schedule.lr_start:.3g} -> {schedule.lr_peak:.3g} -> {schedule.lr_end:.3g}{scaled}"
    )
    if resume is not None:
        run.log.write(f"resumed from {resume.path} at step {state.step}")
    return run


def finish_run(run: Run, stopped: str, interrupt: DeferredInterrupt) -> TrainResult:
    """The last checkpoint, then (unless interrupted) the final evaluation and its summary."""
    state = run.state
    run.save(stopped)
    run.log.write(
        f"trained to step {state.step} of {state.total_steps} in {state.budget.elapsed_s / 60:.1f} min of training"
    )
    result = TrainResult(run.run_dir, state.step, state.total_steps, stopped, signal=interrupt.signal)
    if stopped != "interrupted" and run.cfg.train.evaluate:
        result.evaluation = run.evaluate(final=True)
    if result.evaluation is not None:
        summary = ", ".join(
            f"{n} LEVEL_1 BEV AP {result.evaluation.headline(n, 'bev'):.3f} / 3D AP {result.evaluation.headline(n, '3d'):.3f}"
            for n in (c.name.upper() for c in run.cfg.model.classes)
        )
        run.log.write(f"{summary}; written to {run.run_dir}")
    return result


def train(
    config: Config,
    out_dir: str | Path | None = None,
    *,
    resume: Resume | str | Path | None = None,
    device: str = "auto",
    stop_at_step: int | None = None,
    interactive: bool | None = None,
    clock: Clock = time.monotonic,
) -> TrainResult:
    """Trains ``config`` (under torchrun: on every process), then evaluates its EMA weights.

    Args:
        config: the resolved config; when resuming, the checkpoint's (``Resume.config``),
            possibly with overrides.
        out_dir: the run directory (default ``runs/<config.name>``); a fresh run never
            reuses one holding a run but takes ``<out_dir>-2``, ``-3``...; a resumed run
            defaults to the checkpoint's directory.
        resume: a checkpoint (path, or :class:`Resume` to read it only once) to continue from.
        device: "auto" (CUDA when available), "cpu" or "cuda".
        stop_at_step: stop after this step with a checkpoint, as if interrupted (the
            schedule still counts ``train.steps``).
        interactive: a progress bar (True) or plain lines (False); None: a bar when
            standard error is a terminal.
        clock: seconds for the training time and budget (tests inject a fake one).

    Raises:
        ConfigError: the config, its dataset or the checkpoint does not fit.
        CheckpointError: the checkpoint is missing or corrupt.
        KeyboardInterrupt: Ctrl-C pressed twice (the last periodic checkpoint remains).
    """
    if resume is not None and not isinstance(resume, Resume):
        resume = Resume.load(resume)
    owns_group = not torch.distributed.is_initialized()
    dist = init_distributed(device)
    try:
        run = start_run(config, out_dir, resume, dist, interactive, clock)
        try:
            with DeferredInterrupt() as interrupt:
                stopped = train_loop(run, interrupt, stop_at_step)
            result = finish_run(run, stopped, interrupt)
            if dist.distributed:
                # Every process leaves together, after the main one has written the last
                # checkpoint: one that tore its process group down while the other was
                # still writing aborted once in gloo's teardown (SIGABRT, "terminate called
                # without an active exception"; CI, 2026-12-15).
                torch.distributed.barrier()
            return result
        finally:
            run.log.close()
    finally:
        if owns_group:
            cleanup_distributed()
