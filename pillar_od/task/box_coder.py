"""The box coder: how a 7-DoF box is written as regression values relative to a reference
position and a class prior, and back.

Every head (pillar, anchor, point) regresses boxes through one :class:`BoxCoder`, the way
detectron2's heads share ``Box2BoxTransform`` and OpenPCDet's share ``ResidualCoder``. A box
``(x, y, z, l, w, h, theta)`` (docs/conventions.md) relative to a reference position
``(x_r, y_r)`` (the output cell's centre, an anchor's or a point's position) and a class
prior ``(l_p, w_p, h_p, z_p)`` is written as

    dx = (x - x_r) / s_x      dy = (y - y_r) / s_y      dz = (z - z_r) / h_p
    dl = log(l / l_p)         dw = log(w / w_p)         dh = log(h / h_p)
    then the heading's values (:mod:`pillar_od.task.heading`)

where the z reference ``z_r`` is the class prior's centre height ``z_p``, or, when the head
gives one, the highest LiDAR return over the cell less half the prior's height,
``z_top - h_p / 2`` (``HeadConfig.z_reference="points_top"``: the roof of a car is its
highest return, so the residual left to regress is the car's deviation from the prior's
height and the local ground need not be inferred), and the position scale ``(s_x, s_y)`` is
chosen by ``HeadConfig.position_scale``:

- ``"diagonal"``: both the prior's BEV diagonal ``sqrt(l_p^2 + w_p^2)`` (SECOND, OpenPCDet);
- ``"size"``: ``(l_p, w_p)``, as the authors' release divides its offsets;
- ``"metres"``: 1, the paper's equations (offsets in metres).

Log sizes are clamped to ``|.| <= 4`` when decoding (a factor e^4 about the prior) so an
untrained network cannot overflow.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..devices import DeviceCopies
from ..geometry import wrap_angle
from .heading import HeadingCoder, heading_coder

POSITION_SCALES = ("diagonal", "size", "metres")


@dataclass(frozen=True)
class Reference:
    """What each of P boxes is written relative to.

    Attributes:
        xy: ``[P, 2]`` the reference position (x, y metres): a cell's centre, an anchor's or
            a point's position.
        priors: ``[P, 4]`` ``(l_p, w_p, h_p, z_p)`` metres: the class prior's, or an anchor's
            own size and centre height.
        z_top: ``[P]`` the highest return over each reference cell (-inf for none) when the
            z reference is the points'; None otherwise.
        heading: ``[P]`` radians, an anchor's heading: then the heading form encodes the
            residual ``wrap(theta - heading)`` instead of theta (SECOND's residual).
    """

    xy: torch.Tensor
    priors: torch.Tensor
    z_top: torch.Tensor | None = None
    heading: torch.Tensor | None = None


class BoxCoder:
    """Encodes boxes as regression values and decodes them back.

    Args:
        priors: ``[K, 4]`` float ``(l_p, w_p, h_p, z_p)`` per class, metres.
        heading: a heading form name (``HeadConfig.heading``).
        position_scale: one of :data:`POSITION_SCALES`.
    """

    def __init__(self, priors: torch.Tensor, heading: str, position_scale: str = "diagonal"):
        if priors.dim() != 2 or priors.shape[1] != 4:
            raise ValueError(f"priors must be [K, 4] (l, w, h, z), got {tuple(priors.shape)}")
        if position_scale not in POSITION_SCALES:
            raise ValueError(f"position_scale must be one of {list(POSITION_SCALES)}, got {position_scale!r}")
        self.priors = priors.float()
        self._device_priors = DeviceCopies(self.priors)
        self.heading: HeadingCoder = heading_coder(heading)
        self.position_scale = position_scale

    @property
    def channels(self) -> int:
        """Regression values per box: 6 offsets and the heading's."""
        return 6 + self.heading.channels

    def _priors(self, class_index: torch.Tensor) -> torch.Tensor:
        return self._device_priors.on(class_index.device)[class_index]

    def _scale(self, priors: torch.Tensor) -> torch.Tensor:
        """``[P, 2]`` the divisor of (dx, dy)."""
        if self.position_scale == "diagonal":
            return torch.sqrt(priors[:, 0] ** 2 + priors[:, 1] ** 2)[:, None].expand(-1, 2)
        if self.position_scale == "size":
            return priors[:, :2]
        return torch.ones_like(priors[:, :2])

    def _z_reference(self, priors: torch.Tensor, z_top: torch.Tensor | None) -> torch.Tensor:
        """``[P]`` the z the offset dz is taken from: ``z_top - h_p / 2`` where the cell has
        returns (``z_top`` finite), else the prior's ``z_p``."""
        if z_top is None:
            return priors[:, 3]
        return torch.where(torch.isfinite(z_top), z_top - 0.5 * priors[:, 2], priors[:, 3])

    def encode(
        self, boxes: torch.Tensor, reference: torch.Tensor, class_index: torch.Tensor, z_top: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Regression targets ``[P, channels]`` of ``boxes [P, 7]`` relative to ``reference
        [P, 2]`` (x, y metres) for classes ``class_index [P]`` (into the priors); ``z_top [P]``
        the highest return over each reference cell (-inf for none) when the z reference is
        the points'."""
        return self.encode_rows(boxes, Reference(reference, self._priors(class_index), z_top))

    def decode(
        self,
        values: torch.Tensor,
        reference: torch.Tensor,
        class_index: torch.Tensor,
        z_top: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Boxes ``[P, 7]`` (float32, heading in [-pi, pi]) from ``values [P, channels]``;
        the inverse of :meth:`encode`."""
        return self.decode_rows(values, Reference(reference, self._priors(class_index), z_top))

    def encode_rows(self, boxes: torch.Tensor, ref: Reference) -> torch.Tensor:
        """:meth:`encode` against a :class:`Reference` per row (an anchor's own prior and
        heading instead of the class table's prior)."""
        priors = ref.priors
        scale = self._scale(priors)
        offsets = torch.stack(
            [
                (boxes[:, 0] - ref.xy[:, 0]) / scale[:, 0],
                (boxes[:, 1] - ref.xy[:, 1]) / scale[:, 1],
                (boxes[:, 2] - self._z_reference(priors, ref.z_top)) / priors[:, 2],
                torch.log(boxes[:, 3] / priors[:, 0]),
                torch.log(boxes[:, 4] / priors[:, 1]),
                torch.log(boxes[:, 5] / priors[:, 2]),
            ],
            dim=1,
        )
        theta = boxes[:, 6] if ref.heading is None else wrap_angle(boxes[:, 6] - ref.heading)
        return torch.cat([offsets, self.heading.encode(theta)], dim=1)

    def decode_rows(self, values: torch.Tensor, ref: Reference) -> torch.Tensor:
        """The inverse of :meth:`encode_rows` (boxes ``[P, 7]`` float32, heading in [-pi, pi])."""
        values = values.float()
        priors = ref.priors
        xy = ref.xy + values[:, :2] * self._scale(priors)
        z = self._z_reference(priors, ref.z_top) + values[:, 2] * priors[:, 2]
        size = priors[:, :3] * torch.exp(values[:, 3:6].clamp(-4.0, 4.0))
        theta = self.heading.decode(values[:, 6:])
        if ref.heading is not None:
            theta = wrap_angle(theta + ref.heading)
        return torch.cat([xy, z[:, None], size, theta[:, None]], dim=1)

    def difference(self, prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``[P, *]`` what the regression loss penalises: prediction minus target for the six
        offsets, then the heading form's own difference."""
        return torch.cat(
            [prediction[:, :6] - target[:, :6], self.heading.difference(prediction[:, 6:], target[:, 6:])], dim=1
        )
