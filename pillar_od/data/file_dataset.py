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

from abc import abstractmethod
from typing import Sequence

from .dataset import FrameDataset, Transform
from .errors import DataError, SkipLog, check_policy
from .frame import Frame

__all__ = ["FileFrameDataset", "Transform"]


class FileFrameDataset(FrameDataset):
    """A :class:`~pillar_od.data.dataset.FrameDataset` of frames stored in files; subclasses
    define ``_check`` and ``_load``.

    Args:
        frame_ids: the frames, in order (their keys for ``_check`` and ``_load``).
        name: for messages.
        on_bad_frame: ``"raise"`` or ``"skip"`` (see the module docstring).
        transform: ``transform(frame, rng)`` applied to every loaded frame (augmentation), or None.
        augment_seed: see :class:`~pillar_od.data.dataset.FrameDataset`.
    """

    def __init__(
        self,
        frame_ids: Sequence[str],
        *,
        name: str,
        on_bad_frame: str = "raise",
        transform: Transform | None = None,
        augment_seed: int | None = None,
    ):
        super().__init__(transform, augment_seed)
        self.on_bad_frame = check_policy(on_bad_frame)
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

    def load_frame(self, index: int) -> Frame:
        """Frame ``index`` without the transform; under ``on_bad_frame="skip"`` a frame that
        fails to read is replaced by the next good one (and reported once)."""
        for attempt in range(len(self)):
            frame_id = self.frame_ids[(index + attempt) % len(self)]
            if frame_id in self._failed:
                continue
            try:
                return self._load(frame_id)
            except DataError as error:
                if self.on_bad_frame == "raise":
                    raise
                self.skip_log.record(frame_id, error)
                self._failed.add(frame_id)
        raise RuntimeError(f"{self.skip_log.dataset}: every frame failed to load; see the warnings")
