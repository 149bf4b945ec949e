"""Tests of the combined PGSLoss."""

from __future__ import annotations

import math

import pytest
import torch

from pgs_supervision import (
    IGNORE_INDEX,
    LaneSlot,
    PGSLoss,
    PGSLossOutput,
    filter_relevant_lanes,
    label_target_lane,
    mtps_loss,
    ntps_loss,
    pgs_loss,
    stps_loss,
    stps_targets,
)

ABLATIONS = {
    "base": {"w_mtps": 0.0, "w_stps": 0.0, "w_ntps": 0.0, "w_imitation": 1.0},
    "stps": {"w_mtps": 0.0, "w_stps": 0.3, "w_ntps": 0.0, "w_imitation": 1.0},
    "stps_mtps": {"w_mtps": 1.0, "w_stps": 0.3, "w_ntps": 0.0, "w_imitation": 1.0},
    "all": {"w_mtps": 1.0, "w_stps": 0.3, "w_ntps": 1.0, "w_imitation": 1.0},
    "ntps": {"w_mtps": 0.0, "w_stps": 0.0, "w_ntps": 1.0, "w_imitation": 1.0},
    "self": {"w_mtps": 1.0, "w_stps": 0.3, "w_ntps": 1.0, "w_imitation": 0.0},
}


def synthetic_batch(
    b: int = 8,
    lanes: int = 100,
    points: int = 20,
    agents: int = 50,
    modes: int = 6,
    t: int = 6,
    seed: int = 0,
) -> dict[str, torch.Tensor]:
    """A VAD-scale batch: parallel lanes plus clutter, agents near the ego's path."""
    g = torch.Generator().manual_seed(seed)
    xs = torch.linspace(-20, 60, points)
    offsets = torch.cat(
        [torch.tensor([0.0, 3.5, -3.5]), torch.rand(lanes - 3, generator=g) * 80 - 40]
    )
    cl = torch.stack([xs.expand(lanes, -1), offsets[:, None].expand(-1, points)], -1)
    cl = cl[None].repeat(b, 1, 1, 1) + torch.randn(b, lanes, points, 2, generator=g) * 0.05
    lane_mask = torch.rand(b, lanes, generator=g) > 0.1
    lane_mask[:, :3] = True
    steps = torch.arange(1, t + 1).float()
    lateral = (torch.rand(b, generator=g) - 0.5) * 8
    gt = torch.stack([steps.expand(b, -1) * 3, lateral[:, None] * steps / t], -1)
    start = torch.randn(b, agents, 2, generator=g) * 10 + torch.tensor([15.0, 0.0])
    vel = torch.randn(b, agents, modes, 1, 2, generator=g)
    agent_traj = start[:, :, None, None] + vel * steps[:, None]
    return {
        "centerlines": cl,
        "lane_mask": lane_mask,
        "gt": gt,
        "gt_mask": torch.rand(b, t, generator=g) > 0.05,
        "lane_logits": torch.randn(b, 3, generator=g),
        "ego": (gt[:, None] + torch.randn(b, 3, t, 2, generator=g)),
        "agent_traj": agent_traj,
        "agent_size": torch.tensor([4.5, 1.9]).expand(b, agents, 2).clone(),
        "agent_mask": torch.rand(b, agents, generator=g) > 0.2,
        "agent_scores": torch.randn(b, agents, modes, generator=g),
        "agent_start_xy": start,
    }


def run(
    batch: dict[str, torch.Tensor], loss: PGSLoss, per_slot: bool = True
) -> tuple[PGSLossOutput, torch.Tensor, torch.Tensor]:
    lanes = filter_relevant_lanes(batch["centerlines"], lane_mask=batch["lane_mask"])
    logits = batch["lane_logits"].clone().requires_grad_()
    ego = (batch["ego"] if per_slot else batch["ego"][:, 0]).clone().requires_grad_()
    out = loss(
        logits,
        ego,
        lanes,
        batch["gt"],
        gt_mask=batch["gt_mask"],
        agent_traj=batch["agent_traj"],
        agent_size=batch["agent_size"],
        agent_mask=batch["agent_mask"],
        agent_scores=batch["agent_scores"],
        agent_start_xy=batch["agent_start_xy"],
    )
    return out, logits, ego


def graph_nodes(t: torch.Tensor) -> set[str]:
    seen: set[str] = set()
    stack = [t.grad_fn]
    visited = set()
    while stack:
        fn = stack.pop()
        if fn is None or fn in visited:
            continue
        visited.add(fn)
        seen.add(type(fn).__name__)
        stack.extend(f for f, _ in fn.next_functions)
    return seen


