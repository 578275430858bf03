"""Your own recordings: a folder of point files and label files in our frame and box convention.

Layout (the format is documented for users in ``docs/custom_data.md``)::

    root/points/<frame>.bin | .npy | .npz | .pcd   one point cloud per frame
    root/labels/<frame>.txt | .json                 its labels (same name)
    root/splits/<split>.txt                         optional: frame names, one a line

Points: x, y, z in metres in the LiDAR / vehicle frame (x forward, y left, z up), then
features. ``.bin`` is raw little-endian float32 with ``bin_columns`` values a row (the file
does not say how many: there is no default); ``.npy``
and ``.npz`` (array ``points``) are ``[N, C]``; ``.pcd`` may be ASCII, binary or
binary_compressed, its fields picked by name (``x y z`` then ``point_features``).

Labels, one object a line (``#`` starts a comment)::

    # class  x     y     z    l    w    h    heading  [id]
    car      12.3  -4.1  0.9  4.5  1.9  1.6  0.12
    cyclist  8.0   3.2   0.85 1.8  0.7  1.7  -1.57    17

or JSON: ``{"objects": [{"class": "car", "box": [x, y, z, l, w, h, heading], "id": 17}]}``.
(x, y, z) is the box's geometric centre, l lies along the heading, heading is radians
counter-clockwise about +z from +x. ``class_map`` names each class's id (Waymo ids: 1
vehicle, 2 pedestrian, 3 sign, 4 cyclist) or ``"ignore"`` for regions that are neither
positive nor negative (``Frame.ignore_boxes``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..class_map import IGNORE
from ..conventions import boxes_to_model, check_convention, finite_in_float32, points_to_model
from ..errors import DataError
from ..file_dataset import FileFrameDataset, Transform
from ..frame import Frame
from ..label_points import count_points_in_boxes, difficulty_from_points
from .point_files import POINT_SUFFIXES, check_finite, read_bin_size, read_points

LABEL_SUFFIXES = (".txt", ".json")
UNKNOWN_CLASS_POLICIES = ("error", "drop", "ignore")


@dataclass(frozen=True)
class CustomLabels:
    """The objects of one label file.

    Attributes:
        names: ``[M]`` class names as written.
        boxes: ``[M, 7]`` float32 ``(x, y, z, l, w, h, heading)``.
        ids: ``[M]`` int64 object ids, -1 where none is given.
        lines: ``[M]`` the line of each object in a text file (None for JSON), for messages.
    """

    names: list[str]
    boxes: np.ndarray
    ids: np.ndarray
    lines: list[int | None]


def read_label_file(path: str | Path) -> CustomLabels:
    """Reads a ``.txt`` or ``.json`` label file; DataError naming the file and the line (or
    object) of anything malformed."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "label file not found")
    if path.suffix.lower() == ".json":
        return _read_json_labels(path)
    names, rows, ids = [], [], []
    lines: list[int | None] = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) not in (8, 9):
            raise DataError(
                path, f"expected 'class x y z l w h heading [id]' (8 or 9 fields), got {len(fields)}", line=number
            )
        try:
            box = [float(v) for v in fields[1:8]]
            object_id = int(fields[8]) if len(fields) == 9 else -1
        except ValueError:
            raise DataError(path, f"non-numeric box value or id in {line.strip()!r}", line=number) from None
        _check_box(box, path, f"box {box}", number)
        names.append(fields[0])
        rows.append(box)
        ids.append(object_id)
        lines.append(number)
    return CustomLabels(names, np.asarray(rows, np.float32).reshape(-1, 7), np.asarray(ids, np.int64), lines)


