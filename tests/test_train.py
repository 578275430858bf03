"""Training (pillar_od.training and tools/train.py): exact resume, with and without a time
budget, after a kill or a Ctrl-C; the budget fitting the schedule; run directories; logs."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import torch

from pillar_od import training
from pillar_od.checkpoint import load_checkpoint
from pillar_od.config import load_config

from .operators import FROM_HOST, OperatorLog
from .tools import FAST_RUN, load_tool

train = load_tool("train")
REPO = Path(__file__).resolve().parents[1]


def losses(run_dir):
    return {
        r["step"]: (r["loss"], r["cls"], r["reg"])
        for r in map(json.loads, (run_dir / "log.jsonl").read_text().splitlines())
    }


def fake_clock(seconds_per_call: float):
    """A clock advancing by the same amount at every reading: the loop reads it once per
    step, so training time is a function of the step alone, whatever the machine's speed."""
    calls = itertools.count()
    return lambda: next(calls) * seconds_per_call


def assert_same_weights(a: dict, b: dict) -> None:
    for key in ("model", "ema"):
        assert a[key].keys() == b[key].keys()
        for name, value in a[key].items():
            assert torch.equal(value, b[key][name]), f"{key}.{name} differs after resuming"


def test_resumed_run_matches_an_uninterrupted_one(tmp_path):
    # One DataLoader worker and the full augmentation: the data order and every random
    # draw must come from (seed, epoch, index), not from process state.
    common = FAST_RUN + ["data.num_workers=1", "data.augment.scale=[0.95, 1.05]"]
    settings = [a for s in common for a in ("--set", s)]
    assert train.main(["--out", str(tmp_path / "whole"), *settings]) == 0
    assert train.main(["--out", str(tmp_path / "part"), "--stop-at-step", "2", *settings]) == 0
    assert load_checkpoint(tmp_path / "part" / "last.pt")["step"] == 2
    assert train.main(["--resume", str(tmp_path / "part" / "last.pt")]) == 0

    whole, resumed = losses(tmp_path / "whole"), losses(tmp_path / "part")
    assert sorted(whole) == sorted(resumed) == [1, 2, 3, 4]  # 6 frames, batch 2: crosses an epoch
    assert whole == resumed
    a = load_checkpoint(tmp_path / "whole" / "last.pt")
    b = load_checkpoint(tmp_path / "part" / "last.pt")
    assert a["step"] == b["step"] == 4
    assert_same_weights(a, b)
    assert a["optimizer"]["state"].keys() == b["optimizer"]["state"].keys()


def test_a_fresh_run_never_overwrites_an_old_one(tmp_path):
    settings = [a for s in FAST_RUN + ["train.steps=1", "data.num_workers=0"] for a in ("--set", s)]
    assert train.main(["--out", str(tmp_path / "run"), *settings]) == 0
    assert train.main(["--out", str(tmp_path / "run"), *settings]) == 0
    assert (tmp_path / "run" / "last.pt").exists() and (tmp_path / "run-2" / "last.pt").exists()


# A 5,000-step schedule under a 6 s budget, its pace measured over 10 steps.
PACED_RUN = FAST_RUN + [
    "train.steps=5000",
    "train.max_minutes=0.1",
    "train.calibration_steps=10",
    "data.num_workers=0",
    "train.log_every=10",
]


def test_time_budget_shortens_the_schedule_to_fit(tmp_path):
    """With train.max_minutes the run measures its pace and shortens the cosine schedule so
    that it still ends (near lr_end) within the budget, instead of stopping at a high lr."""
    cfg = load_config("synthetic_tiny", PACED_RUN)
    result = training.train(cfg, tmp_path / "run", clock=fake_clock(0.1))
    # Fitted at step 10 (10 x 0.1 s so far, the pace measured from step 2: 0.1 s a step):
    # 10 + int(0.97 x (6 s - 1 s) / 0.1 s) = 58 steps; the next refit (step 250) never comes.
    assert result.total_steps == result.step == 58 and result.stopped == "end of training"
    state = load_checkpoint(tmp_path / "run" / "last.pt")
    assert state["total_steps"] == 58
    assert state["budget"]["elapsed_s"] == pytest.approx(58 * 0.1)
    records = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert records[-1]["step"] == 58 and records[-1]["time_s"] == pytest.approx(5.8)
    assert records[-1]["lr"] < 0.1 * 3e-3