class TestPGSLoss:
    def test_end_to_end_vad_scale(self) -> None:
        batch = synthetic_batch()
        out, logits, ego = run(batch, PGSLoss(w_imitation=1.0))
        assert out.total.shape == () and torch.isfinite(out.total)
        out.total.backward()
        assert logits.grad is not None and ego.grad is not None
        assert out.collisions.shape == (8, 50, 6)
        assert out.stps_target.shape == (8, 6, 2) and out.plan.shape == (8, 6, 2)
        assert out.num_collisions > 0  # the synthetic agents cross the ego's path

    def test_terms_equal_their_functions(self) -> None:
        batch = synthetic_batch(seed=3)
        w = torch.tensor([1.074, 32.48, 26.505])
        loss = PGSLoss(w_imitation=0.5, class_weights=w, label_horizon=4, stps_radius=1.5)
        out, logits, ego = run(batch, loss)
        lanes = filter_relevant_lanes(batch["centerlines"], lane_mask=batch["lane_mask"])
        label = label_target_lane(lanes, batch["gt"], gt_mask=batch["gt_mask"], horizon=4)
        assert out.target_lane.tolist() == label.tolist()
        snapped = stps_targets(lanes, label, batch["gt"], 1.5, gt_mask=batch["gt_mask"])
        torch.testing.assert_close(out.stps_target, snapped.points)
        slot = torch.where(label < 0, 0, label)
        plan = ego[torch.arange(8), slot]
        torch.testing.assert_close(out.plan, plan)
        torch.testing.assert_close(out.mtps, mtps_loss(logits, label, lanes.valid, class_weights=w))
        torch.testing.assert_close(out.stps, stps_loss(plan, snapped.points, batch["gt_mask"]))
        torch.testing.assert_close(out.imitation, stps_loss(plan, batch["gt"], batch["gt_mask"]))
        ntps = ntps_loss(
            plan,
            batch["agent_traj"],
            batch["agent_size"],
            agent_mask=batch["agent_mask"],
            agent_scores=batch["agent_scores"],
            agent_start_xy=batch["agent_start_xy"],
        )
        torch.testing.assert_close(out.ntps, ntps)
        torch.testing.assert_close(
            out.total, out.mtps + 0.3 * out.stps + out.ntps + 0.5 * out.imitation
        )

    def test_ignored_samples_supervise_current_slot_with_expert(self) -> None:
        xs = torch.linspace(-10, 40, 20)
        far = torch.stack([xs, torch.full_like(xs, 30.0)], -1)[None, None]  # no relevant lane
        lanes = filter_relevant_lanes(far)
        gt = torch.stack([torch.linspace(2, 12, 6), torch.zeros(6)], -1)[None]
        ego = torch.zeros(1, 3, 6, 2, requires_grad=True)
        out = PGSLoss(w_ntps=0.0)(torch.zeros(1, 3), ego, lanes, gt)
        assert out.target_lane.tolist() == [IGNORE_INDEX]
        assert out.num_ignored.item() == 1
        torch.testing.assert_close(out.stps_target, gt)
        out.total.backward()
        assert ego.grad is not None
        assert ego.grad[0, 0].abs().sum() > 0 and (ego.grad[0, 1:] == 0).all()

    def test_target_slot_trajectory_is_supervised(self) -> None:
        xs = torch.linspace(-10, 40, 20)
        road = torch.stack(
            [torch.stack([xs, torch.full_like(xs, y)], -1) for y in (0.0, 3.5, -3.5)]
        )[None]
        lanes = filter_relevant_lanes(road)
        gt = torch.stack([torch.linspace(3, 18, 6), torch.linspace(0.5, 3.5, 6)], -1)[None]
        ego = torch.zeros(1, 3, 6, 2, requires_grad=True)
        out = PGSLoss(w_ntps=0.0)(torch.zeros(1, 3), ego, lanes, gt)
        assert out.target_lane.tolist() == [LaneSlot.LEFT]
        out.total.backward()
        assert ego.grad is not None
        assert (ego.grad[0, [0, 2]] == 0).all() and ego.grad[0, 1].abs().sum() > 0

    @pytest.mark.parametrize("name", list(ABLATIONS))
    def test_every_ablation_runs_and_skips_zero_terms(self, name: str) -> None:
        weights = ABLATIONS[name]
        batch = synthetic_batch(b=4, lanes=12, agents=6)
        per_slot = weights["w_mtps"] > 0
        out, logits, _ = run(batch, PGSLoss(**weights), per_slot=per_slot)
        out.total.backward()
        nodes = graph_nodes(out.total)
        for term, w in (
            ("mtps", "w_mtps"),
            ("stps", "w_stps"),
            ("ntps", "w_ntps"),
            ("imitation", "w_imitation"),
        ):
            value = getattr(out, term)
            if weights[w] == 0:
                assert value.grad_fn is None and value.item() == 0.0, term
        assert ("LogSoftmaxBackward0" in nodes) == (weights["w_mtps"] > 0)
        assert (logits.grad is not None) == (weights["w_mtps"] > 0)
        if weights["w_ntps"] == 0:
            assert not out.collisions.any()

    def test_base_needs_neither_logits_nor_lanes(self) -> None:
        gt = torch.stack([torch.linspace(2, 12, 6), torch.zeros(6)], -1)[None]
        ego = torch.zeros(1, 6, 2, requires_grad=True)
        out = pgs_loss(None, ego, None, gt, w_mtps=0, w_stps=0, w_ntps=0, w_imitation=1.0)
        assert out.target_lane.tolist() == [IGNORE_INDEX]
        torch.testing.assert_close(out.total, stps_loss(ego, gt))

    def test_empty_batch_and_no_agents(self) -> None:
        batch = synthetic_batch(b=2, lanes=5, agents=0)
        out, _, _ = run(batch, PGSLoss(w_imitation=1.0))
        assert torch.isfinite(out.total) and out.ntps.item() == 0.0
        out.total.backward()
        empty = synthetic_batch(b=1, lanes=5, agents=3)
        empty = {k: v[:0] for k, v in empty.items()}
        out, _, _ = run(empty, PGSLoss(w_imitation=1.0))
        assert out.total.item() == 0.0
        out.total.backward()

    def test_module_repr_and_buffer(self) -> None:
        loss = PGSLoss(class_weights=torch.tensor([1.0, 2.0, 3.0]))
        assert list(loss.state_dict()) == ["class_weights"]
        assert "w_stps=0.3" in repr(loss)
        assert "class_weights=[1.0, 2.0, 3.0]" in repr(loss)
        assert not list(loss.children())  # no sub-modules whose settings it ignores
        # A 0.1.0 checkpoint (weights in the old ``mtps`` sub-module) still loads.
        fresh = PGSLoss(class_weights=torch.zeros(3) + 1)
        fresh.load_state_dict({"mtps.class_weights": torch.tensor([4.0, 5.0, 6.0])})
        assert fresh.class_weights is not None
        assert fresh.class_weights.tolist() == [4.0, 5.0, 6.0]

    def test_bad_input(self) -> None:
        batch = synthetic_batch(b=2, lanes=5, agents=3)
        lanes = filter_relevant_lanes(batch["centerlines"])
        with pytest.raises(ValueError, match="`lane_logits`"):
            pgs_loss(None, batch["ego"], lanes, batch["gt"], w_ntps=0)
        with pytest.raises(ValueError, match="`lanes`"):
            pgs_loss(batch["lane_logits"], batch["ego"], None, batch["gt"], w_ntps=0)
        with pytest.raises(ValueError, match="`agent_traj` and `agent_size` are required"):
            pgs_loss(batch["lane_logits"], batch["ego"], lanes, batch["gt"])
        with pytest.raises(ValueError, match=r"`ego_traj` must have shape \(B, 3, T, 2\)"):
            pgs_loss(batch["lane_logits"], batch["ego"][:, :2], lanes, batch["gt"], w_ntps=0)
        with pytest.raises(
            ValueError, match=r"`gt_traj` must have shape \(B, T, 2\) = \(2, 6, 2\)"
        ):
            pgs_loss(batch["lane_logits"], batch["ego"], lanes, batch["gt"][:, :5], w_ntps=0)
        with pytest.raises(ValueError, match="`agent_traj`"):
            pgs_loss(
                batch["lane_logits"],
                batch["ego"],
                lanes,
                batch["gt"],
                agent_traj=batch["agent_traj"][..., :5, :],
                agent_size=batch["agent_size"],
                agent_scores=batch["agent_scores"],
            )
        with pytest.raises(ValueError, match="`w_stps`"):
            PGSLoss(w_stps=-1.0)
        with pytest.raises(ValueError, match="`stps_mode`"):
            PGSLoss(stps_mode="nearest")


