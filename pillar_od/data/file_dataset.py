"""The base of datasets read from files (KITTI, converted Waymo, custom folders).

It owns the list of frame ids, the bad-data policy and the optional transform, so that each
format only says how to check and how to load one frame:

- ``_check(frame_id)``: cheap checks run for every frame when the dataset is built (files
  exist, sizes are whole rows, label and calibration files parse), so that a broken file is
  reported before training starts rather than hours into it.
- ``_load(frame_id) -> Frame``: the full read, which may still find a bad frame (NaN points).

With ``on_bad_frame="raise"`` (default) the first :class:`DataError` propagates. With
``"skip"``, frames failing ``_check`` are left out of the index, and a frame failing ``_load``
is replaced by the next good one; either way it is warned about and counted in
:attr:`skip_log` (per process: each DataLoader worker keeps its own count).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable, Sequence

from torch.utils.data import Dataset

from .errors import DataError, SkipLog, check_policy
from .frame import Frame

Transform = Callable[[Frame], Frame]


class FileFrameDataset(Dataset, ABC):
    """A map-style dataset of frames stored in files; subclasses define ``_check`` and ``_load``.

    Args:
        frame_ids: the frames, in order.
        name: for messages.
        on_bad_frame: ``"raise"`` or ``"skip"`` (see the module docstring).
        transform: applied to every loaded frame (augmentation), or None.
    """

    def __init__(self, frame_ids: Sequence[str], *, name: str, on_bad_frame: str = "raise", transform: Transform | None = None):
        self.on_bad_frame = check_policy(on_bad_frame)
        self.transform = transform
        self.skip_log = SkipLog(name)
        kept = []
        for frame_id in frame_ids:
            try:
                self._check(frame_id)
            except DataError as error:
                if self.on_bad_frame == "raise":
                    raise
                self.skip_log.record(frame_id, error)
                continue
            kept.append(frame_id)
        self.frame_ids: list[str] = kept
        self._failed: set[str] = set()  # frames whose full read failed (skip mode)

    def _check(self, frame_id: str) -> None:
        """Raises DataError if the frame's files are visibly broken (cheap; no point reads)."""

    @abstractmethod
    def _load(self, frame_id: str) -> Frame:
        """Reads one frame; raises DataError naming the file when it is bad."""

    def __len__(self) -> int:
        return len(self.frame_ids)

    def load(self, frame_id: str) -> Frame:
        """The frame ``frame_id`` without the transform; DataError if it is bad (any policy)."""
        return self._load(frame_id)

    def __getitem__(self, index: int) -> Frame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        index %= len(self)
        for attempt in range(len(self)):
            frame_id = self.frame_ids[(index + attempt) % len(self)]
            if frame_id in self._failed:
                continue
            try:
                frame = self._load(frame_id)
            except DataError as error:
                if self.on_bad_frame == "raise":
                    raise
                self.skip_log.record(frame_id, error)
                self._failed.add(frame_id)
                continue
            return self.transform(frame) if self.transform is not None else frame
        raise RuntimeError(f"{self.skip_log.dataset}: every frame failed to load; see the warnings")