def _read_json_labels(path: Path) -> CustomLabels:
    try:
        content = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise DataError(path, f"invalid JSON: {error.msg}", line=error.lineno) from None
    if not isinstance(content, dict) or not isinstance(content.get("objects"), list):
        raise DataError(path, 'expected an object {"objects": [...]}')
    names, rows, ids = [], [], []
    for k, item in enumerate(content["objects"]):
        where = f"objects[{k}]"
        if not isinstance(item, dict) or "class" not in item or "box" not in item:
            raise DataError(path, f'{where} must be {{"class": name, "box": [x, y, z, l, w, h, heading]}}')
        box = item["box"]
        if (
            not isinstance(box, list)
            or len(box) != 7
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in box)
        ):
            raise DataError(path, f"{where}.box must be 7 numbers (x, y, z, l, w, h, heading), got {box!r}")
        _check_box([float(v) for v in box], path, f"{where}.box", None)
        object_id = item.get("id", -1)
        if not isinstance(object_id, int) or isinstance(object_id, bool):
            raise DataError(path, f"{where}.id must be an integer, got {object_id!r}")
        if not isinstance(item["class"], str) or not item["class"]:
            raise DataError(path, f"{where}.class must be a non-empty string, got {item['class']!r}")
        names.append(item["class"])
        rows.append(box)
        ids.append(object_id)
    return CustomLabels(
        names, np.asarray(rows, np.float32).reshape(-1, 7), np.asarray(ids, np.int64), [None] * len(names)
    )


def _check_box(box: list[float], path: Path, what: str, line: int | None) -> None:
    # Checked after the cast to float32 (the box's type): 1e39 is finite as a Python float
    # but infinite in the box.
    if not finite_in_float32(box):
        raise DataError(path, f"{what} has a non-finite value (or one beyond float32's range, ~3.4e38)", line=line)
    if min(box[3:6]) <= 0:
        raise DataError(path, f"{what} has a non-positive size (l, w, h) = {box[3:6]}", line=line)


def read_point_cloud(
    path: str | Path,
    point_features: Sequence[str],
    *,
    bin_columns: int | None = None,
    intensity_scale: float = 1.0,
    origin_height: float = 0.0,
    drop_nan_points: bool = False,
    npz_key: str = "points",
    exact_columns: bool = False,
) -> tuple[np.ndarray, int]:
    """One point file as the custom dataset reads it: ``([N, 3 + F] float32 points in the
    model's convention, number of dropped non-finite rows)``.

    ``point_features`` name the F columns after x, y, z (PCD: the fields taken by name; the
    other formats: the first F columns after x, y, z, the rest dropped, or, with
    ``exact_columns``, a DataError unless there are exactly 3 + F). ``bin_columns`` is
    required for ``.bin`` files. Every check of :mod:`.point_files` applies (whole rows, no
    trailing bytes, readable archives, PCD headers that describe their data), then non-finite
    rows are an error (or dropped with ``drop_nan_points``), then z is raised by
    ``origin_height`` and the intensity divided by ``intensity_scale``
    (:func:`~pillar_od.data.conventions.points_to_model`). DataError names the file.
    """
    path = Path(path)
    point_features = tuple(point_features)
    points = read_points(path, bin_columns=bin_columns, pcd_fields=("x", "y", "z", *point_features), npz_key=npz_key)
    width = 3 + len(point_features)
    if points.shape[1] < width:
        raise DataError(
            path, f"has {points.shape[1]} columns; x, y, z and the point_features {list(point_features)} need {width}"
        )
    if exact_columns and points.shape[1] != width and path.suffix.lower() != ".pcd":
        raise DataError(
            path,
            f"has {points.shape[1]} columns, not the {width} of x, y, z and {list(point_features)}: "
            "name its feature columns (point_features; tools/detect.py: --point-features)",
        )
    points = points[:, :width]
    dropped = 0
    if drop_nan_points:
        finite = np.isfinite(points).all(axis=1)
        dropped = int((~finite).sum())
        points = points[finite]
    points = points_to_model(check_finite(points, path), point_features, intensity_scale, origin_height, path)
    return points, dropped


