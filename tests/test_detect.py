"""Inference: pillar_od.Detector on arrays and tensors, tools/detect.py on point files,
tools/eval.py on a checkpoint."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

import pillar_od
from pillar_od.config import load_config
from pillar_od.data.build import build_dataset

from .data.test_custom import pcd_header
from .tools import FAST_RUN, load_tool

train, detect, evaluate = load_tool("train"), load_tool("detect"), load_tool("eval")

# Decoding keeps every candidate, so even a barely trained model returns boxes.
RUN = FAST_RUN + ["train.steps=2", "data.num_workers=0", "decode.score_threshold=0.0", "decode.pre_nms_top_k=64"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert train.main(["--out", str(out), *[a for s in RUN for a in ("--set", s)]]) == 0
    return out / "last.pt"


@pytest.fixture(scope="module")
def cloud():
    config = load_config("synthetic_tiny", RUN)
    return build_dataset(config.data, "val")[0].points.numpy()


def test_detector_api_numpy_in_numpy_out_tensor_in_tensor_out(checkpoint, cloud):
    detector = pillar_od.Detector.from_checkpoint(checkpoint, device="cpu")
    boxes, scores, labels = detector.detect(cloud)
    assert isinstance(boxes, np.ndarray) and boxes.shape[1] == 7 and len(boxes) == len(scores) == len(labels) > 0
    assert np.all(np.diff(scores) <= 0) and set(labels.tolist()) == {1}
    t_boxes, t_scores, _ = detector.detect(torch.from_numpy(cloud))
    assert isinstance(t_boxes, torch.Tensor)
    np.testing.assert_allclose(t_boxes.numpy(), boxes, rtol=1e-5, atol=1e-5)


def test_bad_points_dropped_with_a_count_far_points_ignored_empty_gives_nothing(checkpoint, cloud):
    detector = pillar_od.Detector.from_checkpoint(checkpoint, device="cpu")
    reference = detector.detect(cloud)
    bad = np.full((3, 5), np.nan, dtype=np.float32)
    bad[1, 0] = np.inf
    far = np.array([[500.0, 0.0, 0.0, 0.1, 0.1], [0.0, 0.0, 50.0, 0.1, 0.1]], dtype=np.float32)
    with pytest.warns(RuntimeWarning, match="dropped 3 of"):
        noisy = detector.detect(np.concatenate([cloud, bad, far]))
    for a, b in zip(reference, noisy):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    boxes, scores, labels = detector.detect(np.zeros((0, 5), dtype=np.float32))
    assert boxes.shape == (0, 7) and scores.shape == (0,) and labels.shape == (0,)
    with pytest.raises(ValueError, match=r"points must be \[N, 3 \+ F\]"):
        detector.detect(np.zeros((4, 2), dtype=np.float32))


def test_detector_maps_features_by_name(checkpoint, cloud):
    detector = pillar_od.Detector.from_checkpoint(checkpoint, device="cpu")
    reference = detector.detect(cloud)
    swapped = np.ascontiguousarray(cloud[:, [0, 1, 2, 4, 3]])
    for a, b in zip(reference, detector.detect(swapped, feature_names=["elongation", "intensity"])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    # A ring column the model does not take is dropped, a missing elongation is zero; both warned.
    with_ring = np.concatenate([cloud[:, :4], np.full((len(cloud), 1), 31.0, np.float32)], axis=1)
    without_elongation = np.concatenate([cloud[:, :4], np.zeros((len(cloud), 1), np.float32)], axis=1)
    with (
        pytest.warns(RuntimeWarning, match=r"no feature\(s\) \['elongation'\]"),
        pytest.warns(RuntimeWarning, match=r"feature\(s\) \['ring'\] not used"),
    ):
        named = detector.detect(with_ring, feature_names=["intensity", "ring"])
    for a, b in zip(detector.detect(without_elongation), named):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"5 columns, but x, y, z and the features \['intensity'\] are 4"):
        detector.detect(cloud, feature_names=["intensity"])
    t_boxes, _, _ = detector.detect(torch.from_numpy(swapped), feature_names=["elongation", "intensity"])
    np.testing.assert_allclose(t_boxes.numpy(), reference[0], rtol=1e-5, atol=1e-5)


def test_points_outside_the_range_are_dropped_before_the_model_in_chunks(checkpoint, cloud, monkeypatch):
    # A map-sized cloud: the model (its decoration, every per-point buffer) must only see the
    # points over its grid, and the input checks run in bounded chunks.
    detector = pillar_od.Detector.from_checkpoint(checkpoint, device="cpu")
    reference = detector.detect(cloud)
    rng = np.random.default_rng(0)
    far = rng.uniform(-400, 400, (20_000, 5)).astype(np.float32)
    far[:, 0] += np.where(far[:, 0] >= 0, 100, -100)  # |x| > 100 m: outside the 32 m grid
    big = np.concatenate([far[:10_000], cloud, far[10_000:]])
    seen = []
    forward = detector.model.forward
    monkeypatch.setattr(detector.model, "forward", lambda p, *a, **k: seen.append(len(p)) or forward(p, *a, **k))
    monkeypatch.setattr(pillar_od.inference, "CHUNK_ROWS", 4096)
    result = detector.detect(big.astype(np.float64))  # float64 in: converted chunk by chunk
    in_range = int(detector.model.in_range(torch.from_numpy(cloud)).sum())
    assert in_range > 0 and seen == [in_range]
    for a, b in zip(reference, result):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", ["bin5", "bin4", "npy", "npz", "pcd"])
def test_detect_tool_end_to_end(checkpoint, cloud, tmp_path, kind, capsys):
    args = ["--out", str(tmp_path / "out"), "--score-threshold", "0", "--device", "cpu"]
    if kind == "bin5":
        path = tmp_path / "cloud.bin"
        cloud.astype(np.float32).tofile(path)
        args += ["--bin-columns", "5"]
    elif kind == "bin4":
        path = tmp_path / "cloud.bin"
        np.ascontiguousarray(cloud[:, :4]).astype(np.float32).tofile(path)
        args += ["--bin-columns", "4", "--point-features", "intensity"]
    elif kind == "npy":
        path = tmp_path / "cloud.npy"
        np.save(path, cloud)
    elif kind == "npz":
        path = tmp_path / "cloud.npz"
        np.savez(path, points=cloud)
    else:
        path = tmp_path / "cloud.pcd"
        # Fields in another order than the model's inputs: PCD fields are taken by name.
        fields = ["x", "y", "z", "elongation", "intensity"]
        header = pcd_header(fields, [4] * 5, ["F"] * 5, [1] * 5, len(cloud), "binary")
        path.write_bytes(header + np.ascontiguousarray(cloud[:, [0, 1, 2, 4, 3]], dtype=np.float32).tobytes())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert detect.main([str(checkpoint), str(path), *args]) == 0
    zeroed = [w for w in caught if "no feature(s) ['elongation']" in str(w.message)]
    assert bool(zeroed) == (kind == "bin4")
    result = json.loads((tmp_path / "out" / "cloud.json").read_text())
    assert len(result["boxes"]) == len(result["scores"]) == len(result["labels"]) > 0
    assert all(len(b) == 7 for b in result["boxes"]) and result["label_names"][0] == "VEHICLE"
    assert (tmp_path / "out" / "cloud_bev.png").stat().st_size > 1000


def test_detect_tool_never_guesses_bin_columns(checkpoint, cloud, tmp_path, capsys):
    # A 4-column sweep whose value count also divides by 5 used to be read as 5 columns.
    sweep = np.ascontiguousarray(cloud[:100, :4]).astype(np.float32)  # 400 values = 80 rows of 5
    path = tmp_path / "sweep.bin"
    sweep.tofile(path)
    assert detect.main([str(checkpoint), str(path), "--device", "cpu", "--out", str(tmp_path)]) == 2
    assert "a .bin file does not say how many float32 values a row has" in capsys.readouterr().err
    with pytest.warns(RuntimeWarning, match=r"no feature\(s\) \['elongation'\]"):
        assert (
            detect.main(
                [
                    str(checkpoint),
                    str(path),
                    "--device",
                    "cpu",
                    "--bin-columns",
                    "4",
                    "--point-features",
                    "intensity",
                    "--out",
                    str(tmp_path),
                ]
            )
            == 0
        )
    odd = tmp_path / "odd.bin"
    np.zeros(7, dtype=np.float32).tofile(odd)
    assert detect.main([str(checkpoint), str(odd), "--bin-columns", "4", "--point-features", "intensity"]) == 2
    assert "size 28 bytes is not a multiple of the row width 16 bytes" in capsys.readouterr().err
    (tmp_path / "three.bin").write_bytes(b"abc")
    assert detect.main([str(checkpoint), str(tmp_path / "three.bin"), "--bin-columns", "5"]) == 2
    assert "size 3 bytes is not a multiple" in capsys.readouterr().err
    # Unnamed columns are taken as the model's features only if there are exactly as many.
    assert detect.main([str(checkpoint), str(path), "--bin-columns", "4"]) == 2
    assert "has 4 columns; x, y, z and the point_features ['intensity', 'elongation'] need 5" in capsys.readouterr().err
    wide = tmp_path / "wide.npy"
    np.save(wide, np.zeros((10, 6), np.float32))
    assert detect.main([str(checkpoint), str(wide)]) == 2
    assert "has 6 columns, not the 5 of x, y, z and ['intensity', 'elongation']" in capsys.readouterr().err


def test_detect_tool_maps_features_by_name_and_converts_scale_and_height(checkpoint, cloud, tmp_path):
    reference = pillar_od.Detector.from_checkpoint(checkpoint, device="cpu").detect(cloud)
    # nuScenes-like: x, y, z, intensity on 0-255, ring; frame origin 1.8 m above the ground;
    # elongation absent, in a different column order than the model's inputs.
    ring = np.arange(len(cloud), dtype=np.float32) % 32
    shifted = np.stack([cloud[:, 0], cloud[:, 1], cloud[:, 2] - 1.8, ring, cloud[:, 4], cloud[:, 3] * 255], axis=1)
    path = tmp_path / "sweep.bin"
    shifted.astype(np.float32).tofile(path)
    with pytest.warns(RuntimeWarning, match=r"feature\(s\) \['ring'\] not used by the model"):
        assert (
            detect.main(
                [
                    str(checkpoint),
                    str(path),
                    "--device",
                    "cpu",
                    "--out",
                    str(tmp_path),
                    "--score-threshold",
                    "0",
                    "--bin-columns",
                    "6",
                    "--point-features",
                    "ring",
                    "elongation",
                    "intensity",
                    "--intensity-scale",
                    "255",
                    "--origin-height",
                    "1.8",
                ]
            )
            == 0
        )
    result = json.loads((tmp_path / "sweep.json").read_text())
    boxes = np.array(result["boxes"])
    expected = reference[0][reference[1] >= 0].copy()
    expected[:, 2] -= 1.8  # written in the file's frame
    np.testing.assert_allclose(boxes, expected.round(4), atol=2e-3)


def test_detect_tool_point_chunk_gives_the_same_boxes(checkpoint, cloud, tmp_path, capsys):
    """--point-chunk bounds memory without changing the boxes; a negative one is refused."""
    path = tmp_path / "cloud.npy"
    np.save(path, cloud)
    results = []
    for chunk in ("0", "500"):
        out = tmp_path / f"out{chunk}"
        args = [str(checkpoint), str(path), "--out", str(out), "--score-threshold", "0", "--device", "cpu"]
        assert detect.main([*args, "--point-chunk", chunk]) == 0
        results.append(json.loads((out / "cloud.json").read_text()))
    assert len(cloud) > 2 * 500 and len(results[0]["boxes"]) > 0
    np.testing.assert_allclose(results[1]["boxes"], results[0]["boxes"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(results[1]["scores"], results[0]["scores"], rtol=1e-5, atol=1e-6)
    assert detect.main([str(checkpoint), str(path), "--device", "cpu", "--point-chunk", "-1"]) == 2
    assert "--point-chunk must be >= 0" in capsys.readouterr().err


def test_detect_tool_static_frame_path_gives_the_same_boxes(checkpoint, cloud, tmp_path, capsys):
    """--capacity runs the static-shape path, --no-fold-batch-norm the model's layers as
    trained (the default folds them): the same boxes; --cuda-graph needs CUDA."""
    path = tmp_path / "cloud.npy"
    np.save(path, cloud)
    results = []
    capacity = ["--capacity", str(len(cloud) + 1000)]
    for extra in ([], capacity, [*capacity, "--no-fold-batch-norm"], ["--no-fold-batch-norm"]):
        out = tmp_path / f"out{len(results)}"
        args = [str(checkpoint), str(path), "--out", str(out), "--score-threshold", "0", "--device", "cpu"]
        assert detect.main([*args, *extra]) == 0
        results.append(json.loads((out / "cloud.json").read_text()))
    assert len(results[0]["boxes"]) > 0
    for result in results[1:]:
        np.testing.assert_allclose(result["boxes"], results[0]["boxes"], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(result["scores"], results[0]["scores"], rtol=1e-5, atol=1e-6)
        assert result["labels"] == results[0]["labels"]
    assert detect.main([str(checkpoint), str(path), "--device", "cpu", "--capacity", "0"]) == 2
    assert "capacity must be a positive int" in capsys.readouterr().err
    assert detect.main([str(checkpoint), str(path), "--device", "cpu", "--capacity", "10", "--cuda-graph"]) == 2
    assert "cuda_graph=True needs a CUDA device" in capsys.readouterr().err


def test_detect_tool_errors_are_clear(checkpoint, tmp_path, capsys):
    odd = tmp_path / "odd.npy"
    np.save(odd, np.zeros((4, 5), np.float32))
    broken = tmp_path / "broken.pt"
    broken.write_bytes(checkpoint.read_bytes()[:1000])
    assert detect.main([str(broken), str(odd)]) == 2
    assert "truncated or corrupt" in capsys.readouterr().err
    assert detect.main([str(checkpoint), str(tmp_path), "--device", "cpu"]) == 2
    assert f"{tmp_path} is a folder; give one point file" in capsys.readouterr().err
    assert detect.main([str(checkpoint), str(tmp_path / "absent.npy"), "--device", "cpu"]) == 2
    assert "absent.npy does not exist" in capsys.readouterr().err
    assert detect.main([str(checkpoint), str(odd), "--device", "tpu"]) == 2
    assert "--device must be cpu or cuda" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert detect.main([str(checkpoint), str(odd), "--device", "cuda"]) == 2
        assert "--device cuda: CUDA is not available" in capsys.readouterr().err
    truncated = tmp_path / "cloud.npz"
    np.savez_compressed(truncated, points=np.zeros((100, 5), np.float32))
    truncated.write_bytes(truncated.read_bytes()[:50])
    assert detect.main([str(checkpoint), str(truncated), "--device", "cpu"]) == 2
    assert "cloud.npz: not a readable .npz file" in capsys.readouterr().err


def test_eval_tool_runs_a_checkpoint_over_the_validation_split(checkpoint, tmp_path, capsys):
    out = tmp_path / "metrics.json"
    assert (
        evaluate.main(["--checkpoint", str(checkpoint), "--box-type", "both", "--json", str(out), "--device", "cpu"])
        == 0
    )
    text = capsys.readouterr().out
    assert "over 2 frames of split 'val'" in text and "BEV AP (IoU=0.7)" in text
    metrics = json.loads(out.read_text())
    assert set(metrics) == {"bev", "3d"} and "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1" in metrics["bev"]


def test_eval_tool_breakdown_of_a_checkpoint_and_evaluate_detector_writes_it(checkpoint, tmp_path, capsys):
    from pillar_od.evaluation import evaluate_detector

    out = tmp_path / "bd"
    # No --classes: a checkpoint's table and breakdown hold the classes the model detects
    # (the frames also hold pedestrians and cyclists).
    args = ["--checkpoint", str(checkpoint), "--breakdown", str(out), "--device", "cpu"]
    assert evaluate.main(args) == 0
    text = capsys.readouterr().out
    assert "Error breakdown" in text and "VEHICLE:" in text
    saved = json.loads((out / "breakdown.json").read_text())
    assert saved["classes"] == ["VEHICLE"] and saved["counts"]["VEHICLE"]["predictions"] > 0
    assert (out / "breakdown.png").stat().st_size > 1000

    detector = pillar_od.Detector.from_checkpoint(checkpoint, device="cpu")
    frames = build_dataset(detector.config.data, "val")
    result = evaluate_detector(
        detector.model, frames, detector.config, torch.device("cpu"), out_dir=tmp_path / "ev", breakdown=True
    )
    assert result.breakdown.to_dict() == saved  # the same detections give the same breakdown
    assert (tmp_path / "ev" / "breakdown.txt").read_text() == (out / "breakdown.txt").read_text()
    assert result.breakdown.baseline["bev"]["VEHICLE"]["AP"] == result.headline("VEHICLE", "bev")
