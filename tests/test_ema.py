"""The exponential moving average of the weights: ``ema = decay * ema + (1 - decay) * model``."""

from __future__ import annotations

import warnings

import pytest
import torch
from torch import nn

from pillar_od.ema import ModelEMA, initial_share, warn_if_too_short


def model_filled_with(value: float) -> nn.Module:
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
    with torch.no_grad():
        for tensor in model.state_dict().values():
            if tensor.dtype.is_floating_point:
                tensor.fill_(value)
    return model


def test_the_average_starts_as_a_copy_of_the_model():
    model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
    ema = ModelEMA(model, 0.9)
    for name, value in model.state_dict().items():
        assert torch.equal(ema.state_dict()[name], value)
        assert ema.state_dict()[name].data_ptr() != value.data_ptr()  # a copy, not the same storage
    assert not ema.module.training and not any(p.requires_grad for p in ema.module.parameters())


def test_one_and_two_updates_follow_the_formula():
    model = model_filled_with(1.0)
    ema = ModelEMA(model, 0.75)
    with torch.no_grad():
        for tensor in model.state_dict().values():
            if tensor.dtype.is_floating_point:
                tensor.fill_(3.0)
    model.state_dict()["1.num_batches_tracked"].fill_(7)
    ema.update(model)
    for name, value in ema.state_dict().items():
        if value.dtype.is_floating_point:  # 0.75 * 1 + 0.25 * 3 (weights, biases, BN statistics)
            assert torch.equal(value, torch.full_like(value, 1.5)), name
        else:  # integer buffers are copied
            assert int(value) == 7, name
    with torch.no_grad():
        model[0].weight.fill_(-5.0)
    ema.update(model)
    expected = 0.75 * (0.75 * 1.0 + 0.25 * 3.0) + 0.25 * -5.0
    assert torch.allclose(ema.module[0].weight, torch.full_like(ema.module[0].weight, expected), rtol=0, atol=1e-7)
    assert torch.equal(ema.module[0].bias, torch.full_like(ema.module[0].bias, 0.75 * 1.5 + 0.25 * 3.0))


def test_decay_zero_follows_the_model_and_bad_decays_are_refused():
    model = model_filled_with(2.0)
    ema = ModelEMA(model_filled_with(0.0), 0.0)
    ema.update(model)
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in ema.state_dict().items())
    for decay in (1.0, -0.1):
        with pytest.raises(ValueError, match="decay must lie in"):
            ModelEMA(model, decay)


def test_updates_read_the_models_current_tensors_after_they_are_replaced():
    # The average remembers where each entry lives, not the tensor: Module.to replaces buffer
    # objects (and a parameter's data), and the next update must read the new ones.
    model = model_filled_with(1.0)
    ema = ModelEMA(model, 0.5)
    ema.update(model)  # builds the per-model table
    model.to(torch.float64)  # new buffer objects, new parameter data, another dtype
    with torch.no_grad():
        for tensor in model.state_dict().values():
            if tensor.dtype.is_floating_point:
                tensor.fill_(3.0)
    ema.module.to(torch.float64)  # the average's own tensors are replaced the same way
    ema.update(model)
    for name, value in ema.state_dict().items():
        if value.dtype.is_floating_point:
            assert value.dtype == torch.float64 and torch.equal(value, torch.full_like(value, 2.0)), name


def test_an_update_from_another_architecture_is_refused():
    ema = ModelEMA(model_filled_with(1.0), 0.5)
    with pytest.raises(ValueError, match="state-dict entries differ"):
        ema.update(nn.Sequential(nn.Linear(3, 4)))


def test_a_run_too_short_for_its_decay_is_warned_about():
    with pytest.warns(UserWarning, match=r"ema_decay=0.999 .* trains 1600: .* holds 20% of the initial weights"):
        warn_if_too_short(0.999, 1600)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_if_too_short(0.999, 4000)  # 1.8% left
        warn_if_too_short(0.99, 1600)
    assert initial_share(0.99, 300) == pytest.approx(0.99**300)
