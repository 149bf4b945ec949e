"""Every public function and loss compiles with ``fullgraph=True`` and matches eager."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pytest
import torch

import pgs_supervision as pgs
from pgs_supervision import sat

pytestmark = pytest.mark.slow


def scene(b: int = 3) -> dict[str, Any]:
    g = torch.Generator().manual_seed(0)
    xs = torch.linspace(-10, 40, 12)
    lanes = torch.stack(
        [torch.stack([xs, torch.full_like(xs, y)], -1) for y in (0.0, 3.5, -3.5, 8.0)]
    )
    lanes = lanes[None].repeat(b, 1, 1, 1) + 0.05 * torch.randn(b, 4, 12, 2, generator=g)
    steps = torch.arange(1, 7).float()
    gt = torch.stack([3 * steps.expand(b, -1), torch.linspace(0, 3, 6).expand(b, -1)], -1)
    rel = pgs.filter_relevant_lanes(lanes)
    boxes = torch.cat(
        [
            torch.randn(b, 5, 2, generator=g) * 3,
            torch.rand(b, 5, 2, generator=g) * 3 + 1,
            torch.rand(b, 5, 1, generator=g) * 2 * math.pi,
        ],
        -1,
    )
    agents = gt[:, None] + torch.randn(b, 5, 1, 2, generator=g)
    return {
        "lanes": lanes,
        "gt": gt,
        "rel": rel,
        "boxes": boxes,
        "agents": agents,
        "feats": torch.randn(b, 4, 8, generator=g),
        "logits": torch.randn(b, 3, generator=g),
    }


S = scene()
CASES: dict[str, Callable[[], Any]] = {
    "filter_relevant_lanes": lambda: pgs.filter_relevant_lanes(S["lanes"], max_heading_diff=1.0),
    "gather_lane_features": lambda: pgs.gather_lane_features(S["feats"], S["rel"]),
    "label_target_lane": lambda: pgs.label_target_lane(S["rel"], S["gt"], horizon=4, terminal=2),
    "snap_to_centerline": lambda: pgs.snap_to_centerline(
        S["gt"], S["lanes"][:, 1], 1.0, mode="segment"
    ),
    "stps_targets": lambda: pgs.stps_targets(S["rel"], torch.tensor([0, 1, -100]), S["gt"], 1.75),
    "inverse_frequency_weights": lambda: pgs.inverse_frequency_weights(torch.tensor([90, 4, 6])),
    "box_corners": lambda: sat.box_corners(S["boxes"]),
    "trajectory_headings": lambda: sat.trajectory_headings(
        S["gt"], torch.zeros(3, 2), torch.zeros(3)
    ),
    "trajectory_boxes": lambda: sat.trajectory_boxes(
        S["gt"], torch.tensor([4.5, 1.9]).expand(3, 2), torch.zeros(3, 2), torch.zeros(3)
    ),
    "box_separation": lambda: sat.box_separation(S["boxes"][:, :1], S["boxes"]),
    "box_overlap": lambda: sat.box_overlap(S["boxes"][:, :1], S["boxes"]),
    "first_collision": lambda: sat.first_collision(S["boxes"], S["boxes"][:2]),
    "sat_separation": lambda: sat.sat_separation(
        sat.box_corners(S["boxes"][:, :1]), sat.box_corners(S["boxes"])
    ),
    "sat_overlap": lambda: sat.sat_overlap(
        sat.box_corners(S["boxes"][:, :1]), sat.box_corners(S["boxes"])
    ),
    "mtps_loss": lambda: pgs.mtps_loss(S["logits"], torch.tensor([0, 2, -100]), S["rel"].valid),
    "stps_loss": lambda: pgs.stps_loss(S["gt"] + 1, S["gt"]),
    "ntps_hinge": lambda: pgs.ntps_hinge(
        torch.tensor([1.0, 4.0, 1.0]), 3.0, torch.tensor([True, True, False])
    ),
    "ntps_loss": lambda: pgs.ntps_loss(
        S["gt"], S["agents"].expand(-1, -1, 6, -1), torch.ones(3, 5, 2) * 2
    ),
}


def flatten(x: Any) -> list[torch.Tensor]:
    if isinstance(x, torch.Tensor):
        return [x]
    if isinstance(x, tuple):
        return [t for item in x for t in flatten(item)]
    raise TypeError(type(x))


@pytest.mark.parametrize("name", sorted(CASES))
def test_compiles_fullgraph(name: str) -> None:
    torch._dynamo.reset()
    torch.manual_seed(0)
    eager = CASES[name]()
    torch.manual_seed(0)
    compiled = torch.compile(CASES[name], fullgraph=True)()
    for a, b in zip(flatten(eager), flatten(compiled), strict=True):
        torch.testing.assert_close(a, b)


def test_every_public_callable_is_covered() -> None:
    functions = {n for n in pgs.__all__ if callable(getattr(pgs, n)) and n[0].islower()} | {
        n for n in sat.__all__ if n[0].islower()
    }
    modules = {"pgs_loss"}  # covered with the PGSLoss compile test in test_pgs_loss.py
    assert functions - modules <= set(CASES), functions - modules - set(CASES)


_LOSS = pgs.PGSLoss(w_imitation=1.0, label_horizon=4)


def _pgs_total(logits: Any, lanes: Any, gt: Any, agents: Any) -> Any:
    rel = pgs.filter_relevant_lanes(lanes, lane_width=3.5)
    size = torch.ones(gt.shape[0], agents.shape[1], 2) * 2
    multi = agents.expand(-1, -1, gt.shape[1], -1)[:, :, None].expand(-1, -1, 2, -1, -1)
    scores = torch.zeros(gt.shape[0], agents.shape[1], 2)
    out = _LOSS(logits, gt, rel, gt, agent_traj=multi, agent_size=size, agent_scores=scores)
    return out.total, out.target_lane


#: Functions traced with symbolic sizes, and their inputs from a scene (floats too: with
#: ``dynamic=True`` dynamo traces Python floats as symbols, so a check that reads one with
#: ``math.isfinite`` broke the trace).
DYNAMIC: dict[str, tuple[Callable[..., Any], Callable[[dict[str, Any]], tuple[Any, ...]]]] = {
    "filter_relevant_lanes": (
        lambda lanes, w: pgs.filter_relevant_lanes(lanes, lane_width=w, max_heading_diff=1.0),
        lambda s: (s["lanes"], 3.5),
    ),
    "label_target_lane": (
        lambda rel, gt: pgs.label_target_lane(rel, gt, horizon=4),
        lambda s: (s["rel"], s["gt"]),
    ),
    "ntps_loss": (
        lambda gt, agents, margin: pgs.ntps_loss(
            gt,
            agents.expand(-1, -1, gt.shape[1], -1),
            torch.ones(gt.shape[0], 5, 2) * 2,
            margin=margin,
        ),
        lambda s: (s["gt"], s["agents"], 3.0),
    ),
    "PGSLoss": (_pgs_total, lambda s: (s["logits"], s["lanes"], s["gt"], s["agents"])),
}


@pytest.mark.parametrize("name", sorted(DYNAMIC))
def test_compiles_fullgraph_with_dynamic_shapes(name: str) -> None:
    """``dynamic=True, fullgraph=True``: one graph for two batch sizes, equal to eager.

    Traced by dynamo and AOT autograd with symbolic sizes (``aot_eager``: inductor's code
    generation of the same graphs is covered by the static tests above).
    """
    fn, make = DYNAMIC[name]
    torch._dynamo.reset()
    compiled = torch.compile(fn, dynamic=True, fullgraph=True, backend="aot_eager")
    for batch in (7, 9):  # sizes no other dim has: dynamo gives equal sizes one symbol
        args = make(scene(batch))
        with torch._dynamo.config.patch(error_on_recompile=batch == 9):  # one graph
            out = compiled(*args)
        for a, b in zip(flatten(fn(*args)), flatten(out), strict=True):
            torch.testing.assert_close(a, b)
