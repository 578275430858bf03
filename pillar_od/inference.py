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

The static-shape frame path (``Detector(..., capacity=N)``): the prepared points are copied
into buffers of ``capacity`` rows and the network runs with a point mask
(``PillarOD.forward(point_mask=...)``) and the padded decoding
(:meth:`DetectionTask.predict_padded`): no shape depends on the data and nothing is read
back to the host until the detections are unpadded. With ``cuda_graph=True`` (CUDA only)
that whole frame, network, decoding and NMS, is captured once per batch size (and autocast
dtype) as a CUDA graph and replayed: one launch instead of hundreds of small kernels;
``compile_frame=True`` first compiles the frame as one graph (``torch.compile(fullgraph=True)``
through the ops' fake kernels), fusing the element-wise chains (decoration, norms,
activations) into fewer kernels. The detections are those of the default path (to float rounding in the MLPs, whose kernels
block by row count). A batch with more points than ``capacity`` runs the default path, with
a warning.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from .checkpoint import load_checkpoint
from .config import Config, config_from_dict
from .data.conventions import named_feature_columns
from .model import PillarOD
from .model.detector import check_point_chunk
from .model.folding import fold_batch_norms
from .task import Detections, DetectionTask, build_task
from .task.decode import PaddedDetections

T = TypeVar("T")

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


class StaticFrames:
    """The static-shape frame path of a :class:`Detector` for one batch size: input buffers
    of ``capacity`` rows, the masked forward and the padded decoding, optionally captured as
    a CUDA graph (see the module docstring).

    ``StaticFrames(model, task, capacity, width, batch_size, device, cuda_graph, compile_frame,
    compile_options)(clouds)``
    takes ``batch_size`` prepared clouds ``[N_i, width]`` on any device (``sum N_i <=
    capacity``) and returns their :class:`~pillar_od.task.decode.PaddedDetections`, which
    the next call overwrites when a graph runs (copy or unpad them first)."""

    def __init__(
        self,
        model: PillarOD,
        task: DetectionTask,
        capacity: int,
        width: int,
        batch_size: int,
        device: torch.device,
        cuda_graph: bool = False,
        compile_frame: bool = False,
        compile_options: dict[str, Any] | None = None,
    ):
        self.model, self.task, self.capacity, self.batch_size = model, task, capacity, batch_size
        self.points = torch.zeros((capacity, width), device=device)
        self.point_batch = torch.zeros(capacity, dtype=torch.int64, device=device)
        self.count = torch.zeros((), dtype=torch.int64, device=device)
        self.rows = torch.arange(capacity, device=device)
        self.cuda_graph = cuda_graph
        # One graph for the whole frame (static shapes: no recompilation across frames).
        self._run = (
            torch.compile(self._frame, fullgraph=True, dynamic=False, options=compile_options)
            if compile_frame
            else self._frame
        )
        self.graph: torch.cuda.CUDAGraph | None = None
        self.output: PaddedDetections | None = None

    def _frame(self) -> PaddedDetections:
        """The whole frame on the buffers: nothing here reads back to the host."""
        mask = self.rows < self.count
        output = self.model(self.points, self.point_batch, self.batch_size, point_mask=mask)
        return self.task.predict_padded(output)

    def _capture(self) -> None:
        # Autocast's cache of cast weights is off meanwhile: a capture that read a cached cast
        # would not record the cast, and the replay would read the cache's memory after the
        # caller's autocast region freed it. With the cache off the casts are in the graph.
        device = self.points.device
        enabled = torch.is_autocast_enabled(device.type)
        autocast = torch.autocast(
            device.type, dtype=torch.get_autocast_dtype(device.type), enabled=enabled, cache_enabled=False
        )
        with autocast:
            self.graph, self.output = capture_cuda_graph(self._run, device)

    @torch.no_grad()
    def __call__(self, clouds: list[torch.Tensor]) -> PaddedDetections:
        if len(clouds) != self.batch_size:
            raise ValueError(f"StaticFrames runs batches of {self.batch_size} clouds, got {len(clouds)}")
        start = 0
        for b, cloud in enumerate(clouds):
            n = cloud.shape[0]
            if start + n > self.capacity:
                raise ValueError(f"the clouds have more than capacity={self.capacity} points")
            self.points[start : start + n].copy_(cloud)
            self.point_batch[start : start + n].fill_(b)
            start += n
        self.count.fill_(start)
        if not self.cuda_graph:
            return self._run()
        if self.graph is None:
            self._capture()
        assert self.graph is not None and self.output is not None
        self.graph.replay()
        return self.output


