"""What every head type shares: the inputs a head sees, the loss terms it returns, the
class table, and the :class:`DetectionTask` interface the training loop and inference use.

    task = build_task(config)                   # from config.model.head.type
    output = model(points, point_batch, B)      # the model's head is build_head(config.model, C)
    loss = task.loss(output, batch)             # LossTerms
    detections = task.predict(output)           # one Detections per frame
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any

import torch

from ..config import ClassConfig, Config, ModelConfig
from ..data.frame import Batch
from ..devices import DeviceCopies
from .box_coder import BoxCoder
from .decode import Detections, PaddedDetections
from .losses import code_weights, positive_normaliser, regression_sum, sigmoid_focal_loss

if TYPE_CHECKING:  # pillar_od.model imports this module
    from ..model.views import Grid


@dataclass
class HeadInputs:
    """What the model hands its head besides the backbone's feature map.

    Attributes:
        grid: the output grid (x along columns, y along rows, metres), a
            :class:`pillar_od.model.views.Grid`.
        points: ``[N, 3]`` float32 x, y, z of the points the model kept (in range).
        point_batch: ``[N]`` int64 frame of each point.
        batch_size: B.
        point_mask: ``[N]`` bool, the rows that are kept points, in the static-shape forward
            (``PillarOD.forward(point_mask=...)``: padding and out-of-range rows stay in
            place); None: every row is one.
    """

    grid: Grid
    points: torch.Tensor
    point_batch: torch.Tensor
    batch_size: int
    point_mask: torch.Tensor | None = None


@dataclass
class Targets:
    """What every head's targets hold; the shapes of ``cls`` and ``cls_weight`` are the
    head's (its subclass's docstring says which).

    Attributes:
        cls: float 1 where a prediction is positive for a class, 0 otherwise.
        cls_weight: float 1 where a prediction counts in the classification loss, 0 where
            it is ignored (``cls`` without its class dimension, where it has one).
        positive_index: ``[P]`` int64 flat index of the positive predictions.
        reg: ``[P, R]`` float regression targets of the positives (the box coder's encoding).
        boxes: ``[P, 7]`` the ground-truth box each positive regresses.
    """

    cls: torch.Tensor
    cls_weight: torch.Tensor
    positive_index: torch.Tensor
    reg: torch.Tensor
    boxes: torch.Tensor

    @property
    def num_positives(self) -> int:
        return int(self.positive_index.numel())

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Targets:
        """The same targets with every tensor on ``device`` (those made in the DataLoader's
        workers travel with their batch, :class:`~pillar_od.data.frame.Batch`)."""
        return _map_tensors(self, lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> Targets:
        return _map_tensors(self, lambda t: t.pin_memory())


def _map_tensors(targets: Targets, move: Callable[[torch.Tensor], torch.Tensor]) -> Targets:
    return replace(targets, **{f.name: move(getattr(targets, f.name)) for f in fields(targets)})


@dataclass
class LossTerms:
    """``total = cls_weight * cls + reg_weight * reg`` (+ ``iou_weight * iou`` for a head
    with an IoU branch; scalar tensors, the terms detached for logging) and the number of
    positives in this process's batch."""

    total: torch.Tensor
    cls: torch.Tensor
    reg: torch.Tensor
    num_positives: int
    iou: torch.Tensor | None = None


class ClassTable:
    """The model's classes: channel order, Waymo type ids and size priors.

    Args:
        classes: the configured classes; their order is the channel order.
    """

    def __init__(self, classes: tuple[ClassConfig, ...]):
        self.classes = tuple(classes)
        self.type_ids = torch.tensor([c.type_id for c in classes], dtype=torch.int64)
        # [K, 4] (l_p, w_p, h_p, z_p)
        self.priors = torch.tensor([[*(c.size or ()), c.center_z] for c in classes], dtype=torch.float32)
        index_of_type = torch.full((int(self.type_ids.max()) + 1,), -1, dtype=torch.int64)
        index_of_type[self.type_ids] = torch.arange(len(classes))
        self._index_of_type = DeviceCopies(index_of_type)
        anchor_iou = [c.anchor_iou or (math.nan, math.nan) for c in classes]
        self._anchor_iou = DeviceCopies(torch.tensor(anchor_iou, dtype=torch.float32))

    def __len__(self) -> int:
        return len(self.classes)

    def anchor_iou(self, device: torch.device) -> torch.Tensor:
        """``[K, 2]`` float32 the anchor head's (positive, negative) matching IoU per class."""
        return self._anchor_iou.on(device)

    def class_index(self, labels: torch.Tensor) -> torch.Tensor:
        """``[M]`` int64 class index of Waymo type ids ``labels [M]``; -1 for types the model
        does not predict (they are background)."""
        table = self._index_of_type.on(labels.device)
        known = (labels >= 0) & (labels < table.numel())
        return torch.where(known, table[labels.clamp(0, table.numel() - 1)], -1)


def box_coder(model: ModelConfig) -> BoxCoder:
    """The box coder of ``model``'s head (its classes' priors, heading form, position scale)."""
    return BoxCoder(ClassTable(model.classes).priors, model.head.heading, model.head.position_scale)


class DetectionTask(ABC):
    """One head type's detection task: targets, loss and decoding of its head's output.

    Subclasses (one module per head type, beside that type's network head) implement
    :meth:`loss` and :meth:`predict`; the training loop, evaluation and inference see only
    this interface.
    """

    def __init__(self, config: Config):
        self.config = config
        self.class_table = ClassTable(config.model.classes)
        self.coder = box_coder(config.model)
        weights = code_weights(config, self.coder)
        self.code_weights = None if weights is None else DeviceCopies(weights)

    @abstractmethod
    def loss(self, output: Any, batch: Batch, targets: Any = None) -> LossTerms:  # the head's own types
        """The loss of ``output`` (the head's) against the ground truth of ``batch``, with
        ``targets`` assigned already (:meth:`targets_before_forward`) or, when None, here."""

    @property
    def targets_known_before_forward(self) -> bool:
        """Whether :meth:`targets_before_forward` gives the targets (then the DataLoader's
        workers may assign them: ``train.targets_in_loader``)."""
        return False

    def targets_before_forward(self, batch: Batch, grid: Grid) -> Targets | None:
        """The targets of ``batch`` on the model's output ``grid`` when they do not depend on
        the forward (then :meth:`loss` takes them as its ``targets``); None when they do.

        The training step assigns them before the forward: their host synchronisation (the
        count of positives) then waits for the previous step's last kernels only. After the
        forward it would wait for the whole forward and leave the GPU idle while the loss
        and the backward are queued."""
        return None

    @abstractmethod
    def predict(self, output: Any) -> list[Detections]:
        """Detections, one per frame of the batch, after NMS."""

    @abstractmethod
    def predict_padded(self, output: Any) -> PaddedDetections:
        """The detections of :meth:`predict` with static shapes and no read-back to the host
        (:mod:`pillar_od.task.decode`): for the static-shape frame path and CUDA graphs."""

    def weights_on(self, device: torch.device) -> torch.Tensor | None:
        """``[R]`` the ``loss.code_weights`` on ``device`` (None when unset)."""
        return None if self.code_weights is None else self.code_weights.on(device)

    def detection_loss(
        self, logits: torch.Tensor, cls_weight: torch.Tensor, prediction: torch.Tensor, targets: Targets
    ) -> LossTerms:
        """Every head's loss: the focal loss of ``logits`` against ``targets.cls`` (same shape)
        times ``cls_weight`` (broadcast to it), plus the SmoothL1 of the positives' regression
        ``prediction [P, R]`` against ``targets.reg`` (each value times ``loss.code_weights``
        when set), both divided by :func:`~pillar_od.task.losses.positive_normaliser` and
        weighted by ``loss.cls_weight`` / ``loss.reg_weight``."""
        config = self.config.loss
        focal = sigmoid_focal_loss(logits, targets.cls, config.focal_alpha, config.focal_gamma)
        normaliser = positive_normaliser(targets.num_positives, logits.device)
        cls = (focal * cls_weight).sum() / normaliser
        reg = (
            regression_sum(
                self.coder, prediction, targets.reg, config.smooth_l1_sigma, self.weights_on(prediction.device)
            )
            / normaliser
        )
        total = config.cls_weight * cls + config.reg_weight * reg
        return LossTerms(total=total, cls=cls.detach(), reg=reg.detach(), num_positives=targets.num_positives)
