"""Which aten operators a piece of code runs, for tests of what it would cost on a GPU."""

from __future__ import annotations

import torch
from torch.utils._python_dispatch import TorchDispatchMode

# A tensor made from Python data: on CUDA a host-to-device copy that waits for the GPU, and
# which a CUDA graph cannot capture (e.g. ``mask[index] = True``).
FROM_HOST = {torch.ops.aten.lift_fresh.default}

# Operators whose result size or value the host must read back (a GPU synchronisation).
READ_BACK = {
    torch.ops.aten.nonzero.default,
    torch.ops.aten._local_scalar_dense.default,
    torch.ops.aten.masked_select.default,
    torch.ops.aten._unique2.default,
    torch.ops.aten.unique_consecutive.default,
}

_INDEXING = (torch.ops.aten.index.Tensor, torch.ops.aten.index_put_.default, torch.ops.aten.index_put.default)


def boolean_indexing(func, args) -> bool:
    """``x[mask]`` or ``x[mask] = v`` with a boolean mask (a hidden ``nonzero``)."""
    return func in _INDEXING and any(t is not None and t.dtype == torch.bool for t in args[1])


class OperatorLog(TorchDispatchMode):
    """Inside ``with OperatorLog(watched) as log:``, ``log.found`` lists (as strings) the
    operators that are in the set ``watched``, plus boolean-mask indexing as
    ``"boolean mask"`` when ``boolean_masks``."""

    def __init__(self, watched: set, boolean_masks: bool = False):
        super().__init__()
        self.watched, self.boolean_masks = watched, boolean_masks
        self.found: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in self.watched:
            self.found.append(str(func))
        elif self.boolean_masks and boolean_indexing(func, args):
            self.found.append("boolean mask")
        return func(*args, **(kwargs or {}))