def test_the_budget_stops_a_run_whose_pace_falls(tmp_path):
    """Steps slower than the fitted pace: the budget runs out before the schedule ends, and
    the run stops there with a checkpoint (and is still evaluated)."""
    calls = itertools.count()
    clock = lambda: (lambda k: k * 0.05 if k <= 12 else 0.6 + (k - 12) * 1.0)(next(calls))  # noqa: E731
    cfg = load_config("synthetic_tiny", PACED_RUN)
    result = training.train(cfg, tmp_path / "run", clock=clock)
    assert result.stopped == "out of time"
    assert result.step == 18 < result.total_steps  # 0.6 s at step 12, then 1 s a step: past 6 s at step 18
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 18


# Budget runs for the resume tests: 40 configured steps, 30 s of budget at 1 s a step (the
# fake clock), fitted to 29 steps at step 10 (and again at step 20); checkpoints every 8 steps.
BUDGET_RUN = FAST_RUN + [
    "train.steps=40",
    "train.max_minutes=0.5",
    "train.calibration_steps=10",
    "train.checkpoint_every=8",
    "train.log_every=4",
    "data.num_workers=1",
]

KILLED_RUN_SCRIPT = """
import itertools, sys, time
from pillar_od import training
from pillar_od.config import load_config

real_save = training.save_checkpoint
saved = []
def save_and_note(path, content):
    real_save(path, content)
    saved.append(content["step"])
training.save_checkpoint = save_and_note
calls = itertools.count()
def clock():
    k = next(calls)
    if saved and k == saved[0] + 5:  # five steps after the first checkpoint: wait to be killed
        print("KILL ME", flush=True)
        time.sleep(600)
    return float(k)
training.train(load_config("synthetic_tiny", sys.argv[2:]), sys.argv[1], clock=clock)
"""


@pytest.fixture(scope="module")
def uninterrupted_budget_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("budget") / "whole"
    result = training.train(load_config("synthetic_tiny", BUDGET_RUN), out, clock=fake_clock(1.0))
    assert (result.step, result.total_steps, result.stopped) == (29, 29, "end of training")
    return load_checkpoint(result.run_dir / "last.pt")


def test_a_killed_run_resumed_under_the_time_budget_ends_bitwise_like_the_whole_run(tmp_path, uninterrupted_budget_run):
    script = tmp_path / "killed_run.py"
    script.write_text(KILLED_RUN_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path / "part"), *BUDGET_RUN],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    watchdog = threading.Timer(240, process.kill)
    watchdog.start()
    try:
        output = []
        for line in process.stdout:
            output.append(line)
            if "KILL ME" in line:
                process.send_signal(signal.SIGKILL)
                break
        assert process.wait() == -signal.SIGKILL, "".join(output[-40:])
    finally:
        watchdog.cancel()
        process.kill()
        process.stdout.close()
    left = load_checkpoint(tmp_path / "part" / "last.pt")
    assert left["step"] == 8 and left["budget"]["elapsed_s"] == 8.0
    assert max(losses(tmp_path / "part")) == 12  # steps 9 to 12 were lost with the process

    resume = training.Resume.load(tmp_path / "part" / "last.pt")
    result = training.train(resume.config(), resume=resume, clock=fake_clock(1.0))
    assert result.run_dir == tmp_path / "part"
    # The clock went on from 8 s, so the refits at steps 10 and 20 fitted the same 29 steps
    # (a clock restarted at the resume would have fitted 37 at step 18).
    final = load_checkpoint(tmp_path / "part" / "last.pt")
    whole = uninterrupted_budget_run
    assert (final["step"], final["total_steps"]) == (whole["step"], whole["total_steps"]) == (29, 29)
    assert final["budget"] == whole["budget"]
    assert_same_weights(whole, final)
    # Steps 9 to 12 trained twice but are logged once, as the resumed run trained them.
    steps = [json.loads(line)["step"] for line in (tmp_path / "part" / "log.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 29


def test_resuming_drops_the_log_records_after_the_checkpoint_and_a_torn_last_line(tmp_path):
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps({"step": s, "loss": 1.0}) + "\n" for s in (4, 8, 12)) + '{"step": 16, "lo')
    training.drop_records_after(log, 8)
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [4, 8]
    training.drop_records_after(log, 8)  # nothing left to drop: unchanged
    assert log.read_text().count("\n") == 2


