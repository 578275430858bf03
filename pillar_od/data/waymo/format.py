"""The converted Waymo frame: one compressed ``.npz`` per frame, read and written with numpy.

Arrays of a frame file (format version 1):

=========================  ==========  ======================================================
key                        dtype       meaning
=========================  ==========  ======================================================
``points``                 f4 [N, 3]   x, y, z in the vehicle frame at the frame's timestamp
``intensity``              f4 [N]      as recorded
``elongation``             f4 [N]      as recorded
``no_label_zone``          bool [N]    the point lies in a no-label zone
``laser``                  u1 [N]      1 TOP, 2 FRONT, 3 SIDE_LEFT, 4 SIDE_RIGHT, 5 REAR
``return_index``           u1 [N]      0 first, 1 second return
``boxes``                  f4 [M, 7]   x, y, z, l, w, h, heading (vehicle frame)
``types``                  i1 [M]      1 vehicle, 2 pedestrian, 3 sign, 4 cyclist (0 unknown)
``num_lidar_points_in_box`` i4 [M]     the label's own count
``difficulty``             i1 [M]      the label's detection difficulty (0 unset, 1, 2)
``object_ids``             U [M]       the label ids (stable along a segment)
``segment``                U scalar    the segment's context name
``frame_index``            i4 scalar   position in the segment
``timestamp_micros``       i8 scalar   frame timestamp
``pose``                   f8 [4, 4]   vehicle -> world at the timestamp
``format_version``         i4 scalar   1
=========================  ==========  ======================================================

The frame id is ``f"{segment}_{timestamp_micros}"``, the key the Waymo tools use.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..errors import DataError

FORMAT_VERSION = 1

# The per-object arrays of a frame, as in the table above: dtype and shape, whose first entry
# names what has a row ("N": a point, "M": a box); the arrays of a letter have as many rows.
_ARRAYS = {
    "points": (np.float32, ("N", 3)),
    "intensity": (np.float32, ("N",)),
    "elongation": (np.float32, ("N",)),
    "no_label_zone": (np.bool_, ("N",)),
    "laser": (np.uint8, ("N",)),
    "return_index": (np.uint8, ("N",)),
    "boxes": (np.float32, ("M", 7)),
    "types": (np.int8, ("M",)),
    "num_lidar_points_in_box": (np.int32, ("M",)),
    "difficulty": (np.int8, ("M",)),
    "object_ids": (np.str_, ("M",)),
}


@dataclass
class WaymoFrameRecord:
    """One converted Waymo frame (see the module docstring for each array)."""

    points: np.ndarray
    intensity: np.ndarray
    elongation: np.ndarray
    no_label_zone: np.ndarray
    laser: np.ndarray
    return_index: np.ndarray
    boxes: np.ndarray
    types: np.ndarray
    num_lidar_points_in_box: np.ndarray
    difficulty: np.ndarray
    object_ids: np.ndarray
    segment: str
    frame_index: int
    timestamp_micros: int
    pose: np.ndarray

    @property
    def frame_id(self) -> str:
        return f"{self.segment}_{self.timestamp_micros}"

    def __post_init__(self):
        for rows in ("N", "M"):
            group = [name for name, (_, shape) in _ARRAYS.items() if shape[0] == rows]
            lengths = set()
            for name in group:
                dtype, (_, *tail) = _ARRAYS[name]
                value = np.asarray(getattr(self, name))
                if value.dtype.kind == "U" and dtype is np.str_:
                    pass
                else:
                    value = value.astype(dtype, copy=False)
                if value.ndim != 1 + len(tail) or value.shape[1:] != tuple(tail):
                    raise ValueError(
                        f"WaymoFrameRecord.{name} must be [n{', ' if tail else ''}{', '.join(map(str, tail))}], got {value.shape}"
                    )
                lengths.add(value.shape[0])
                setattr(self, name, value)
            if len(lengths) > 1:
                raise ValueError(f"WaymoFrameRecord arrays {sorted(group)} have different lengths {sorted(lengths)}")
        self.pose = np.asarray(self.pose, np.float64)
        if self.pose.shape != (4, 4):
            raise ValueError(f"WaymoFrameRecord.pose must be [4, 4], got {self.pose.shape}")

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything as numpy arrays, ready for ``np.savez_compressed``."""
        out = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}
        # 0-d arrays, as np.savez stores (and np.load returns) scalars.
        out["frame_index"] = np.asarray(self.frame_index, dtype=np.int32)
        out["timestamp_micros"] = np.asarray(self.timestamp_micros, dtype=np.int64)
        out["segment"] = np.asarray(self.segment, dtype=np.str_)
        out["format_version"] = np.asarray(FORMAT_VERSION, dtype=np.int32)
        if out["object_ids"].size == 0:
            out["object_ids"] = np.zeros(0, dtype="<U1")
        return out


def write_record(record: WaymoFrameRecord, path: str | Path) -> None:
    """Writes ``record`` to ``path`` atomically (a temporary file renamed into place), then reads
    it back and checks every array; raises RuntimeError when the file does not match."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = record.arrays()
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz")
    try:
        with os.fdopen(handle, "wb") as stream:
            # numpy's stub reads a **dict as possibly holding its allow_pickle flag.
            np.savez_compressed(stream, **arrays)  # type: ignore[arg-type]
        written = read_record(temporary)
        for name, expected in arrays.items():
            if name == "format_version":
                continue
            got = np.asarray(getattr(written, name))
            if got.shape != expected.shape or not np.array_equal(got, expected):
                raise RuntimeError(f"{path}: array {name!r} did not read back as written")
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def read_record(path: str | Path) -> WaymoFrameRecord:
    """Reads a frame file; raises DataError naming the file when it is not a complete frame of
    a known format version."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "frame file not found")
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except Exception as error:  # a truncated zip raises zipfile.BadZipFile, EOFError, ValueError...
        raise DataError(path, f"not a readable .npz file ({type(error).__name__}: {error})") from None
    version = int(arrays.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise DataError(path, f"format_version {version}, this reader knows {FORMAT_VERSION}; convert again")
    names = [f.name for f in fields(WaymoFrameRecord)]
    missing = [n for n in names if n not in arrays]
    if missing:
        raise DataError(path, f"missing arrays {missing}")
    try:
        return WaymoFrameRecord(
            **{n: arrays[n] for n in names if n not in ("segment", "frame_index", "timestamp_micros")},
            segment=str(arrays["segment"]),
            frame_index=int(arrays["frame_index"]),
            timestamp_micros=int(arrays["timestamp_micros"]),
        )
    except ValueError as error:
        raise DataError(path, str(error)) from None
