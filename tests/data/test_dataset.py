"""The FrameDataset interface: indexing, transforms and their random generators."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from pillar_od.data import Frame, FrameDataset, collate
from pillar_od.data.custom import CustomDataset
from pillar_od.data.kitti import KittiDataset
from pillar_od.data.waymo import WaymoDataset


def make_frame(index: int) -> Frame:
    points = torch.full((3 + index, 5), float(index))
    return Frame(
        points=points,
        boxes=torch.zeros(0, 7),
        labels=torch.zeros(0, dtype=torch.int64),
        num_points=torch.zeros(0, dtype=torch.int64),
        difficulty=torch.zeros(0, dtype=torch.int64),
        frame_id=f"f{index}",
    )


class Numbers(FrameDataset):
    def __len__(self) -> int:
        return 5

    def load_frame(self, index: int) -> Frame:
        return make_frame(index)


def draw(frame: Frame, rng: np.random.Generator) -> Frame:
    """A transform that records one draw of its generator in the frame's meta."""
    return frame.with_(meta={"draw": float(rng.random())})


def test_indexing_and_errors():
    dataset = Numbers()
    assert len(dataset) == 5 and dataset[4].frame_id == "f4" and dataset[-1].frame_id == "f4"
    with pytest.raises(IndexError):
        dataset[5]
    with pytest.raises(TypeError):
        dataset["0"]
    with pytest.raises(ValueError, match="transform"):
        Numbers(transform=3)
    with pytest.raises(ValueError, match="augment_seed"):
        Numbers(augment_seed=-1)
    with pytest.raises(TypeError):
        FrameDataset()  # abstract


def test_seeded_transforms_depend_on_seed_epoch_and_index_only():
    a, b = Numbers(transform=draw, augment_seed=1), Numbers(transform=draw, augment_seed=1)
    assert a[2].meta["draw"] == b[2].meta["draw"]
    assert a[2].meta["draw"] != a[3].meta["draw"]
    assert Numbers(transform=draw, augment_seed=2)[2].meta["draw"] != a[2].meta["draw"]
    first = a[2].meta["draw"]
    a.set_epoch(1)
    assert a[2].meta["draw"] != first
    with pytest.raises(ValueError, match="epoch"):
        a.set_epoch(-1)


def test_unseeded_transforms_follow_torch_seed():
    torch.manual_seed(5)
    x = Numbers(transform=draw)[1].meta["draw"]
    torch.manual_seed(5)
    assert Numbers(transform=draw)[1].meta["draw"] == x
    torch.manual_seed(6)
    assert Numbers(transform=draw)[1].meta["draw"] != x


def test_seeded_augmentation_is_the_same_with_any_number_of_workers():
    dataset = Numbers(transform=draw, augment_seed=3)
    serial = [f.meta["draw"] for f in dataset]
    loader = torch.utils.data.DataLoader(dataset, batch_size=2, num_workers=2, collate_fn=collate)
    parallel = [f.meta["draw"] for batch in loader for f in batch.frames]
    assert parallel == serial


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda root: KittiDataset(root), "KITTI root {} is not a folder"),
        (lambda root: WaymoDataset(root), "Waymo root {} is not a folder"),
        (lambda root: CustomDataset(root, {"car": 1}), "custom dataset root {} has no points/ folder"),
    ],
    ids=["kitti", "waymo", "custom"],
)
def test_dataset_roots_expand_the_home_directory(make, message, tmp_path, monkeypatch):
    """``--set data.kitti.roots=[~/kitti]`` reaches the dataset with its tilde (the shell
    expands none after "="): the root is the user's folder, as the error names it."""
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(ValueError, match=re.escape(message.format(tmp_path / "nowhere"))):
        make("~/nowhere")
