"""tools/train.py: a resumed run continues exactly like an uninterrupted one."""

from __future__ import annotations

import json

import torch

from pillar_od.checkpoint import load_checkpoint

from .tools import FAST_RUN, load_tool

train = load_tool("train")


def losses(run_dir):
    return {r["step"]: (r["loss"], r["cls"], r["reg"]) for r in map(json.loads, (run_dir / "log.jsonl").read_text().splitlines())}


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
    for key in ("model", "ema"):
        for name, value in a[key].items():
            assert torch.equal(value, b[key][name]), f"{key}.{name} differs after resuming"
    assert a["optimizer"]["state"].keys() == b["optimizer"]["state"].keys()


def test_a_fresh_run_never_overwrites_an_old_one(tmp_path, capsys):
    settings = [a for s in FAST_RUN + ["train.steps=1", "data.num_workers=0"] for a in ("--set", s)]
    assert train.main(["--out", str(tmp_path / "run"), *settings]) == 0
    assert train.main(["--out", str(tmp_path / "run"), *settings]) == 0
    assert (tmp_path / "run" / "last.pt").exists() and (tmp_path / "run-2" / "last.pt").exists()


def test_time_budget_shortens_the_schedule_to_fit(tmp_path):
    """With train.max_minutes the run measures its pace and shortens the cosine schedule so
    that it still ends (near lr_end) within the budget, instead of stopping at a high lr."""
    run = FAST_RUN + ["train.steps=5000", "train.max_minutes=0.1", "train.calibration_steps=10", "data.num_workers=0"]
    assert train.main(["--out", str(tmp_path / "run"), *[a for s in run for a in ("--set", s)]]) == 0
    state = load_checkpoint(tmp_path / "run" / "last.pt")
    assert 10 < state["total_steps"] < 5000
    records = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert records[-1]["time_s"] < 0.1 * 60 + 2
    assert records[-1]["step"] >= 0.9 * state["total_steps"]
    assert records[-1]["lr"] < 0.1 * 3e-3


def test_missing_tensorboard_warns_and_training_goes_on(tmp_path, monkeypatch):
    import sys

    import pytest

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import now raises ImportError
    with pytest.warns(RuntimeWarning, match="TensorBoard is not available"):
        assert train.open_tensorboard(tmp_path) is None
    settings = [a for s in FAST_RUN + ["train.steps=1", "data.num_workers=0"] for a in ("--set", s)]
    with pytest.warns(RuntimeWarning, match="TensorBoard is not available"):
        assert train.main(["--out", str(tmp_path / "run"), *settings]) == 0
    assert (tmp_path / "run" / "log.jsonl").read_text().count("\n") == 1
