"""The box coder and the heading forms: round trips, the position scales, the loss's view
of angles."""

from __future__ import annotations

import math

import pytest
import torch

from pillar_od.config import ClassConfig
from pillar_od.geometry import wrap_angle
from pillar_od.task import BoxCoder, ClassTable
from pillar_od.task.box_coder import Reference
from pillar_od.task.heading import HEADING_CODERS, heading_coder

VEHICLE = ClassTable((ClassConfig(name="vehicle", center_z=0.5),))


def random_boxes(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.cat(
        [
            torch.rand(n, 3, generator=g) * 10 - 5,
            torch.rand(n, 3, generator=g) * 4 + 0.5,
            torch.rand(n, 1, generator=g) * 2 * math.pi - math.pi,
        ],
        dim=1,
    )


@pytest.mark.parametrize("heading", sorted(HEADING_CODERS))
@pytest.mark.parametrize("scale", ["diagonal", "size", "metres"])
def test_decoding_inverts_encoding(heading, scale):
    boxes = random_boxes(50)
    reference = boxes[:, :2] + torch.rand(50, 2, generator=torch.Generator().manual_seed(1)) - 0.5
    coder = BoxCoder(VEHICLE.priors, heading, scale)
    index = torch.zeros(50, dtype=torch.int64)
    values = coder.encode(boxes, reference, index)
    assert values.shape == (50, coder.channels)
    decoded = coder.decode(values, reference, index)
    torch.testing.assert_close(decoded[:, :6], boxes[:, :6], atol=1e-5, rtol=1e-5)
    period = math.pi if heading == "release_sin" else 2 * math.pi  # the release's form has no direction
    difference = torch.remainder(decoded[:, 6] - boxes[:, 6] + period / 2, period) - period / 2
    assert difference.abs().max() < 1e-4


def test_position_scales_divide_the_offsets_as_documented():
    box = torch.tensor([[3.0, -1.0, 0.5, 4.5, 2.0, 1.6, 0.0]])
    reference = torch.tensor([[1.0, 1.0]])
    index = torch.zeros(1, dtype=torch.int64)
    diagonal = BoxCoder(VEHICLE.priors, "sincos", "diagonal").encode(box, reference, index)[0, :2]
    size = BoxCoder(VEHICLE.priors, "sincos", "size").encode(box, reference, index)[0, :2]
    metres = BoxCoder(VEHICLE.priors, "sincos", "metres").encode(box, reference, index)[0, :2]
    torch.testing.assert_close(diagonal, torch.tensor([2.0, -2.0]) / math.hypot(4.5, 2.0))
    torch.testing.assert_close(size, torch.tensor([2.0 / 4.5, -2.0 / 2.0]))
    torch.testing.assert_close(metres, torch.tensor([2.0, -2.0]))


def test_encoding_is_relative_to_the_class_prior():
    table = ClassTable((ClassConfig(name="vehicle", center_z=0.5), ClassConfig(name="pedestrian", center_z=0.9)))
    coder = BoxCoder(table.priors, "direct")
    box = torch.tensor([[0.0, 0.0, 0.9, 0.6, 0.8, 1.8, 0.0]] * 2)
    values = coder.encode(box, torch.zeros(2, 2), torch.tensor([0, 1]))
    torch.testing.assert_close(values[1, 2:6], torch.zeros(4))  # exactly the pedestrian prior
    assert values[0, 2] == pytest.approx((0.9 - 0.5) / 1.6)
    assert values[0, 3] == pytest.approx(math.log(0.6 / 4.5))


def test_decoding_clamps_log_sizes():
    coder = BoxCoder(VEHICLE.priors, "sincos")
    values = torch.tensor([[0.0, 0.0, 0.0, 50.0, -50.0, 0.0, 0.0, 1.0]])
    box = coder.decode(values, torch.zeros(1, 2), torch.zeros(1, dtype=torch.int64))
    assert torch.isfinite(box).all()
    assert box[0, 3] == pytest.approx(4.5 * math.exp(4.0)) and box[0, 4] == pytest.approx(2.0 * math.exp(-4.0))


def test_direct_heading_difference_is_wrapped_but_keeps_the_direction():
    coder = heading_coder("direct")
    pred = torch.tensor([[3.0], [0.1], [math.pi]])
    target = torch.tensor([[-3.0], [0.1 + 2 * math.pi], [0.0]])
    d = coder.difference(pred, target)[:, 0]
    assert d[0] == pytest.approx(6.0 - 2 * math.pi, abs=1e-5)  # across the +-pi seam: small
    assert d[1] == pytest.approx(0.0, abs=1e-5)  # a full turn is the same box
    assert abs(float(d[2])) == pytest.approx(math.pi, abs=1e-5)  # a flipped box is far off


def test_release_heading_cannot_tell_a_flipped_box():
    coder = heading_coder("release_sin")
    d = coder.difference(torch.tensor([[0.3 + math.pi], [0.3 + 0.5]]), torch.tensor([[0.3], [0.3]]))[:, 0]
    assert abs(float(d[0])) < 1e-6  # theta + pi costs nothing: pi-periodic
    assert float(d[1]) == pytest.approx(math.sin(-0.5))
    decoded = coder.decode(torch.tensor([[-0.3], [2.0 * math.pi + 0.2]]))
    torch.testing.assert_close(decoded, torch.tensor([math.pi - 0.3, 0.2]), atol=1e-5, rtol=0)


def test_axis_sincos_recovers_the_axis_when_the_direction_is_unknown():
    """With the direction channels at zero (an undecided network) the decoded box still lies
    on the right axis, so its IoU is intact; only the direction may be flipped."""
    values = torch.tensor([[math.sin(2 * 0.4), math.cos(2 * 0.4), 0.0, 0.0]])
    theta = float(heading_coder("axis_sincos").decode(values)[0])
    assert min(abs(theta - 0.4), abs(theta - 0.4 + math.pi)) < 1e-5


@pytest.mark.parametrize("heading", sorted(HEADING_CODERS))
def test_decoded_headings_lie_in_one_turn(heading):
    coder = heading_coder(heading)
    values = torch.randn(200, coder.channels, generator=torch.Generator().manual_seed(3)) * 10
    theta = coder.decode(values)
    assert (theta >= -math.pi).all() and (theta <= math.pi).all()
    torch.testing.assert_close(wrap_angle(theta), wrap_angle(wrap_angle(theta)))


def test_unknown_heading_form_is_refused_with_the_known_ones():
    with pytest.raises(ValueError, match="axis_sincos"):
        heading_coder("sin_cos")
    with pytest.raises(ValueError, match="position_scale"):
        BoxCoder(VEHICLE.priors, "sincos", "cells")


def test_points_top_reference_regresses_z_from_the_highest_return():
    coder = BoxCoder(VEHICLE.priors, "sincos")
    box = torch.tensor([[0.0, 0.0, 1.1, 4.5, 2.0, 1.6, 0.0], [0.0, 0.0, 1.1, 4.5, 2.0, 1.6, 0.0]])
    z_top = torch.tensor([1.9, -math.inf])  # a roof at 1.9 m; a cell with no return
    index = torch.zeros(2, dtype=torch.int64)
    values = coder.encode(box, torch.zeros(2, 2), index, z_top)
    assert values[0, 2] == pytest.approx((1.1 - (1.9 - 0.8)) / 1.6, abs=1e-6)  # exactly the prior's height
    assert values[1, 2] == pytest.approx((1.1 - 0.5) / 1.6)  # no return: the prior's z
    torch.testing.assert_close(coder.decode(values, torch.zeros(2, 2), index, z_top)[:, 2], box[:, 2])


@pytest.mark.parametrize("heading", ["direct", "sincos", "axis_sincos"])
def test_per_row_priors_and_heading_reference_round_trip_and_match_the_class_path(heading):
    """``encode_rows`` with the class table's priors and no heading reference is ``encode``;
    with an anchor's own prior and heading it writes the SECOND residual and decodes back."""
    boxes = random_boxes(40, seed=3)
    reference = boxes[:, :2] + 0.3
    coder = BoxCoder(VEHICLE.priors, heading)
    index = torch.zeros(40, dtype=torch.int64)
    assert torch.equal(
        coder.encode_rows(boxes, Reference(reference, VEHICLE.priors[index])), coder.encode(boxes, reference, index)
    )

    g = torch.Generator().manual_seed(4)
    priors = torch.cat([torch.rand(40, 3, generator=g) + 0.5, torch.rand(40, 1, generator=g)], dim=1)
    anchor_heading = torch.where(torch.arange(40) % 2 == 0, 0.0, math.pi / 2)
    anchor = Reference(reference, priors, heading=anchor_heading)
    values = coder.encode_rows(boxes, anchor)
    torch.testing.assert_close(values[:, 3], torch.log(boxes[:, 3] / priors[:, 0]))
    torch.testing.assert_close(values[:, 2], (boxes[:, 2] - priors[:, 3]) / priors[:, 2])
    torch.testing.assert_close(values[:, 6:], coder.heading.encode(wrap_angle(boxes[:, 6] - anchor_heading)))
    decoded = coder.decode_rows(values, anchor)
    torch.testing.assert_close(decoded[:, :6], boxes[:, :6], atol=1e-5, rtol=1e-5)
    assert wrap_angle(decoded[:, 6] - boxes[:, 6]).abs().max() < 1e-4
    # A box on its anchor's heading leaves a zero heading residual.
    on_anchor = boxes.clone()
    on_anchor[:, 6] = anchor_heading
    residual = coder.encode_rows(on_anchor, anchor)[:, 6:]
    torch.testing.assert_close(residual, coder.heading.encode(torch.zeros(40)).expand_as(residual), atol=1e-6, rtol=0)
