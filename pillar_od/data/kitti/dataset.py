"""The KITTI 3D object dataset, read in place from its standard layout.

Layout (``root`` is the folder holding ``training/``; a ``training`` folder itself also works)::

    root/ImageSets/{train,val,trainval,test}.txt     frame ids, one a line (optional)
    root/training/velodyne/000000.bin               float32 x, y, z, reflectance rows
                 (or velodyne_reduced/, the scans cropped to the camera's view)
    root/training/label_2/000000.txt                labels in the rectified camera frame
    root/training/calib/000000.txt                  P2, R0_rect, Tr_velo_to_cam
    root/training/image_2/000000.png                optional: only its size is read
    root/testing/...                                the same without label_2 (split "test")

Each frame is a :class:`~pillar_od.data.frame.Frame` in the LiDAR frame with our box
convention (:mod:`pillar_od.data.kitti.calib` converts), raised by ``origin_height`` (the
LiDAR's height above the road, 1.73 m) so that the road is at z = 0 as in every frame the
model sees (:mod:`pillar_od.data.conventions`); the one point feature, ``"intensity"``, is
KITTI's reflectance in [0, 1]:

- ``boxes`` / ``labels``: objects whose KITTI type is in ``class_map`` (default: Car, Van,
  Truck -> vehicle 1; Pedestrian, Person_sitting -> pedestrian 2; Cyclist -> cyclist 4).
- ``ignore_boxes``: DontCare regions (each DontCare rectangle's viewing frustum from the
  nearest LiDAR return inside it to ``dontcare_depth`` metres behind, where the unlabelled
  objects it marks are) and objects of a neighbour class left out of the map
  (Van when only Car is mapped, Person_sitting when only Pedestrian is): KITTI's evaluation
  neither rewards nor punishes detections there, so training should not either.
- ``num_points``: points inside each box (``pillar_ext.points_in_boxes``) after the optional
  crop to the camera-2 field of view (KITTI labels only what camera 2 sees; points elsewhere
  are unlabelled, not background). ``difficulty``: LEVEL_2 for at most 5 points, else LEVEL_1.
- ``meta["kitti"]``: a :class:`KittiGroundTruth` with every labelled object (names,
  truncation, occlusion, 2D box, KITTI difficulty, calibration): what the KITTI evaluator
  needs, whatever ``class_map`` keeps for training; :mod:`pillar_od.eval.kitti_inputs` turns
  a frame and a detector's output into the evaluator's inputs.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ..conventions import boxes_to_model, check_convention, points_to_model
from ..custom.point_files import check_finite, read_bin, read_bin_size
from ..errors import DataError
from ..file_dataset import FileFrameDataset, Transform
from ..frame import TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_VEHICLE, Frame
from ..label_points import count_points_in_boxes, difficulty_from_points
from .calib import KittiCalib, read_kitti_calib
from .labels import DONT_CARE, KittiLabel, kitti_difficulty, read_kitti_label

DEFAULT_CLASS_MAP: dict[str, int] = {
    "Car": TYPE_VEHICLE,
    "Van": TYPE_VEHICLE,
    "Truck": TYPE_VEHICLE,
    "Pedestrian": TYPE_PEDESTRIAN,
    "Person_sitting": TYPE_PEDESTRIAN,
    "Cyclist": TYPE_CYCLIST,
}
# KITTI's evaluation ignores detections of these classes when scoring their neighbour.
NEIGHBOUR_CLASSES: dict[str, str] = {"Van": "Car", "Person_sitting": "Pedestrian"}
# The size of most KITTI images (they vary by a few pixels between drives); used for the
# field-of-view crop when image_2 is absent.
DEFAULT_IMAGE_SIZE = (1242, 375)
POINTS_DIRS = ("velodyne", "velodyne_reduced")
POINT_COLUMNS = 4  # x, y, z, reflectance
POINT_FEATURES = ("intensity",)  # the reflectance, in [0, 1]
# The Velodyne's height above the road (KITTI's setup paper: 1.73 m); the LiDAR frame's origin.
KITTI_ORIGIN_HEIGHT = 1.73
_DONTCARE_MARGIN = 0.5  # metres added in front of the nearest return in a DontCare frustum


@dataclass(frozen=True)
class KittiGroundTruth:
    """Everything KITTI's evaluation needs of one frame, in ``Frame.meta["kitti"]``: the frame
    as read (augmentation moves ``Frame.boxes``, not this; evaluation frames are not augmented).

    Attributes:
        names: ``[K]`` KITTI types of every labelled object but DontCare.
        boxes: ``[K, 7]`` float32 boxes in the LiDAR frame (our convention), as read: not
            raised by ``origin_height`` as ``Frame.boxes`` are.
        truncated: ``[K]`` float32; occluded: ``[K]`` int64; alpha: ``[K]`` float32.
        bbox: ``[K, 4]`` float32 image-2 boxes (left, top, right, bottom), pixels.
        difficulty: ``[K]`` int64 KITTI difficulty (0 easy, 1 moderate, 2 hard, -1 none).
        num_points: ``[K]`` int64 LiDAR points inside each box.
        box_index: ``[K]`` int64 row of ``Frame.boxes`` holding the object, -1 if not mapped.
        dontcare_bbox: ``[D, 4]`` float32 image-2 boxes of the DontCare regions.
        calib: the frame's calibration (to project predictions into the image).
        image_size: ``(width, height)`` of image 2, pixels.
        origin_height: metres added to z of ``Frame.points`` / ``boxes`` (the frame's
            origin is the ground; subtract it to return to the LiDAR frame).
    """

    names: tuple[str, ...]
    boxes: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    difficulty: np.ndarray
    num_points: np.ndarray
    box_index: np.ndarray
    dontcare_bbox: np.ndarray
    calib: KittiCalib
    image_size: tuple[int, int]
    origin_height: float = 0.0


class KittiDataset(FileFrameDataset):
    """KITTI object frames as :class:`Frame` (see the module docstring for what they hold).

    Args:
        root: the KITTI object folder (holding ``training/`` and optionally ``ImageSets/``),
            or a ``training`` / ``testing`` folder itself.
        split: ``"train"``, ``"val"``, ``"trainval"`` or ``"test"`` (frames of
            ``ImageSets/<split>.txt``; ``"test"`` reads ``testing/`` without labels). Without
            an ImageSets file every frame of the folder is used, with a warning.
        frame_ids: explicit frame ids (overrides the ImageSets file).
        class_map: KITTI type -> our class id (Waymo ids) for ``Frame.boxes``; types not in it
            stay only in ``meta["kitti"]`` (and in ``ignore_boxes`` if a neighbour class).
        crop_to_fov: keep only the points that camera 2 sees (default True).
        dontcare_regions: turn DontCare rectangles into ``ignore_boxes`` (default True).
        dontcare_depth: how far a DontCare region reaches behind its nearest return, metres.
        max_dontcare_depth: returns farther than this (metres) start no DontCare region.
        image_size: ``(width, height)`` of image 2 when ``image_2/`` is absent.
        points_dir: ``"velodyne"`` or ``"velodyne_reduced"`` (default: the first present).
        origin_height: metres added to z on load (the LiDAR's height above the road).
        on_bad_frame: ``"raise"`` or ``"skip"`` (see :mod:`pillar_od.data.file_dataset`).
        transform: ``transform(frame, rng)`` applied to each frame (augmentation), or None.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        *,
        frame_ids: Sequence[str] | None = None,
        class_map: Mapping[str, int] | None = None,
        crop_to_fov: bool = True,
        dontcare_regions: bool = True,
        dontcare_depth: float = 8.0,
        max_dontcare_depth: float = 80.0,
        image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
        points_dir: str | None = None,
        origin_height: float = KITTI_ORIGIN_HEIGHT,
        on_bad_frame: str = "raise",
        transform: Transform | None = None,
    ):
        self.root = Path(root).expanduser()  # "~/data": the shell leaves a tilde after "=" alone
        if not self.root.is_dir():
            raise ValueError(f"KITTI root {self.root} is not a folder")
        self.split = split
        self.has_labels = split != "test"
        self.split_dir = _split_dir(self.root, split)
        self.points_dir = self.split_dir / _points_dir_name(self.split_dir, points_dir)
        self.class_map = dict(DEFAULT_CLASS_MAP if class_map is None else class_map)
        for name, class_id in self.class_map.items():
            if not isinstance(class_id, int) or isinstance(class_id, bool) or class_id < 1:
                raise ValueError(f"class_map[{name!r}] must be a positive int class id, got {class_id!r}")
        self.crop_to_fov = crop_to_fov
        self.dontcare_regions = dontcare_regions
        if not dontcare_depth > 0 or not max_dontcare_depth > 0:
            raise ValueError(
                f"dontcare_depth and max_dontcare_depth must be positive, got {dontcare_depth}, {max_dontcare_depth}"
            )
        self.dontcare_depth = float(dontcare_depth)
        self.max_dontcare_depth = float(max_dontcare_depth)
        width, height = image_size
        self.image_size = (int(width), int(height))
        check_convention(POINT_FEATURES, 1.0, origin_height)
        self.origin_height = float(origin_height)
        if frame_ids is None:
            frame_ids, self.split_source = self._list_frames()
        else:
            self.split_source = "frame_ids argument"
        super().__init__(
            list(frame_ids), name=f"KITTI {self.split_dir}", on_bad_frame=on_bad_frame, transform=transform
        )

    # --------------------------------------------------------------------------- listing
    def _list_frames(self) -> tuple[list[str], str]:
        split_file = self.root / "ImageSets" / f"{self.split}.txt"
        if split_file.is_file():
            ids = [line.strip() for line in split_file.read_text().splitlines() if line.strip()]
            return ids, str(split_file)
        ids = sorted(p.stem for p in self.points_dir.glob("*.bin"))
        if not ids:
            raise ValueError(f"no ImageSets/{self.split}.txt under {self.root} and no .bin files in {self.points_dir}")
        warnings.warn(
            f"KITTI: no {split_file}; using all {len(ids)} frames of {self.points_dir} as split "
            f"{self.split!r} (pass frame_ids= to choose them)",
            UserWarning,
            stacklevel=3,
        )
        return ids, f"all frames of {self.points_dir}"

    def paths(self, frame_id: str) -> dict[str, Path]:
        """The files of one frame: ``points``, ``calib``, ``label`` and ``image``."""
        return {
            "points": self.points_dir / f"{frame_id}.bin",
            "calib": self.split_dir / "calib" / f"{frame_id}.txt",
            "label": self.split_dir / "label_2" / f"{frame_id}.txt",
            "image": self.split_dir / "image_2" / f"{frame_id}.png",
        }

    # --------------------------------------------------------------------------- reading
    def _check(self, frame_id: str) -> None:
        paths = self.paths(frame_id)
        if not paths["points"].is_file():
            raise DataError(paths["points"], "point file not found")
        read_bin_size(paths["points"], POINT_COLUMNS)
        read_kitti_calib(paths["calib"])
        if self.has_labels:
            read_kitti_label(paths["label"])

    def _load(self, frame_id: str) -> Frame:
        paths = self.paths(frame_id)
        points = check_finite(read_bin(paths["points"], POINT_COLUMNS), paths["points"])
        calib = read_kitti_calib(paths["calib"])
        image_size = self._image_size(paths["image"])
        if self.crop_to_fov:
            points = points[calib.in_image(points, image_size)]
        label = read_kitti_label(paths["label"]) if self.has_labels else _empty_label()
        return self._frame(frame_id, points, label, calib, image_size, paths["points"])

    def _image_size(self, image_path: Path) -> tuple[int, int]:
        if image_path.is_file():
            with Image.open(image_path) as image:  # reads the header only
                return image.size
        return self.image_size

    def _frame(self, frame_id, points, label: KittiLabel, calib: KittiCalib, image_size, source) -> Frame:
        is_dontcare = np.array([n == DONT_CARE for n in label.names], dtype=bool)
        objects = label.select(~is_dontcare)
        boxes = calib.camera_boxes_to_lidar(objects.location, objects.dimensions, objects.rotation_y).astype(np.float32)
        num_points = count_points_in_boxes(points, boxes)

        mapped = np.array([n in self.class_map for n in objects.names], dtype=bool)
        box_index = np.full(len(objects), -1, dtype=np.int64)
        box_index[mapped] = np.arange(int(mapped.sum()))
        labels = np.array([self.class_map[n] for n in objects.names if n in self.class_map], dtype=np.int64)

        ignore = [boxes[np.array([self._is_ignored_neighbour(n) for n in objects.names], dtype=bool)]]
        dontcare = label.select(is_dontcare)
        if self.dontcare_regions and len(dontcare):
            ignore.append(self._dontcare_boxes(points, dontcare.bbox, calib))
        ignore_boxes = np.concatenate(ignore).reshape(-1, 7).astype(np.float32)

        truth = KittiGroundTruth(
            names=objects.names,
            boxes=boxes,
            truncated=objects.truncated,
            occluded=objects.occluded,
            alpha=objects.alpha,
            bbox=objects.bbox,
            difficulty=kitti_difficulty(objects.bbox, objects.occluded, objects.truncated),
            num_points=num_points,
            box_index=box_index,
            dontcare_bbox=dontcare.bbox.astype(np.float32),
            calib=calib,
            image_size=tuple(image_size),
            origin_height=self.origin_height,
        )
        return Frame(
            points=torch.from_numpy(points_to_model(points, POINT_FEATURES, 1.0, self.origin_height, source)),
            boxes=torch.from_numpy(boxes_to_model(boxes[mapped], self.origin_height)),
            labels=torch.from_numpy(labels),
            num_points=torch.from_numpy(num_points[mapped]),
            difficulty=torch.from_numpy(difficulty_from_points(num_points[mapped])),
            frame_id=frame_id,
            ignore_boxes=torch.from_numpy(boxes_to_model(ignore_boxes, self.origin_height)),
            meta={"kitti": truth, "source": str(source)},
        )

    def _is_ignored_neighbour(self, name: str) -> bool:
        return name not in self.class_map and NEIGHBOUR_CLASSES.get(name) in self.class_map

    def _dontcare_boxes(self, points: np.ndarray, rectangles: np.ndarray, calib: KittiCalib) -> np.ndarray:
        """One ignore box per DontCare rectangle. The rectangle marks unlabelled objects, which
        hide what lies behind them, so the nearest return inside it is on them (ground in front
        of an object projects below the rectangle): the region is the rectangle's frustum from
        just before that return to ``dontcare_depth`` behind it. A rectangle no return falls
        into has nothing to ignore and gets no box."""
        uv, depth = calib.rect_to_image(calib.lidar_to_rect(points))
        regions = []
        for left, top, right, bottom in rectangles.astype(np.float64):
            inside = (depth > 0) & (uv[:, 0] >= left) & (uv[:, 0] <= right) & (uv[:, 1] >= top) & (uv[:, 1] <= bottom)
            inside &= depth <= self.max_dontcare_depth
            if not inside.any():
                continue
            nearest = float(depth[inside].min())
            near = max(nearest - _DONTCARE_MARGIN, _DONTCARE_MARGIN)
            regions.append(calib.frustum_box(np.array([left, top, right, bottom]), near, nearest + self.dontcare_depth))
        return np.array(regions, dtype=np.float64).reshape(-1, 7)