def test_ctrl_c_within_a_step_ends_that_step_with_a_checkpoint_and_resumes_exactly(
    tmp_path, monkeypatch, uninterrupted_budget_run
):
    real_loss, calls = training.compute_loss, itertools.count(1)

    def loss_then_ctrl_c(task, output, batch, targets=None):
        loss = real_loss(task, output, batch, targets)
        if next(calls) == 13:  # step 13, between the forward and the backward pass
            os.kill(os.getpid(), signal.SIGINT)
        return loss

    monkeypatch.setattr(training, "compute_loss", loss_then_ctrl_c)
    # What was installed before (Python's default_int_handler, or SIG_IGN in a process started
    # in the background of a non-interactive shell).
    before = signal.getsignal(signal.SIGINT)
    result = training.train(load_config("synthetic_tiny", BUDGET_RUN), tmp_path / "run", clock=fake_clock(1.0))
    assert (result.stopped, result.step, result.exit_code, result.evaluation) == ("interrupted", 13, 130, None)
    assert signal.getsignal(signal.SIGINT) is before  # the handler is put back
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 13
    monkeypatch.setattr(training, "compute_loss", real_loss)

    resume = training.Resume.load(tmp_path / "run" / "last.pt")
    assert training.train(resume.config(), resume=resume, clock=fake_clock(1.0)).exit_code == 0
    assert_same_weights(uninterrupted_budget_run, load_checkpoint(tmp_path / "run" / "last.pt"))


