"""Where a process runs and in which precision: device selection and autocast.

Training, evaluation, inference and the benchmarks pick their device and autocast dtype
here, so that ``train.amp`` means the same thing everywhere.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Sequence

import torch


def select_device(name: str = "auto", local_rank: int = 0) -> torch.device:
    """The device of this process: ``"auto"`` is CUDA device ``local_rank`` when CUDA is
    available, else the CPU; ``"cpu"``; ``"cuda"`` (device ``local_rank``) or ``"cuda:N"``.
    Sets the current CUDA device. Raises RuntimeError when CUDA is asked for and missing."""
    use_cuda = torch.cuda.is_available() if name == "auto" else name.startswith("cuda")
    if not use_cuda:
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise RuntimeError(f"device {name!r} was requested but CUDA is not available")
    index = torch.device(name).index if name not in ("auto", "cuda") else None
    device = torch.device("cuda", local_rank if index is None else index)
    torch.cuda.set_device(device)
    return device


def autocast_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype for ``train.amp`` on ``device``: bf16 where the GPU supports it,
    fp16 on older GPUs (V100), none on the CPU unless asked for ("bf16")."""
    if amp == "off":
        return None
    if amp == "bf16":
        return torch.bfloat16
    if device.type != "cuda":
        return None  # "auto" and "fp16" on the CPU: float32 (CPU fp16 autocast is slow and lossy)
    if amp == "fp16":
        return torch.float16
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def autocast(device: torch.device, dtype: torch.dtype | None):
    """``torch.autocast`` to ``dtype`` on ``device``'s type, or a no-op context for None."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


class DeviceCopies:
    """A small constant CPU tensor and its copy on each device it is asked for, made once.

    Copying a host tensor to a GPU with ``.to(device)`` waits for the copy to finish, which
    stalls the host until the GPU has drained its queue: done every step for a lookup table
    or the class priors, that is a pipeline stall per use.
    """

    def __init__(self, tensor: torch.Tensor):
        self.cpu = tensor
        self._copies: dict[torch.device, torch.Tensor] = {tensor.device: tensor}

    def on(self, device: torch.device | str) -> torch.Tensor:
        device = torch.device(device)
        copy = self._copies.get(device)
        if copy is None:
            copy = self._copies[device] = self.cpu.to(device)
        return copy


@functools.lru_cache(maxsize=512)
def _constant(values: tuple, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return torch.tensor(values, dtype=dtype, device=device)


def constant_like(values: Sequence[float], like: torch.Tensor) -> torch.Tensor:
    """``like.new_tensor(values)``, made once per (values, dtype, device) and reused: a small
    constant (a grid's cell size, the sensor height) built from Python numbers on every call
    is a host-to-device copy that stalls the host each time. The tensor is shared: never
    modify it in place."""
    return device_constant(values, like.dtype, like.device)


def device_constant(values: Sequence, dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
    """``torch.tensor(values, dtype=dtype, device=device)`` made once and reused (see
    :func:`constant_like`). Under ``torch.compile`` a fresh tensor (the graph holds it)."""
    if torch.compiler.is_compiling():
        return torch.tensor(list(values), dtype=dtype, device=device)
    return _constant(tuple(values), dtype, torch.device(device))
