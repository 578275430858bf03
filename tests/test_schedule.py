"""The learning-rate schedule (warm-up + cosine) and the training-time budget."""

from __future__ import annotations

import math

import pytest
import torch

from pillar_od import training
from pillar_od.config import load_config
from pillar_od.configtools import ConfigError
from pillar_od.distributed import DistInfo
from pillar_od.schedule import TimeBudget, WarmupCosine, learning_rate

START, PEAK, END = 3e-4, 3e-3, 3e-6


def lr(step, total=100, warmup=10):
    return learning_rate(step, total, warmup, START, PEAK, END)


def test_warm_up_is_linear_from_lr_start_to_lr_peak():
    assert lr(0) == START
    assert lr(5) == pytest.approx((START + PEAK) / 2, rel=1e-12)
    assert lr(10) == pytest.approx(PEAK, rel=1e-12)
    steps = [lr(s) for s in range(11)]
    assert all(b > a for a, b in zip(steps, steps[1:]))


def test_cosine_decays_from_lr_peak_to_lr_end_and_stays_there():
    assert lr(55) == pytest.approx((PEAK + END) / 2, rel=1e-12)  # half-way through the decay
    assert lr(10 + 90 / 3) == pytest.approx(END + (PEAK - END) * 0.5 * (1 + math.cos(math.pi / 3)), rel=1e-12)
    assert lr(100) == pytest.approx(END, rel=1e-12)
    assert lr(250) == pytest.approx(END, rel=1e-12)
    steps = [lr(s) for s in range(10, 101)]
    assert all(b < a for a, b in zip(steps, steps[1:]))


def test_no_warm_up_starts_at_the_peak():
    assert lr(0, warmup=0) == pytest.approx(PEAK, rel=1e-12)


def test_the_scheduler_follows_the_schedule_and_a_refitted_length():
    optimizer = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    schedule = WarmupCosine(100, 10, START, PEAK, END)
    scheduler = schedule.scheduler(optimizer)
    seen = []
    for step in range(60):
        seen.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
        if step == 29:
            schedule.total_steps = 50  # a time budget shortened the run after step 30
    assert seen[:31] == pytest.approx([lr(s) for s in range(31)], rel=1e-9)
    assert seen[31:] == pytest.approx([lr(s, total=50) for s in range(31, 60)], rel=1e-9)


def budget_after(steps: int, seconds_per_step: float = 1.0, **kwargs) -> TimeBudget:
    budget = TimeBudget(**{"max_seconds": 100.0, "configured_steps": 400, "calibration_steps": 10, **kwargs})
    for step in range(1, steps + 1):
        budget.record(step, seconds_per_step)
    return budget


def test_refits_come_at_calibration_then_every_twentieth_of_the_schedule():
    budget = budget_after(0)
    assert budget.refit_every == 20
    assert [s for s in range(1, 101) if budget.refit_due(s)] == [10, 20, 40, 60, 80, 100]
    assert not TimeBudget(None, 400, 10).refit_due(10)  # no budget, no refit
    assert TimeBudget(1.0, 40, 10).refit_every == 10  # never more often than calibration_steps


def test_the_fitted_length_follows_the_pace_since_the_anchor():
    budget = budget_after(10)
    assert budget.elapsed_s == 10.0 and budget.pace_anchor == (2.0, 2)  # anchor at step 10 // 5
    assert budget.fit(10) == 10 + int(0.97 * 90 / 1.0)
    slow = budget_after(10, seconds_per_step=4.0)
    assert slow.fit(10) == 10 + int(0.97 * 60 / 4.0)
    fast = budget_after(10, seconds_per_step=0.01)
    assert fast.fit(10) == 400  # never beyond the configured steps
    late = budget_after(30, seconds_per_step=4.0)
    assert late.out_of_time() and late.fit(30) == 30  # never before the present step
    assert not budget.out_of_time()


def test_the_budget_state_round_trips():
    budget = budget_after(17, seconds_per_step=0.5)
    other = TimeBudget(100.0, 400, 10)
    other.load_state_dict(budget.state_dict())
    assert (other.elapsed_s, other.pace_anchor) == (budget.elapsed_s, budget.pace_anchor) == (8.5, (1.0, 2))
    assert other.fit(17) == budget.fit(17)
    other.restart_pace(17)
    assert other.pace_anchor == (8.5, 17)


@pytest.mark.parametrize(
    "scaling, batch, world, factor",
    [("none", 8, 1, 1.0), ("linear", 8, 1, 4.0), ("sqrt", 8, 1, 2.0), ("linear", 2, 4, 4.0), ("sqrt", 1, 1, 0.5**0.5)],
)
def test_learning_rates_scale_with_the_global_batch(scaling, batch, world, factor):
    """lr_start, lr_peak and lr_end are for a global batch of lr_reference_batch frames."""
    cfg = load_config(
        "synthetic_tiny", [f"train.lr_scaling={scaling}", f"train.batch_size={batch}", "train.lr_reference_batch=2"]
    )
    tc = cfg.train
    want = [tc.lr_start * factor, tc.lr_peak * factor, tc.lr_end * factor]
    assert tc.learning_rates(world) == pytest.approx(want, rel=1e-12)
    if world == 1:  # what the optimizer runs: warm-up from the scaled start to the scaled peak
        state = training.build_state(cfg, DistInfo(), 100, None)
        assert state.optimizer.param_groups[0]["lr"] == pytest.approx(want[0], rel=1e-9)
        assert (state.schedule.lr_start, state.schedule.lr_peak, state.schedule.lr_end) == pytest.approx(want)


def test_a_bad_reference_batch_or_scaling_is_a_clear_error():
    with pytest.raises(ConfigError, match="lr_reference_batch must be positive"):
        load_config("synthetic_tiny", ["train.lr_reference_batch=0"])
    with pytest.raises(ConfigError, match="lr_scaling"):
        load_config("synthetic_tiny", ["train.lr_scaling=cubic"])