class CustomDataset(FileFrameDataset):
    """Frames from a folder in the custom format (see the module docstring).

    Args:
        root: the folder holding ``points/`` and ``labels/``.
        class_map: class name -> Waymo class id (1 vehicle, 2 pedestrian, 3 sign, 4 cyclist) or
            ``"ignore"``; e.g. ``{"car": 1, "truck": 1, "pedestrian": 2, "bicycle": 4}``.
        split: read ``splits/<split>.txt``; None for every frame in ``points/``.
        frame_ids: explicit frame names (overrides ``split``).
        point_features: names of the features after x, y, z (PCD field names; for the other
            formats, that many columns after x, y, z are kept).
        bin_columns: values per row of ``.bin`` files; required when ``points/`` holds any
            (a ``.bin`` file does not say its width, and a wrong guess reads garbage).
        intensity_scale: the files' full-scale intensity (255 for 8-bit sensors); the
            ``"intensity"`` feature is divided by it on load (see :mod:`pillar_od.data.conventions`).
        origin_height: the frame origin's height above the ground, metres; added to z of
            points and boxes on load (the model's frames have the ground at z = 0).
        unknown_classes: a name not in ``class_map`` is an ``"error"`` (default), is
            ``"drop"``-ped, or becomes an ``"ignore"`` region.
        labels: False for unlabelled frames (inference); no label files are read.
        drop_nan_points: drop NaN / infinite point rows (organised PCD clouds mark missing
            returns so) instead of failing; the count goes into ``meta["dropped_points"]``.
        on_bad_frame: ``"raise"`` or ``"skip"`` (see :mod:`pillar_od.data.file_dataset`).
        transform: ``transform(frame, rng)`` applied to each frame (augmentation), or None.
    """

    def __init__(
        self,
        root: str | Path,
        class_map: Mapping[str, int | str],
        *,
        split: str | None = None,
        frame_ids: Sequence[str] | None = None,
        point_features: Sequence[str] = ("intensity",),
        bin_columns: int | None = None,
        intensity_scale: float = 1.0,
        origin_height: float = 0.0,
        unknown_classes: str = "error",
        labels: bool = True,
        drop_nan_points: bool = False,
        on_bad_frame: str = "raise",
        transform: Transform | None = None,
    ):
        self.root = Path(root).expanduser()  # "~/data": the shell leaves a tilde after "=" alone
        if not (self.root / "points").is_dir():
            raise ValueError(f"custom dataset root {self.root} has no points/ folder")
        self.class_map = dict(class_map)
        for name, value in self.class_map.items():
            if value != IGNORE and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
                raise ValueError(f"class_map[{name!r}] must be a positive int class id or 'ignore', got {value!r}")
        if unknown_classes not in UNKNOWN_CLASS_POLICIES:
            raise ValueError(f"unknown_classes must be one of {UNKNOWN_CLASS_POLICIES}, got {unknown_classes!r}")
        self.point_features = tuple(point_features)
        check_convention(self.point_features, intensity_scale, origin_height)
        width = 3 + len(self.point_features)
        if bin_columns is not None and (
            isinstance(bin_columns, bool) or not isinstance(bin_columns, int) or bin_columns < width
        ):
            raise ValueError(
                f"bin_columns must be an int >= {width} (x, y, z and {list(self.point_features)}), got {bin_columns!r}"
            )
        self.bin_columns = bin_columns
        self.intensity_scale = float(intensity_scale)
        self.origin_height = float(origin_height)
        self.unknown_classes = unknown_classes
        self.has_labels = labels
        self.drop_nan_points = drop_nan_points
        self._points, self._duplicates = self._index(self.root / "points", POINT_SUFFIXES)
        if self.bin_columns is None and any(p.suffix.lower() == ".bin" for p in self._points.values()):
            raise ValueError(
                f"{self.root / 'points'} holds .bin files, which do not say how many float32 values a row has: "
                "set bin_columns (data.custom.bin_columns; e.g. 4 for x, y, z, intensity as in KITTI, "
                "5 for nuScenes' x, y, z, intensity, ring)"
            )
        if frame_ids is None:
            frame_ids = self._split_ids(split)
        super().__init__(list(frame_ids), name=f"custom {self.root}", on_bad_frame=on_bad_frame, transform=transform)

    @staticmethod
    def _index(folder: Path, suffixes: tuple[str, ...]) -> tuple[dict[str, Path], dict[str, list[Path]]]:
        """The point file of each frame name, and the names with more than one (a bad frame:
        reported by :meth:`point_file`, so that ``on_bad_frame="skip"`` can leave it out)."""
        found: dict[str, list[Path]] = {}
        if folder.is_dir():
            for path in sorted(folder.iterdir()):
                if path.suffix.lower() in suffixes:
                    found.setdefault(path.stem, []).append(path)
        index = {stem: paths[0] for stem, paths in found.items()}
        duplicates = {stem: paths for stem, paths in found.items() if len(paths) > 1}
        return index, duplicates

    def _split_ids(self, split: str | None) -> list[str]:
        if split is None:
            if not self._points:
                raise ValueError(f"no point files ({', '.join(POINT_SUFFIXES)}) in {self.root / 'points'}")
            return sorted(self._points)
        split_file = self.root / "splits" / f"{split}.txt"
        if not split_file.is_file():
            raise ValueError(f"split {split!r} asked for but {split_file} does not exist")
        return [
            line.strip() for line in split_file.read_text().splitlines() if line.strip() and not line.startswith("#")
        ]

    def point_file(self, frame_id: str) -> Path:
        if frame_id in self._duplicates:
            paths = self._duplicates[frame_id]
            raise DataError(paths[0], f"frame {frame_id!r} has two point files: {' and '.join(p.name for p in paths)}")
        path = self._points.get(frame_id)
        if path is None:
            raise DataError(
                self.root / "points" / frame_id, f"no point file for frame {frame_id!r} ({', '.join(POINT_SUFFIXES)})"
            )
        return path

    def label_file(self, frame_id: str) -> Path:
        found = [self.root / "labels" / f"{frame_id}{s}" for s in LABEL_SUFFIXES]
        found = [p for p in found if p.is_file()]
        if not found:
            raise DataError(self.root / "labels" / f"{frame_id}.txt", "label file not found (.txt or .json)")
        if len(found) > 1:
            raise DataError(found[0], f"frame {frame_id!r} has both {found[0].name} and {found[1].name}")
        return found[0]

    def _check(self, frame_id: str) -> None:
        path = self.point_file(frame_id)
        if path.suffix.lower() == ".bin":
            read_bin_size(path, self.bin_columns)  # the size is a whole number of rows
        if self.has_labels:
            self._labels(frame_id)

    def _labels(self, frame_id: str) -> tuple[CustomLabels, Path]:
        path = self.label_file(frame_id)
        labels = read_label_file(path)
        if self.unknown_classes == "error":
            for name, line in zip(labels.names, labels.lines):
                if name not in self.class_map:
                    raise DataError(
                        path, f"class {name!r} is not in class_map (known: {sorted(self.class_map)})", line=line
                    )
        return labels, path

    def _read_points(self, path: Path) -> tuple[np.ndarray, int]:
        return read_point_cloud(
            path,
            self.point_features,
            bin_columns=self.bin_columns,
            intensity_scale=self.intensity_scale,
            origin_height=self.origin_height,
            drop_nan_points=self.drop_nan_points,
        )

    def _load(self, frame_id: str) -> Frame:
        path = self.point_file(frame_id)
        points, dropped = self._read_points(path)
        if self.has_labels:
            labels, _ = self._labels(frame_id)
        else:
            labels = CustomLabels([], np.zeros((0, 7), np.float32), np.zeros(0, np.int64), [])
        mapped = [self.class_map.get(n, IGNORE if self.unknown_classes == "ignore" else None) for n in labels.names]
        positive = np.array([isinstance(m, int) for m in mapped], dtype=bool)
        ignored = np.array([m == IGNORE for m in mapped], dtype=bool)
        boxes = boxes_to_model(labels.boxes[positive], self.origin_height)
        num_points = count_points_in_boxes(points, boxes)
        return Frame(
            points=torch.from_numpy(np.ascontiguousarray(points)),
            boxes=torch.from_numpy(np.ascontiguousarray(boxes)),
            labels=torch.tensor([m for m in mapped if isinstance(m, int)], dtype=torch.int64),
            num_points=torch.from_numpy(num_points),
            difficulty=torch.from_numpy(difficulty_from_points(num_points)),
            frame_id=frame_id,
            object_ids=torch.from_numpy(labels.ids[positive]),
            ignore_boxes=torch.from_numpy(boxes_to_model(labels.boxes[ignored], self.origin_height)),
            meta={
                "class_names": tuple(n for n, keep in zip(labels.names, positive) if keep),
                "source": str(path),
                "dropped_points": dropped,
            },
        )
