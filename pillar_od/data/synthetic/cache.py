"""A disk cache of generated frames: one ``.npz`` file per frame (no pickle).

Files live in ``<cache_dir>/synthetic-<key>/<split>_<index>.npz`` where ``key`` hashes the
file format version and every configuration field that changes a frame
(:meth:`SyntheticConfig.cache_key`), so a changed configuration never reads stale frames.
Writes go to a temporary file in the same folder and are renamed into place (atomic on POSIX),
so concurrent workers or runs never see half-written files. A file that cannot be read is
reported with a warning and regenerated.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch

from ..frame import Frame

FORMAT_VERSION = 1
_TENSORS = ("points", "boxes", "labels", "num_points", "difficulty")


class FrameCache:
    """Reads and writes frames of one configuration under ``root``."""

    def __init__(self, root: str | os.PathLike, config_key: str):
        key = hashlib.sha256(f"format{FORMAT_VERSION}:{config_key}".encode()).hexdigest()[:20]
        # "~/.cache/pillar-od" is the user's cache, not a folder named "~" in the working one.
        self.folder = Path(root).expanduser() / f"synthetic-{key}"

    def path(self, split: str, index: int) -> Path:
        return self.folder / f"{split}_{index:07d}.npz"

    def load(self, split: str, index: int) -> Frame | None:
        """The cached frame, or None when there is none or it is unreadable (with a warning)."""
        path = self.path(split, index)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                values = {name: torch.from_numpy(np.array(data[name])) for name in _TENSORS}
                ids = torch.from_numpy(np.array(data["object_ids"])) if bool(data["has_object_ids"]) else None
                meta = json.loads(str(data["meta"]))
                frame_id = str(data["frame_id"])
            return Frame(**values, frame_id=frame_id, object_ids=ids, meta=meta)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as error:
            warnings.warn(
                f"synthetic cache file {path} is unreadable ({error}); regenerating it", RuntimeWarning, stacklevel=2
            )
            return None

    def save(self, split: str, index: int, frame: Frame) -> None:
        """Writes ``frame`` atomically (temporary file + rename)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        arrays = {name: getattr(frame, name).numpy() for name in _TENSORS}
        ids = frame.object_ids
        arrays["has_object_ids"] = np.array(ids is not None)
        arrays["object_ids"] = np.zeros(0, np.int64) if ids is None else ids.numpy()
        arrays["meta"] = np.array(json.dumps(frame.meta))
        arrays["frame_id"] = np.array(frame.frame_id)
        fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=f".{split}_{index:07d}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as handle:
                np.savez(handle, **arrays)
            os.replace(tmp, self.path(split, index))
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