def test_a_bad_dataset_root_is_one_line_and_leaves_no_run_directory(tmp_path):
    command = [
        sys.executable,
        str(REPO / "tools" / "train.py"),
        "--config",
        "kitti_car",
        "--out",
        str(tmp_path / "run"),
        "--set",
        f"data.kitti.roots=[{tmp_path / 'missing'}]",
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: data.dataset=kitti") and "missing" in lines[0], done.stderr
    assert not list(tmp_path.glob("run*"))


def test_logs_without_a_terminal_are_plain_lines(tmp_path, capsys):
    cfg = load_config(
        "synthetic_tiny",
        FAST_RUN
        + [
            "train.steps=9",
            "train.log_every=3",
            "data.num_workers=0",
            "train.evaluate=true",
            "train.val_pictures=0",
            "train.batch_size=1",
        ],
    )
    training.train(cfg, tmp_path / "run")  # under pytest standard error is not a terminal
    out, err = capsys.readouterr()
    assert "\r" not in out + err
    lines = [line for line in out.splitlines() if line.startswith("synthetic_tiny step ")]
    assert [line.split()[2] for line in lines] == ["3/9", "6/9", "9/9"]
    assert all(" loss " in line and " lr " in line and " frames/s " in line for line in lines)
    assert "ETA" in lines[0] and "ETA" not in lines[-1]
    evaluation = [line.split()[2] for line in out.splitlines() if line.startswith("evaluation batch ")]
    assert evaluation == ["1/2", "2/2"]  # the two validation frames, one a batch


def test_missing_tensorboard_warns_and_training_goes_on(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import now raises ImportError
    with pytest.warns(RuntimeWarning, match="TensorBoard is not available"):
        assert training.open_tensorboard(tmp_path) is None
    settings = [a for s in FAST_RUN + ["train.steps=1", "data.num_workers=0"] for a in ("--set", s)]
    with pytest.warns(RuntimeWarning, match="TensorBoard is not available"):
        assert train.main(["--out", str(tmp_path / "run"), *settings]) == 0
    assert (tmp_path / "run" / "log.jsonl").read_text().count("\n") == 1


def test_deferred_interrupts_wait_for_the_loop_and_a_second_ctrl_c_stops_at_once():
    before, before_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with training.DeferredInterrupt() as interrupt:
        os.kill(os.getpid(), signal.SIGTERM)  # a preemption notice: noted, not raised
        assert interrupt.signal == signal.SIGTERM
        os.kill(os.getpid(), signal.SIGINT)
        assert interrupt.signal == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)  # pressed twice: stop now
    assert signal.getsignal(signal.SIGTERM) is before and signal.getsignal(signal.SIGINT) is before_int
    assert training.TrainResult(Path("."), 1, 2, "interrupted", signal=signal.SIGTERM).exit_code == 143


@pytest.mark.parametrize("every_step", [True, False], ids=["cpu_check", "deferred_gpu_check"])
def test_a_diverged_loss_stops_the_run_and_no_checkpoint_holds_it(tmp_path, monkeypatch, every_step):
    """The loss turns NaN at step 2 (index from 0). On the CPU the step raises at once; the
    GPU's deferred check (no host sync per step) raises at the next log line or checkpoint,
    here with log lines every 3 steps and checkpoints every 2: the last checkpoint is step 2's,
    written before the diverged step."""
    real_loss = training.compute_loss
    real_init = training.LossWatch.__init__

    calls = itertools.count()

    def diverging(task, output, batch, targets=None):
        loss = real_loss(task, output, batch, targets)
        return loss if next(calls) != 2 else type(loss)(**{**vars(loss), "total": loss.total * float("nan")})

    def watch_init(self, device):
        real_init(self, device)
        self.every_step = every_step

    monkeypatch.setattr(training, "compute_loss", diverging)
    monkeypatch.setattr(training.LossWatch, "__init__", watch_init)
    cfg = load_config(None, [*FAST_RUN, "train.steps=8", "train.log_every=3", "train.checkpoint_every=2"])
    with pytest.raises(RuntimeError, match="the loss is nan at step 2; lower train.lr_peak"):
        training.train(cfg, tmp_path / "run", device="cpu")
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 2


@pytest.mark.parametrize("head", ["pillar", "anchor", "point"])
def test_a_training_step_builds_no_tensor_from_host_data(head):
    """After the first step (which fills the per-device caches of constants), a step creates
    no tensor from Python data (``aten::lift_fresh``): on a GPU each would be a host-to-device
    copy that stalls the host until the GPU has drained its queue."""
    from pillar_od.data.build import build_dataset
    from pillar_od.data.frame import collate
    from pillar_od.distributed import DistInfo

    extra = [] if head == "pillar" else ["model.head.height_features=false"]
    cfg = load_config("synthetic_tiny", [f"model.head.type={head}", *extra])
    frames = build_dataset(cfg.data, "val")
    batch = collate([frames[0], frames[1]])
    state = training.build_state(cfg, DistInfo(), 100, None)
    state.model.train()
    training.train_step(state, batch, cfg, torch.device("cpu"), None)

    with OperatorLog(FROM_HOST) as log:
        training.train_step(state, batch, cfg, torch.device("cpu"), None)
    assert log.found == []


@pytest.mark.slow
@pytest.mark.parametrize("setting", ["train.compile=true", "train.compile_point_mlps=true"])
def test_compiled_networks_train_like_the_eager_model(setting):
    """``train.compile`` (the dense networks) and ``train.compile_point_mlps``: the same
    gradients as eager (up to the fused kernels' float rounding), the same losses over two
    steps, and the same parameter names (checkpoints, EMA)."""
    from pillar_od.data.build import build_dataset
    from pillar_od.data.frame import collate
    from pillar_od.distributed import DistInfo

    frames = build_dataset(load_config("synthetic_tiny").data, "val")
    batches = [collate([frames[0], frames[1]]), collate([frames[2], frames[3]])]
    runs = {}
    for compiled in (False, True):
        cfg = load_config("synthetic_tiny", [setting] if compiled else [])
        torch.manual_seed(0)
        state = training.build_state(cfg, DistInfo(), 100, None)
        state.model.train()
        # The first gradients, before Adam: its first steps are about lr * sign(gradient),
        # which turns rounding in the near-zero gradients into full steps.
        output = state.trained(batches[0].points, batches[0].point_batch, batches[0].batch_size)
        loss = training.compute_loss(state.task, output, batches[0]).total
        loss.backward()
        grads = {n: p.grad.clone() for n, p in state.model.named_parameters()}
        losses = [loss.item(), training.train_step(state, batches[1], cfg, torch.device("cpu"), None)[0].total.item()]
        runs[compiled] = losses, grads
    (eager_loss, eager_grads), (compiled_loss, compiled_grads) = runs[False], runs[True]
    assert compiled_loss == pytest.approx(eager_loss, rel=1e-4)
    assert list(compiled_grads) == list(eager_grads)
    # In float32 the BN chains amplify the fused kernels' rounding to a few percent in some
    # entries, differently on each CPU (float64 agrees to 1e-9:
    # tests/model/test_detector.py); the gradient as a whole keeps its direction.
    flat = [torch.cat([g.flatten() for g in grads.values()]) for grads in (compiled_grads, eager_grads)]
    cosine = float(torch.nn.functional.cosine_similarity(*flat, dim=0))
    assert cosine > 0.999, f"the gradients differ in direction (cosine {cosine:.6f})"


@pytest.mark.parametrize("on", [False, True])
def test_the_norm_fusion_keys_reach_every_view_cnn(on):
    """train.branch_norm_cat and train.fused_residual_norm set their flags on every view CNN
    and every basic block of the model that build_state makes (and leave them off when off)."""
    from pillar_od.distributed import DistInfo
    from pillar_od.model.view_net import BasicBlock, ViewNet

    value = str(on).lower()
    cfg = load_config("synthetic_tiny", [f"train.branch_norm_cat={value}", f"train.fused_residual_norm={value}"])
    model = training.build_state(cfg, DistInfo(), 100, None).model
    nets = [m for m in model.modules() if isinstance(m, ViewNet)]
    blocks = [m for m in model.modules() if isinstance(m, BasicBlock)]
    assert nets and blocks
    assert all(net.branch_norm_cat is on for net in nets)
    assert all(block.fused_residual_norm is on for block in blocks)