def capture_cuda_graph(run: Callable[[], T], device: torch.device, warmups: int = 2) -> tuple[torch.cuda.CUDAGraph, T]:
    """``run()`` captured as a CUDA graph on ``device``; returns ``(graph, the captured run's
    output)``, whose tensors each ``graph.replay()`` refills. ``warmups`` runs go first on a
    side stream (lazy initialisations, the constants cached per device, cuBLAS workspaces),
    as torch.cuda.graphs asks. An autocast region around the call applies to all runs."""
    current = torch.cuda.current_stream(device)
    side = torch.cuda.Stream(device)
    side.wait_stream(current)
    with torch.cuda.stream(side):
        for _ in range(warmups):
            run()
    current.wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        output = run()
    return graph, output


def unmasked_concat_options() -> dict[str, Any]:
    """Inductor options (``compile_options``) that lower each concatenation as one copy per
    input (``ir.ConcatKernel``: each producer writes its slice of the output) instead of one
    masked kernel over the whole output: the limits on the inputs of such a kernel, at 0
    (those this torch has; older versions have only ``max_pointwise_cat_inputs``).

    On CUDA Inductor's default fuses a concatenation of pointwise results (three batch-normed
    upsampling branches) into a kernel that, at every output element, computes every
    branch's batch norm behind a mask and keeps one: in the compiled bf16 frame the view
    CNNs' two such kernels took 0.44 ms each and the backbone's 0.11 ms (H200, 2026-12-24,
    docs/benchmarks.md). The view CNNs no longer concatenate on CUDA (``ViewNet`` with a cell
    weight), so the backbone's is what is left for these options. The CPU always takes the
    copies. Not the default until measured against it."""
    from torch._inductor import config as inductor_config

    names = ("max_pointwise_cat_inputs", "max_complex_pointwise_cat_inputs")
    return {name: 0 for name in names if hasattr(inductor_config, name)}


def check_compile_options(options: dict[str, Any] | None, compile_frame: bool) -> dict[str, Any] | None:
    """``options`` itself when valid for a compiled frame (Inductor config names, as
    ``torch.compile``'s ``options``); raises ValueError otherwise."""
    if options is None:
        return None
    if not compile_frame:
        raise ValueError("compile_options apply to the compiled frame: pass compile_frame=True with them")
    if not isinstance(options, dict):
        raise ValueError(f"compile_options must be a dict of Inductor options, got {type(options).__name__}")
    from torch._inductor import config as inductor_config

    # The flat names torch.compile's options take, nested ones dotted ("triton.cudagraphs").
    known = inductor_config.get_config_copy()
    unknown = sorted(str(k) for k in options if not isinstance(k, str) or k not in known)
    if unknown:
        raise ValueError(f"compile_options: not Inductor options of this torch ({torch.__version__}): {unknown}")
    return dict(options)


def check_capacity(capacity: int | None, cuda_graph: bool, compile_frame: bool, device: torch.device) -> int | None:
    """``capacity`` itself when valid for :class:`Detector` with these options; raises
    ValueError otherwise."""
    if capacity is not None and (isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1):
        raise ValueError(f"capacity must be a positive int or None, got {capacity!r}")
    if compile_frame and capacity is None:
        raise ValueError("compile_frame=True needs a capacity (the compiled frame's fixed number of point rows)")
    if cuda_graph and capacity is None:
        raise ValueError("cuda_graph=True needs a capacity (the graph's fixed number of point rows)")
    if cuda_graph and device.type != "cuda":
        raise ValueError(f"cuda_graph=True needs a CUDA device, got {device}")
    return capacity