@pytest.mark.slow
def test_compile_fullgraph_matches_eager() -> None:
    torch._dynamo.reset()
    batch = synthetic_batch(b=4, lanes=16, agents=8)
    loss = PGSLoss(w_imitation=1.0, label_horizon=4)
    lanes = filter_relevant_lanes(batch["centerlines"], lane_mask=batch["lane_mask"])

    def step(logits: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        out = loss(
            logits,
            ego,
            lanes,
            batch["gt"],
            gt_mask=batch["gt_mask"],
            agent_traj=batch["agent_traj"],
            agent_size=batch["agent_size"],
            agent_mask=batch["agent_mask"],
            agent_scores=batch["agent_scores"],
        )
        return out.total

    eager = step(batch["lane_logits"], batch["ego"])
    compiled = torch.compile(step, fullgraph=True)(batch["lane_logits"], batch["ego"])
    torch.testing.assert_close(compiled, eager)


class TestIssue14:
    """Settings checked by one checker; degenerate inputs; PGSInputs fed directly."""

    def test_function_checks_settings_even_without_lanes(self) -> None:
        ego, gt = torch.zeros(2, 6, 2), torch.zeros(2, 6, 2)
        base = {"w_mtps": 0.0, "w_stps": 0.0, "w_ntps": 0.0, "w_imitation": 1.0}
        for bad in (
            {"stps_mode": "bogus"},
            {"stps_radius": -1.0},
            {"ntps_margin": math.inf},
            {"label_horizon": 0},
            {"w_ntps": float("nan")},
            {"agent_modes": "best"},
            {"ego_size": (math.inf, 1.8)},
        ):
            name = f"`{next(iter(bad))}"
            with pytest.raises(ValueError, match=name):
                pgs_loss(None, ego, None, gt, **{**base, **bad})  # type: ignore[arg-type]
            with pytest.raises(ValueError, match=name):
                PGSLoss(**{**base, **bad})  # type: ignore[arg-type]
        for bad_type in ({"label_horizon": True}, {"label_terminal": 1.5}):
            with pytest.raises(TypeError):
                pgs_loss(None, ego, None, gt, **{**base, **bad_type})  # type: ignore[arg-type]
            with pytest.raises(TypeError):
                PGSLoss(**{**base, **bad_type})  # type: ignore[arg-type]

    def test_zero_steps(self) -> None:
        batch = synthetic_batch(b=2, lanes=5, agents=3, t=6)
        lanes = filter_relevant_lanes(batch["centerlines"], lane_mask=batch["lane_mask"])
        ego = torch.zeros(2, 3, 0, 2, requires_grad=True)
        out = pgs_loss(
            batch["lane_logits"], ego, lanes, torch.zeros(2, 0, 2),
            agent_traj=batch["agent_traj"][..., :0, :], agent_size=batch["agent_size"],
            agent_scores=batch["agent_scores"], w_imitation=1.0,
        )  # fmt: skip
        assert out.target_lane.tolist() == [IGNORE_INDEX] * 2
        assert out.total.item() == 0.0 and out.collisions.shape == (2, 3, 0)
        out.total.backward()

    def test_bad_types_raise_named_errors(self) -> None:
        batch = synthetic_batch(b=2, lanes=5, agents=3)
        lanes = filter_relevant_lanes(batch["centerlines"])
        with pytest.raises(TypeError, match=r"`ego_traj` must be a torch\.Tensor, got ndarray"):
            pgs_loss(batch["lane_logits"], batch["ego"].numpy(), lanes, batch["gt"], w_ntps=0)
        with pytest.raises(TypeError, match="`lanes` must be RelevantLanes, got tuple"):
            pgs_loss(batch["lane_logits"], batch["ego"], (1, 2), batch["gt"], w_ntps=0)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match=r"`gt_traj` must be a torch\.Tensor, got list"):
            pgs_loss(batch["lane_logits"], batch["ego"], lanes, [[0.0]], w_ntps=0)  # type: ignore[arg-type]

    def test_module_has_no_ignored_submodules_and_equals_function(self) -> None:
        batch = synthetic_batch(b=3, lanes=8, agents=4)
        w = torch.tensor([1.0, 2.0, 3.0])
        module = PGSLoss(class_weights=w, ntps_margin=2.0, agent_modes="all", w_imitation=1.0)
        out, _, _ = run(batch, module)
        lanes = filter_relevant_lanes(batch["centerlines"], lane_mask=batch["lane_mask"])
        ref = pgs_loss(
            batch["lane_logits"], batch["ego"], lanes, batch["gt"], gt_mask=batch["gt_mask"],
            agent_traj=batch["agent_traj"], agent_size=batch["agent_size"],
            agent_mask=batch["agent_mask"], agent_scores=batch["agent_scores"],
            agent_start_xy=batch["agent_start_xy"], class_weights=w, ntps_margin=2.0,
            agent_modes="all", w_imitation=1.0,
        )  # fmt: skip
        for a, b in zip(out, ref, strict=True):
            torch.testing.assert_close(a, b)
