"""Checkpoint files: round trip, truncation and corruption are caught, writes are atomic."""

from __future__ import annotations

import pytest
import torch

from pillar_od import checkpoint as ckpt
from pillar_od.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def content(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "step": 7 + seed,
        "model": {"w": torch.randn(64, 64, generator=g), "b": torch.randn(64, generator=g).bfloat16()},
        "config": {"name": "x", "train": {"lr": 3e-3, "views": ["bev", "cyv"]}},
        "rng": {"python": (3, tuple(range(5)), None)},
    }


def test_round_trip(tmp_path):
    path = save_checkpoint(tmp_path / "last.pt", content())
    loaded = load_checkpoint(path)
    assert loaded["step"] == 7 and loaded["config"] == content()["config"]
    torch.testing.assert_close(loaded["model"]["w"], content()["model"]["w"])
    assert loaded["model"]["b"].dtype == torch.bfloat16
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left behind


def test_truncated_file_is_a_clear_error(tmp_path):
    path = save_checkpoint(tmp_path / "last.pt", content())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt.*earlier checkpoint"):
        load_checkpoint(path)


def test_damaged_bytes_are_caught_by_the_checksum(tmp_path):
    path = save_checkpoint(tmp_path / "last.pt", content())
    data = bytearray(path.read_bytes())
    # Flip bytes inside the tensor data (the zip stores them uncompressed; torch.load alone
    # would return the damaged values silently).
    raw = content()["model"]["w"].numpy().tobytes()
    at = bytes(data).find(raw[:64])
    assert at > 0
    data[at + 100 : at + 108] = bytes(b ^ 0xFF for b in data[at + 100 : at + 108])
    path.write_bytes(bytes(data))
    torch.load(path, weights_only=True)  # unzips fine...
    with pytest.raises(CheckpointError, match="corrupt: its contents do not match the checksum"):
        load_checkpoint(path)  # ...but is refused


def test_missing_and_foreign_files(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a pillar-od checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_a_failed_write_leaves_the_previous_checkpoint_intact(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "last.pt", content(0))
    before = path.read_bytes()
    real_save = torch.save

    def save_half_then_fail(obj, f, *a, **k):
        real_save(obj, f, *a, **k)
        f.truncate(f.tell() // 2)
        raise OSError("No space left on device")

    monkeypatch.setattr(ckpt.torch, "save", save_half_then_fail)
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(path, content(1))
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert load_checkpoint(path)["step"] == 7
    assert not list(tmp_path.glob(".*tmp*"))


def test_digest_sees_every_value():
    base = ckpt.content_digest(content())
    changed = content()
    changed["config"]["train"]["lr"] = 3e-4
    assert ckpt.content_digest(changed) != base
    changed = content()
    changed["model"]["w"][3, 3] += 1e-6
    assert ckpt.content_digest(changed) != base
    assert ckpt.content_digest(content()) == base
