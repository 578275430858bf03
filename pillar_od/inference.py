"""Running a trained detector on raw point clouds.

    from pillar_od import Detector
    detector = Detector.from_checkpoint("runs/synthetic_tiny/last.pt")
    boxes, scores, labels = detector.detect(points)     # points: [N, 3 + F] array or tensor
    boxes, scores, labels = detector.detect(points, feature_names=["intensity", "ring"])

``boxes [D, 7]`` are ``(x, y, z, l, w, h, heading)`` in the points' frame, ``scores [D]`` in
[0, 1], ``labels [D]`` Waymo type ids, best first; numpy in gives numpy out, a tensor gives
tensors on that tensor's device. The checkpoint's EMA weights are used when present (they
are what training evaluated).

Input handling (:meth:`Detector.prepare_points`), in passes of :data:`CHUNK_ROWS` rows so
that a cloud of tens of millions of points costs little more than the points the model keeps:
rows with NaN or infinite values are dropped with a warning that counts them; points outside
the model's range are dropped before anything is copied to the model's device or decorated
(the model would crop them anyway); an empty cloud gives no boxes. Feature columns are mapped
by name when ``feature_names`` says what the columns after x, y, z are (the model's inputs are
the checkpoint's ``data`` point features): one the model takes but the cloud lacks is zero,
one the cloud has but the model does not take is dropped (both warned). Without names the
columns are taken by position: fewer than the model's are padded with zeros (warned), extra
ones dropped (warned).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from .checkpoint import load_checkpoint
from .config import Config, config_from_dict
from .data.conventions import named_feature_columns
from .model import PillarOD
from .model.detector import check_point_chunk
from .task import Detections, build_task

# Rows per pass of the input checks (finite, in range, feature mapping): bounds their
# temporaries to a few tens of MB whatever the cloud's size.
CHUNK_ROWS = 1 << 20
#: Default :attr:`Detector.point_chunk`: above this many kept points the network's point-wise
#: stages run in chunks (a Waymo frame has ~180 k points and never does; an aggregated or
#: mapped cloud of millions stays within a few GiB: docs/benchmarks.md).
POINT_CHUNK = 1 << 20


def feature_columns(
    width: int, feature_names: Sequence[str] | None, model_features: Sequence[str], source: str = "points"
) -> list[int]:
    """For each of the model's ``3 + F`` inputs, the column of a ``[N, width]`` cloud that
    feeds it, -1 for a zero column. ``feature_names`` name the cloud's columns after x, y, z
    (then there must be exactly that many); None takes them by position. Warns about
    features filled with zeros or dropped; ``source`` names the cloud in the messages."""
    model_features = list(model_features)
    if feature_names is None:
        have = width - 3
        if have < len(model_features):
            warnings.warn(
                f"{source} have {have} feature columns, the model was trained with {len(model_features)}; "
                "padding the missing ones with zeros",
                RuntimeWarning,
                stacklevel=4,
            )
        elif have > len(model_features):
            warnings.warn(
                f"{source} have {have} feature columns, the model uses {len(model_features)}; ignoring the rest",
                RuntimeWarning,
                stacklevel=4,
            )
        return [c if c < width else -1 for c in range(3 + len(model_features))]
    return named_feature_columns(width, feature_names, model_features, source, stacklevel=4)


class Detector:
    """A trained :class:`PillarOD` with its decoding, in evaluation mode."""

    def __init__(
        self,
        model: PillarOD,
        config: Config,
        device: torch.device | str | None = None,
        point_chunk: int | None = POINT_CHUNK,
    ):
        """``point_chunk``: clouds with more kept points than this run the network's
        point-wise stages this many points at a time (:meth:`PillarOD.forward`; same
        detections, bounded memory); None runs every cloud at once."""
        self.point_chunk = check_point_chunk(point_chunk)
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.config = config
        self.task = build_task(config)
        self.model = model.to(self.device).eval()
        if model.channels_last:
            # Module.to takes memory_format (torch's overloads for it omit the keyword).
            self.model = self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: torch.device | str | None = None,
        use_ema: bool = True,
        point_chunk: int | None = POINT_CHUNK,
    ) -> Detector:
        """Loads a training checkpoint (``tools/train.py``); ``device`` defaults to CUDA when
        available. Raises :class:`pillar_od.checkpoint.CheckpointError` for a bad file."""
        content = load_checkpoint(path)
        config = config_from_dict(content["config"])
        model = PillarOD(config.model)
        weights = content["ema"] if use_ema and content.get("ema") is not None else content["model"]
        model.load_state_dict(weights)
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        return cls(model, config, device, point_chunk)

    @torch.no_grad()
    def detect_batch(self, clouds: list[torch.Tensor]) -> list[Detections]:
        """Detections of several clouds (each ``[N_i, 3 + F]``, already cleaned) at once."""
        if not clouds:
            return []
        counts = torch.tensor([c.shape[0] for c in clouds])
        # One cloud (detect()): no concatenated copy of it.
        points = clouds[0].to(self.device) if len(clouds) == 1 else torch.cat([c.to(self.device) for c in clouds])
        point_batch = torch.repeat_interleave(torch.arange(len(clouds)), counts).to(self.device)
        results = self.task.predict(self.model(points, point_batch, len(clouds), point_chunk=self.point_chunk))
        return [Detections.empty(self.device) if n == 0 else r for r, n in zip(results, counts.tolist())]

    @torch.no_grad()
    def prepare_points(
        self, points, feature_names: Sequence[str] | None = None, source: str = "points"
    ) -> torch.Tensor:
        """``[M, 3 + F]`` float32 on the input's device: the finite rows of ``points [N, 3 + C]``
        (numpy array or tensor, any float dtype) that lie in the model's range, with the model's
        feature columns (by name with ``feature_names``, else by position; see the module
        docstring). Works through the cloud :data:`CHUNK_ROWS` rows at a time and copies only
        the kept rows. ``source`` names the cloud in warnings and errors."""
        if isinstance(points, np.ndarray):
            points = torch.from_numpy(points)  # shares the memory: nothing is copied yet
        elif not isinstance(points, torch.Tensor):
            raise ValueError(f"points must be a numpy array or a torch tensor, got {type(points).__name__}")
        if points.dim() != 2 or points.shape[1] < 3:
            raise ValueError(f"points must be [N, 3 + F] (x, y, z, features), got shape {tuple(points.shape)}")
        if not points.is_floating_point():
            raise ValueError(f"points must be a float array, got {points.dtype}")
        model_features = self.config.data.source.point_features
        columns = feature_columns(points.shape[1], feature_names, model_features, source)
        present = [k for k, c in enumerate(columns) if c >= 0]
        source_columns = torch.tensor([columns[k] for k in present], device=points.device)
        target = torch.tensor(present, device=points.device)
        kept, bad = [], 0
        for start in range(0, points.shape[0], CHUNK_ROWS):
            chunk = points[start : start + CHUNK_ROWS]
            cloud = chunk.new_zeros((chunk.shape[0], len(columns)), dtype=torch.float32)
            cloud[:, target] = chunk.index_select(1, source_columns).float()
            finite = torch.isfinite(cloud).all(dim=1)
            bad += int((~finite).sum())
            kept.append(cloud[finite & self.model.in_range(cloud)])
        if bad:
            warnings.warn(
                f"{source}: dropped {bad} of {points.shape[0]} points with NaN or infinite values",
                RuntimeWarning,
                stacklevel=3,
            )
        if not kept:
            return points.new_zeros((0, len(columns)), dtype=torch.float32)
        return kept[0] if len(kept) == 1 else torch.cat(kept)

    def detect(self, points, feature_names: Sequence[str] | None = None):
        """``(boxes [D, 7], scores [D], labels [D])`` of one point cloud ``[N, 3 + C]`` (numpy
        array or tensor) whose columns after x, y, z are named ``feature_names`` (None: the
        model's, by position); see the module docstring for input handling."""
        as_numpy = isinstance(points, np.ndarray)
        cloud = self.prepare_points(points, feature_names)
        source_device = torch.device("cpu") if as_numpy else points.device
        result = Detections.empty() if cloud.shape[0] == 0 else self.detect_batch([cloud])[0]
        if as_numpy:
            r = result.to("cpu")
            return r.boxes.numpy(), r.scores.numpy(), r.labels.numpy()
        r = result.to(source_device)
        return r.boxes, r.scores, r.labels