class Detector:
    """A trained :class:`PillarOD` with its decoding, in evaluation mode."""

    def __init__(
        self,
        model: PillarOD,
        config: Config,
        device: torch.device | str | None = None,
        point_chunk: int | None = POINT_CHUNK,
        capacity: int | None = None,
        cuda_graph: bool = False,
        compile_frame: bool = False,
        compile_options: dict[str, Any] | None = None,
        fold_batch_norm: bool = True,
    ):
        """``point_chunk``: clouds with more kept points than this run the network's
        point-wise stages this many points at a time (:meth:`PillarOD.forward`; same
        detections, bounded memory); None runs every cloud at once.

        ``capacity``: run batches of up to this many kept points on the static-shape frame
        path (module docstring); ``cuda_graph``: replay that path as a CUDA graph (needs a
        capacity and a CUDA device); ``compile_frame``: compile that path with
        ``torch.compile(fullgraph=True)`` (needs a capacity; the first call per batch size
        compiles, which takes tens of seconds; torch.compile keeps the versions of the
        frame it compiles, one per model structure, batch size and autocast setting met in
        the process, at most ``torch._dynamo.config.recompile_limit`` (8) of them, and the
        next one raises: ``torch._dynamo.reset()`` or a higher limit makes room);
        ``compile_options``: Inductor options for that
        compilation (``torch.compile``'s ``options``, e.g. :func:`unmasked_concat_options`);
        ``fold_batch_norm``: run a copy of ``model`` with every convolution's BatchNorm folded
        into it, fused with its ReLU on CUDA (:func:`pillar_od.model.folding.fold_batch_norms`:
        the same detections to float rounding; 0.48 ms of a 5.4 ms bf16 frame on an H100,
        docs/benchmarks.md); False runs the layers as trained."""
        self.point_chunk = check_point_chunk(point_chunk)
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.capacity = check_capacity(capacity, cuda_graph, compile_frame, self.device)
        self.cuda_graph = cuda_graph
        self.compile_frame = compile_frame
        self.compile_options = check_compile_options(compile_options, compile_frame)
        self.config = config
        self.task = build_task(config)
        self.model = model.to(self.device).eval()
        if fold_batch_norm:
            # A copy: the caller's model keeps its layers (and its state dict's names).
            self.model = fold_batch_norms(copy.deepcopy(self.model))
        if model.channels_last:
            # Module.to takes memory_format (torch's overloads for it omit the keyword).
            self.model = self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self._static: dict[tuple, StaticFrames] = {}

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: torch.device | str | None = None,
        use_ema: bool = True,
        point_chunk: int | None = POINT_CHUNK,
        capacity: int | None = None,
        cuda_graph: bool = False,
        compile_frame: bool = False,
        compile_options: dict[str, Any] | None = None,
        fold_batch_norm: bool = True,
    ) -> Detector:
        """Loads a training checkpoint (``tools/train.py``); ``device`` defaults to CUDA when
        available. Raises :class:`pillar_od.checkpoint.CheckpointError` for a bad file. The
        other arguments are the constructor's."""
        content = load_checkpoint(path)
        config = config_from_dict(content["config"])
        model = PillarOD(config.model)
        weights = content["ema"] if use_ema and content.get("ema") is not None else content["model"]
        model.load_state_dict(weights)
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        return cls(
            model, config, device, point_chunk, capacity, cuda_graph, compile_frame, compile_options, fold_batch_norm
        )

    @torch.no_grad()
    def detect_batch(self, clouds: list[torch.Tensor]) -> list[Detections]:
        """Detections of several clouds (each ``[N_i, 3 + F]``, already cleaned) at once."""
        if not clouds:
            return []
        total = sum(c.shape[0] for c in clouds)
        if self.capacity is not None:
            if total <= self.capacity:
                # The buffers' copy_ moves the clouds to the device: no copy of them first.
                return self.static_frames(len(clouds))(clouds).frames()
            warnings.warn(
                f"{total} points exceed the static frame path's capacity={self.capacity}; this batch "
                "runs the default path (the same detections, with host synchronisations)",
                RuntimeWarning,
                stacklevel=2,
            )
        counts = torch.tensor([c.shape[0] for c in clouds])
        # One cloud (detect()): no concatenated copy of it.
        points = clouds[0].to(self.device) if len(clouds) == 1 else torch.cat([c.to(self.device) for c in clouds])
        point_batch = torch.repeat_interleave(torch.arange(len(clouds)), counts).to(self.device)
        results = self.task.predict(self.model(points, point_batch, len(clouds), point_chunk=self.point_chunk))
        return [Detections.empty(self.device) if n == 0 else r for r, n in zip(results, counts.tolist())]

    def static_frames(self, batch_size: int) -> StaticFrames:
        """The :class:`StaticFrames` of this detector for ``batch_size`` clouds (one per
        batch size and autocast dtype: a CUDA graph bakes both in), made on first use."""
        device = self.device.type
        dtype = torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else None
        key = (batch_size, dtype)
        if key not in self._static:
            assert self.capacity is not None
            width = 3 + self.config.model.point_features
            self._static[key] = StaticFrames(
                self.model,
                self.task,
                self.capacity,
                width,
                batch_size,
                self.device,
                self.cuda_graph,
                self.compile_frame,
                self.compile_options,
            )
        return self._static[key]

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