def _split_dir(root: Path, split: str) -> Path:
    if split not in ("train", "val", "trainval", "test"):
        raise ValueError(f"split must be 'train', 'val', 'trainval' or 'test', got {split!r}")
    if any((root / d).is_dir() for d in POINTS_DIRS):
        return root
    folder = root / ("testing" if split == "test" else "training")
    if not folder.is_dir():
        raise ValueError(f"KITTI root {root} has no {folder.name}/ folder (and no velodyne/ inside it)")
    return folder


def _points_dir_name(split_dir: Path, points_dir: str | None) -> str:
    if points_dir is not None:
        if points_dir not in POINTS_DIRS:
            raise ValueError(f"points_dir must be one of {POINTS_DIRS}, got {points_dir!r}")
        if not (split_dir / points_dir).is_dir():
            raise ValueError(f"{split_dir / points_dir} is not a folder")
        return points_dir
    for name in POINTS_DIRS:
        if (split_dir / name).is_dir():
            return name
    raise ValueError(f"{split_dir} has neither velodyne/ nor velodyne_reduced/")


def _empty_label() -> KittiLabel:
    return KittiLabel(
        names=(),
        truncated=np.zeros(0, np.float32),
        occluded=np.zeros(0, np.int64),
        alpha=np.zeros(0, np.float32),
        bbox=np.zeros((0, 4), np.float32),
        dimensions=np.zeros((0, 3)),
        location=np.zeros((0, 3)),
        rotation_y=np.zeros(0),
    )
