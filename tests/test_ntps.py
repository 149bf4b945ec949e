"""Tests of the NTPS loss (hinge on SAT-overlapping future boxes)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from pgs_supervision import BENCH2DRIVE_EGO_SIZE, NTPSLoss, ntps_loss

CAR = (4.5, 1.8)


def line(x0: float, x1: float, y: float = 0.0, steps: int = 6) -> torch.Tensor:
    return torch.stack([torch.linspace(x0, x1, steps), torch.full((steps,), y)], -1)


def head_on() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ego driving +x at 2 m/step, an oncoming car at -2 m/step, 0.5 m to the left."""
    ego = line(1, 6)[None]
    agent = line(12, 2, 0.5)[None, None]
    return ego, agent, torch.tensor([[CAR]])


def circumradius(size: tuple[float, float]) -> float:
    return 0.5 * math.hypot(*size)


class TestNTPSValues:
    def test_head_on_hand_computed(self) -> None:
        ego, agent, size = head_on()
        # Boxes overlap at t = 3, 4, 5 (|dx| = 2, 1, 4 < (4.892 + 4.5) / 2).
        beta = circumradius(BENCH2DRIVE_EGO_SIZE) + circumradius(CAR)
        gaps = [math.hypot(2, 0.5), math.hypot(1, 0.5), math.hypot(4, 0.5)]
        expect = sum(beta - g for g in gaps)
        loss = ntps_loss(ego, agent, size, reduction="none")
        assert loss.shape == (1,)
        assert loss.item() == pytest.approx(expect, rel=1e-5)
        # A fixed margin of 3 m drops the t = 5 step (gap 4.03 m > 3 m).
        fixed = ntps_loss(ego, agent, size, margin=3.0)
        assert fixed.item() == pytest.approx((3 - gaps[0]) + (3 - gaps[1]), rel=1e-5)

    def test_zero_when_no_box_overlaps(self) -> None:
        ego = line(0, 10)[None].requires_grad_()
        agent = line(0, 10, 4.0)[None, None]  # parallel lane, 4 m to the left
        loss = ntps_loss(ego, agent, torch.tensor([[CAR]]))
        assert loss.item() == 0.0
        loss.backward()
        assert ego.grad is not None and (ego.grad == 0).all()

    def test_gradient_step_increases_distance(self) -> None:
        ego, agent, size = head_on()
        ego = ego.clone().requires_grad_()
        ntps_loss(ego, agent, size).backward()
        assert ego.grad is not None
        moved = ego.detach() - 0.1 * ego.grad
        before = torch.linalg.vector_norm(ego.detach() - agent[:, 0], dim=-1)
        after = torch.linalg.vector_norm(moved - agent[:, 0], dim=-1)
        overl = ego.grad.abs().sum(-1) > 0
        assert overl.sum() == 3
        assert (after[overl] > before[overl]).all()

    def test_no_gradient_to_agents_when_detached(self) -> None:
        ego, agent, size = head_on()
        ego = ego.clone().requires_grad_()
        agent = agent.clone().requires_grad_()
        ntps_loss(ego, agent, size).backward()
        assert agent.grad is None
        agent.grad = None
        ntps_loss(ego, agent, size, detach_agents=False).backward()
        assert agent.grad is not None and agent.grad.abs().sum() > 0

    def test_coinciding_centres_give_finite_gradient(self) -> None:
        ego = line(0, 5)[None].requires_grad_()
        loss = ntps_loss(ego, ego.detach()[:, None].clone(), torch.tensor([[CAR]]))
        loss.backward()
        assert ego.grad is not None and torch.isfinite(ego.grad).all()
        assert loss.item() > 0

    def test_agent_mask_and_non_finite_agents(self) -> None:
        ego, agent, size = head_on()
        both = torch.cat([agent, agent], 1)
        sizes = torch.cat([size, size], 1)
        one = ntps_loss(ego, agent, size)
        masked = ntps_loss(ego, both, sizes, agent_mask=torch.tensor([[True, False]]))
        torch.testing.assert_close(masked, one)
        nan_agent = both.clone()
        nan_agent[0, 1] = float("nan")
        torch.testing.assert_close(ntps_loss(ego, nan_agent, sizes), one)

    def test_stationary_agent_keeps_start_heading(self) -> None:
        # A car parked across the road (yaw pi/2) 3 m ahead of the ego's path, 2.5 m left.
        ego = line(0, 10)[None]
        parked = torch.tensor([[3.0, 2.5]]).expand(6, 2)[None, None].clone()
        size = torch.tensor([[CAR]])
        across = ntps_loss(
            ego,
            parked,
            size,
            agent_start_xy=torch.tensor([[[3.0, 2.5]]]),
            agent_start_heading=torch.tensor([[math.pi / 2]]),
        )
        along = ntps_loss(
            ego,
            parked,
            size,
            agent_start_xy=torch.tensor([[[3.0, 2.5]]]),
            agent_start_heading=torch.tensor([[0.0]]),
        )
        assert across.item() > 0  # the transverse car reaches into the ego's path
        assert along.item() == 0.0  # aligned it stays 2.5 m to the left, clear

    @pytest.mark.parametrize("reduction", ["none", "mean", "sum"])
    def test_empty_agents(self, reduction: str) -> None:
        ego = line(0, 5)[None].expand(2, -1, -1).clone().requires_grad_()
        loss = ntps_loss(ego, torch.zeros(2, 0, 6, 2), torch.zeros(2, 0, 2), reduction=reduction)
        assert not torch.isnan(loss).any()
        assert (loss == 0).all()
        loss.sum().backward()

    def test_empty_batch(self) -> None:
        loss = ntps_loss(torch.zeros(0, 6, 2), torch.zeros(0, 3, 6, 2), torch.zeros(0, 3, 2))
        assert loss.item() == 0.0

    def test_gradcheck(self) -> None:
        ego, agent, size = head_on()
        ego = ego.double().requires_grad_()
        assert torch.autograd.gradcheck(
            lambda e: ntps_loss(e, agent.double(), size.double()), (ego,)
        )

    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
    def test_half_precision(self, dtype: torch.dtype) -> None:
        ego, agent, size = head_on()
        loss = ntps_loss(ego.to(dtype), agent.to(dtype), size.to(dtype))
        assert loss.dtype == torch.float32
        torch.testing.assert_close(loss, ntps_loss(ego, agent, size), atol=5e-2, rtol=2e-2)


class TestModes:
    def modes(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        ego, agent, size = head_on()
        clear = line(12, 2, 6.0)[None, None]  # same motion, 6 m to the left: no overlap
        traj = torch.stack([agent[:, 0], clear[:, 0]], 1)[:, None]  # (1, 1, K=2, T, 2)
        return ego, traj, size, torch.tensor([[[0.0, math.log(3.0)]]])  # p = 1/4, 3/4

    def test_top1_all_weighted(self) -> None:
        ego, traj, size, scores = self.modes()
        colliding = ntps_loss(ego, traj[:, :, 0], size).item()
        assert colliding > 0
        top1 = ntps_loss(ego, traj, size, agent_scores=scores)
        assert top1.item() == 0.0  # the likely mode is clear
        flipped = ntps_loss(ego, traj, size, agent_scores=scores.flip(-1))
        assert flipped.item() == pytest.approx(colliding)
        every = ntps_loss(ego, traj, size, agent_modes="all")
        assert every.item() == pytest.approx(colliding)
        weighted = ntps_loss(ego, traj, size, agent_scores=scores, agent_modes="weighted")
        assert weighted.item() == pytest.approx(0.25 * colliding, rel=1e-5)

    def test_scores_required(self) -> None:
        ego, traj, size, _ = self.modes()
        with pytest.raises(ValueError, match="needs `agent_scores`"):
            ntps_loss(ego, traj, size)
        with pytest.raises(ValueError, match="`agent_modes`"):
            ntps_loss(ego, traj, size, agent_modes="best")

    def test_module_equals_function(self) -> None:
        ego, traj, size, scores = self.modes()
        for mode in ("top1", "all", "weighted"):
            mod = NTPSLoss(2.5, CAR, agent_modes=mode, reduction="sum")
            torch.testing.assert_close(
                mod(ego, traj, size, agent_scores=scores),
                ntps_loss(
                    ego,
                    traj,
                    size,
                    margin=2.5,
                    ego_size=CAR,
                    agent_modes=mode,
                    agent_scores=scores,
                    reduction="sum",
                ),
            )
        assert "agent_modes='top1'" in repr(NTPSLoss())


class TestNTPSProperties:
    @given(
        st.floats(-math.pi, math.pi),
        st.floats(-1e4, 1e4),
        st.floats(-1e4, 1e4),
        st.integers(0, 2**31 - 1),
    )
    def test_rigid_motion_invariance(self, theta: float, tx: float, ty: float, seed: int) -> None:
        g = torch.Generator().manual_seed(seed)
        ego = torch.cumsum(torch.rand(1, 6, 2, generator=g, dtype=torch.float64) * 2, 1)
        agents = ego[:, None] + torch.randn(1, 4, 6, 2, generator=g, dtype=torch.float64) * 2.5
        size = torch.rand(1, 4, 2, generator=g, dtype=torch.float64) * 3 + 1
        c, s = math.cos(theta), math.sin(theta)
        rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
        shift = torch.tensor([tx, ty], dtype=torch.float64)

        def move(x: torch.Tensor) -> torch.Tensor:
            return x @ rot.T + shift

        kw = {
            "agent_start_xy": agents[:, :, 0] - 0.5,
            "agent_start_heading": torch.zeros(1, 4).double(),
        }
        base = ntps_loss(
            ego,
            agents,
            size,
            ego_start_xy=torch.zeros(1, 2).double(),
            ego_start_heading=torch.zeros(1).double(),
            **kw,
            reduction="none",
        )
        moved = ntps_loss(
            move(ego),
            move(agents),
            size,
            ego_start_xy=shift[None],
            ego_start_heading=torch.tensor([theta]).double(),
            agent_start_xy=move(kw["agent_start_xy"]),
            agent_start_heading=kw["agent_start_heading"] + theta,
            reduction="none",
        )
        torch.testing.assert_close(moved, base, atol=1e-6, rtol=1e-6)

    @given(st.integers(0, 2**31 - 1), st.integers(0, 3))
    def test_padding_agents_do_not_change_result(self, seed: int, pad: int) -> None:
        g = torch.Generator().manual_seed(seed)
        ego = torch.cumsum(torch.rand(2, 6, 2, generator=g) * 2, 1)
        agents = ego[:, None] + torch.randn(2, 3, 6, 2, generator=g) * 3
        size = torch.rand(2, 3, 2, generator=g) * 3 + 1
        ref = ntps_loss(ego, agents, size, reduction="none")
        junk = torch.randn(2, pad, 6, 2, generator=g)
        padded = ntps_loss(
            ego,
            torch.cat([agents, ego[:, None].expand(-1, pad, -1, -1) + junk], 1),
            torch.cat([size, torch.ones(2, pad, 2)], 1),
            agent_mask=torch.cat([torch.ones(2, 3), torch.zeros(2, pad)], 1).bool(),
            reduction="none",
        )
        torch.testing.assert_close(padded, ref)


class TestNTPSBadInput:
    def test_shapes(self) -> None:
        ego, agent, size = head_on()
        with pytest.raises(
            ValueError,
            match=r"`agent_traj` must have shape \(B, A, T, 2\) = \(1, A, 6, 2\), "
            r"got \(1, 1, 5, 2\)",
        ):
            ntps_loss(ego, agent[:, :, :5], size)
        with pytest.raises(ValueError, match="`agent_size`"):
            ntps_loss(ego, agent, torch.zeros(1, 2, 2))
        with pytest.raises(ValueError, match="`ego_traj`"):
            ntps_loss(ego[..., :1], agent, size)
        with pytest.raises(ValueError, match="`agent_scores`"):
            ntps_loss(ego, agent, size, agent_scores=torch.zeros(1, 1, 6))
        with pytest.raises(TypeError, match="`agent_mask` must be a bool tensor"):
            ntps_loss(ego, agent, size, agent_mask=torch.ones(1, 1))
        with pytest.raises(TypeError, match="`agent_traj` must be a floating-point tensor"):
            ntps_loss(ego, agent.long(), size)
        with pytest.raises(ValueError, match="`margin`"):
            NTPSLoss(margin=-1.0)
        with pytest.raises(ValueError, match="`ego_size`"):
            ntps_loss(ego, agent, size, ego_size=(1.0,))  # type: ignore[arg-type]


@pytest.mark.slow
def test_compile_fullgraph_matches_eager() -> None:
    torch._dynamo.reset()
    g = torch.Generator().manual_seed(0)
    ego = torch.cumsum(torch.rand(4, 6, 2, generator=g) * 2, 1)
    agents = ego[:, None, None] + torch.randn(4, 5, 3, 6, 2, generator=g) * 3
    size = torch.rand(4, 5, 2, generator=g) * 3 + 1
    scores = torch.randn(4, 5, 3, generator=g)
    loss = NTPSLoss(agent_modes="weighted")
    eager = loss(ego, agents, size, agent_scores=scores)
    compiled = torch.compile(loss, fullgraph=True)(ego, agents, size, agent_scores=scores)
    torch.testing.assert_close(compiled, eager)


@given(st.integers(0, 2**31 - 1), st.sampled_from([torch.float32, torch.float64]))
def test_direction_path_equals_box_overlap_oracle(seed: int, dtype: torch.dtype) -> None:
    """NTPS's atan2-free mask equals box_overlap on trajectory_boxes (the public path)."""
    from pgs_supervision._reference import box_sep_dirs, trajectory_directions
    from pgs_supervision.sat import _DEFAULT_MIN_STEP, box_separation, trajectory_boxes

    g = torch.Generator().manual_seed(seed)
    steps = torch.rand(3, 1, 6, 2, generator=g, dtype=dtype) * 3
    steps[..., ::3, :] *= 0.01  # some stationary steps keep the previous heading
    ego = torch.cumsum(steps, 2)
    agents = ego + torch.randn(3, 4, 6, 2, generator=g, dtype=dtype) * 3
    e_size = torch.rand(3, 1, 2, generator=g, dtype=dtype) * 4 + 0.5
    a_size = torch.rand(3, 4, 2, generator=g, dtype=dtype) * 4 + 0.5
    e_xy, a_xy = torch.zeros(3, 1, 2, dtype=dtype), agents[:, :, 0] - 1.0
    e_h = torch.randn(3, 1, generator=g, dtype=dtype)
    a_h = torch.randn(3, 4, generator=g, dtype=dtype)
    ec, es = trajectory_directions(
        ego[..., 0], ego[..., 1], e_xy[..., 0], e_xy[..., 1], e_h, _DEFAULT_MIN_STEP
    )
    ac, as_ = trajectory_directions(
        agents[..., 0], agents[..., 1], a_xy[..., 0], a_xy[..., 1], a_h, _DEFAULT_MIN_STEP
    )
    d = agents - ego
    fast = box_sep_dirs(
        d[..., 0],
        d[..., 1],
        e_size[..., :1],
        e_size[..., 1:],
        ec,
        es,
        a_size[..., :1],
        a_size[..., 1:],
        ac,
        as_,
    )
    ref = box_separation(
        trajectory_boxes(ego, e_size, e_xy, e_h), trajectory_boxes(agents, a_size, a_xy, a_h)
    )
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(fast, ref, atol=tol, rtol=tol)
    clear = ref.abs() > tol
    assert ((fast <= 0) == (ref <= 0))[clear].all()


def test_nan_gap_in_agent_keeps_heading_after_the_gap() -> None:
    """Steps after a missing prediction use the last good heading (as trajectory_headings)."""
    from pgs_supervision import AgentForecast, EgoStart
    from pgs_supervision.losses import _ntps_config, _ntps_terms
    from pgs_supervision.sat import box_overlap, trajectory_boxes

    # An agent driving +y (heading pi/2) past the ego's path, one step missing.
    agent = torch.tensor([[[[6.0, -6.0], [6.0, -4.0], [float("nan")] * 2, [6.0, 0.0], [6.0, 2.0]]]])
    ego = torch.tensor([[[1.0, 0.0], [1.5, 0.0], [1.8, 0.0], [2.0, 0.0], [2.2, 0.0]]])
    size = torch.tensor([[[4.5, 1.8]]])
    start = torch.tensor([[[6.0, -8.0]]])
    heading = torch.tensor([[math.pi / 2]])
    terms = _ntps_terms(
        ego,
        AgentForecast(agent, size, start_xy=start, start_heading=heading),
        EgoStart(),
        _ntps_config(None, (4.5, 1.8), "top1", True),
    )
    ref = box_overlap(
        trajectory_boxes(ego, torch.tensor([[4.5, 1.8]]), torch.zeros(1, 2), torch.zeros(1))[
            :, None
        ],
        trajectory_boxes(agent, size, start, heading),
    ) & torch.isfinite(agent).all(-1)
    assert terms.collisions.tolist() == ref.tolist()
    # Right after the gap the agent still points along +y (x extent 5.1..6.9 m) and the
    # ego (x up to 4.25 m) is clear; a heading from the gap (along +x) would overlap.
    assert not terms.collisions[0, 0, 3]


@given(st.integers(0, 9), st.integers(0, 2**31 - 1))
def test_last_valid_step_matches_cummax_in_any_dim(steps: int, seed: int) -> None:
    """The doubling scan equals the sequential definition (cummax), time last or first."""
    from pgs_supervision._reference import last_valid_step as _last_valid_step

    g = torch.Generator().manual_seed(seed)
    valid = torch.rand(3, 2, steps, generator=g) > 0.5
    idx = torch.arange(1, steps + 1).expand_as(valid)
    want = torch.where(valid, idx, 0)
    if steps:
        want = torch.cummax(want, dim=-1).values
    assert torch.equal(_last_valid_step(valid), want)
    assert torch.equal(_last_valid_step(valid.movedim(-1, 0), dim=0), want.movedim(-1, 0))


@pytest.mark.parametrize("modes", ["top1", "all", "weighted"])
def test_mask_kernel_equals_the_reference(monkeypatch: pytest.MonkeyPatch, modes: str) -> None:
    """The NTPS mask op's kernel gives the reference's losses and gradients."""
    g = torch.Generator().manual_seed(1)
    ego = torch.cumsum(torch.rand(3, 6, 2, generator=g) * 2, 1)
    agents = ego[:, None, None] + torch.randn(3, 40, 4, 6, 2, generator=g) * 3
    agents[0, 3, :, 2] = float("nan")  # a missing step
    size = torch.rand(3, 40, 2, generator=g) * 3 + 1
    scores = torch.randn(3, 40, 4, generator=g)
    mask = torch.rand(3, 40, generator=g) > 0.2
    results = []
    for kernels in ("auto", "reference"):
        monkeypatch.setenv("PGS_KERNELS", kernels)
        e = ego.clone().requires_grad_()
        out = ntps_loss(e, agents, size, agent_modes=modes, agent_scores=scores, agent_mask=mask)
        out.backward()
        results.append((out.detach(), e.grad))
    torch.testing.assert_close(results[0][0], results[1][0])
    torch.testing.assert_close(results[0][1], results[1][1])
    assert results[1][0] > 0  # the case has collisions


# --------------------------------------------------------------------------- issue 14


class TestScoreTypes:
    """Mode scores say what they are: logits (softmax) or probabilities (normalised)."""

    def modes(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
        ego, traj, size, _ = TestModes().modes()
        colliding = ntps_loss(ego, traj[:, :, 0], size).item()
        return ego, traj, size, colliding

    def test_probabilities_weight_modes_by_their_share(self) -> None:
        ego, traj, size, colliding = self.modes()
        # VAD-style sigmoid scores: the colliding mode 0.9, the clear one 0.05.
        probs = torch.tensor([[[0.9, 0.05]]])
        got = ntps_loss(
            ego, traj, size, agent_scores=probs, agent_score_type="probabilities",
            agent_modes="weighted",
        )  # fmt: skip
        assert got.item() == pytest.approx(0.9 / 0.95 * colliding, rel=1e-5)
        # As logits the same numbers would give softmax([0.9, 0.05])[0] = 0.70.
        as_logits = ntps_loss(ego, traj, size, agent_scores=probs, agent_modes="weighted")
        assert as_logits.item() == pytest.approx(torch.tensor([0.9, 0.05]).softmax(0)[0].item()
                                                 * colliding, rel=1e-5)  # fmt: skip

    def test_agent_forecast_carries_its_score_type(self) -> None:
        from pgs_supervision import AgentForecast

        ego, traj, size, colliding = self.modes()
        probs = torch.tensor([[[0.9, 0.05]]])
        agents = AgentForecast(traj, size, scores=probs, score_type="probabilities")
        got = ntps_loss(ego, agents, agent_modes="weighted")
        assert got.item() == pytest.approx(0.9 / 0.95 * colliding, rel=1e-5)
        module = NTPSLoss(agent_modes="weighted")(ego, agents)
        torch.testing.assert_close(module, got)
        with pytest.raises(ValueError, match="give the agent fields in it"):
            ntps_loss(ego, agents, size)
        with pytest.raises(ValueError, match="`agent_score_type`"):
            ntps_loss(ego, traj, size, agent_scores=probs, agent_score_type="sigmoid")

    @pytest.mark.parametrize("modes", ["top1", "weighted"])
    @pytest.mark.parametrize(
        "bad", [float("nan"), float("inf"), float("-inf")], ids=["nan", "posinf", "neginf"]
    )
    @pytest.mark.parametrize("score_type", ["logits", "probabilities"])
    def test_non_finite_scores_give_finite_loss_and_gradient(
        self, modes: str, bad: float, score_type: str
    ) -> None:
        ego, traj, size, _ = self.modes()
        ego = ego.clone().requires_grad_()
        for scores in (torch.tensor([[[bad, 0.5]]]), torch.full((1, 1, 2), bad)):
            loss = ntps_loss(
                ego, traj, size, agent_scores=scores, agent_modes=modes,
                agent_score_type=score_type,
            )  # fmt: skip
            (grad,) = torch.autograd.grad(loss, ego)
            assert torch.isfinite(loss) and torch.isfinite(grad).all()

    def test_non_finite_logit_rules(self) -> None:
        ego, traj, size, colliding = self.modes()
        nan_first = torch.tensor([[[float("nan"), 0.0]]])  # NaN: never picked
        assert ntps_loss(ego, traj, size, agent_scores=nan_first).item() == 0.0
        inf_first = torch.tensor([[[float("inf"), 0.0]]])  # +inf: certainly this mode
        got = ntps_loss(ego, traj, size, agent_scores=inf_first, agent_modes="weighted")
        assert got.item() == pytest.approx(colliding, rel=1e-5)
        none = torch.full((1, 1, 2), float("-inf"))  # no plausible mode: weight 0
        assert ntps_loss(ego, traj, size, agent_scores=none, agent_modes="weighted").item() == 0


class TestSettingsAndDegenerateInput:
    def test_function_and_module_accept_the_same_settings(self) -> None:
        ego, agent, size = head_on()
        for kwargs in (
            {"margin": math.inf},
            {"margin": float("nan")},
            {"margin": -1.0},
            {"ego_size": (math.inf, 1.8)},
            {"ego_size": (4.0, float("nan"))},
            {"ego_size": (-1.0, 1.8)},
            {"agent_modes": "best"},
        ):
            name = f"`{next(iter(kwargs))}"
            with pytest.raises(ValueError, match=name):
                ntps_loss(ego, agent, size, **kwargs)  # type: ignore[arg-type]
            with pytest.raises(ValueError, match=name):
                NTPSLoss(**kwargs)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="`margin` must be a number"):
            ntps_loss(ego, agent, size, margin=True)  # type: ignore[arg-type]

    def test_zero_steps_is_zero_with_gradient(self) -> None:
        ego = torch.zeros(2, 0, 2, requires_grad=True)
        for traj in (torch.zeros(2, 3, 0, 2), torch.zeros(2, 3, 4, 0, 2)):
            scores = torch.zeros(2, 3, 4) if traj.dim() == 5 else None
            loss = ntps_loss(ego, traj, torch.ones(2, 3, 2), agent_scores=scores)
            assert loss.item() == 0.0
            loss.backward()

    def test_start_state_dtypes_are_checked(self) -> None:
        ego, agent, size = head_on()
        with pytest.raises(TypeError, match="`ego_start_xy` must be a floating-point tensor"):
            ntps_loss(ego, agent, size, ego_start_xy=torch.zeros(1, 2, dtype=torch.long))
        with pytest.raises(TypeError, match="`agent_start_heading` must be a floating-point"):
            ntps_loss(ego, agent, size, agent_start_heading=torch.zeros(1, 1, dtype=torch.bool))

    def test_numpy_and_tuples_raise_named_type_errors(self) -> None:
        ego, agent, size = head_on()
        with pytest.raises(TypeError, match=r"`ego_traj` must be a torch\.Tensor, got ndarray"):
            ntps_loss(ego.numpy(), agent, size)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match=r"`agent_traj` must be a torch\.Tensor, got tuple"):
            ntps_loss(ego, (1.0, 2.0), size)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match=r"`agent_size` must be a torch\.Tensor"):
            ntps_loss(ego, agent, size.numpy())  # type: ignore[arg-type]

    def test_huge_or_non_finite_agent_sizes_stay_finite(self) -> None:
        ego, agent, size = head_on()
        ego = ego.clone().requires_grad_()
        huge = torch.full_like(size, 5e21)  # exp(50): a mis-decoded log size
        loss = ntps_loss(ego, agent, huge)
        (grad,) = torch.autograd.grad(loss, ego)
        assert torch.isfinite(loss) and torch.isfinite(grad).all()
        # A non-finite size is not an agent (as non-finite coordinates are not).
        inf = torch.cat([size, torch.full_like(size, math.inf)], 1)
        both = torch.cat([agent, agent], 1)
        torch.testing.assert_close(ntps_loss(ego, both, inf), ntps_loss(ego, agent, size))

    def test_ego_start_grouped_equals_separate(self) -> None:
        from pgs_supervision import EgoStart

        ego, agent, size = head_on()
        xy, heading = torch.tensor([[-1.0, 0.2]]), torch.tensor([0.3])
        grouped = ntps_loss(ego, agent, size, ego_start=EgoStart(xy, heading))
        separate = ntps_loss(ego, agent, size, ego_start_xy=xy, ego_start_heading=heading)
        torch.testing.assert_close(grouped, separate)
        with pytest.raises(ValueError, match="either `ego_start`"):
            ntps_loss(ego, agent, size, ego_start=EgoStart(xy), ego_start_xy=xy)


def test_hinge_eq15_hand_values_and_gradient() -> None:
    from pgs_supervision import ntps_hinge

    dist = torch.tensor([1.0, 2.5, 4.0, 0.5], dtype=torch.float64, requires_grad=True)
    overlap = torch.tensor([True, True, True, False])
    out = ntps_hinge(dist, 3.0, overlap)
    assert out.tolist() == [2.0, 0.5, 0.0, 0.0]
    out.sum().backward()
    assert dist.grad is not None and dist.grad.tolist() == [-1.0, -1.0, 0.0, 0.0]
    m = torch.tensor([2.0, 3.0, 5.0, 1.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda d: ntps_hinge(d, m, overlap), (torch.tensor([1.0, 2.5, 4.5, 0.5],
        dtype=torch.float64, requires_grad=True),),
    )  # fmt: skip
    empty = ntps_hinge(torch.zeros(0), 3.0, torch.zeros(0, dtype=torch.bool))
    assert empty.shape == (0,)


@pytest.mark.slow
def test_hinge_and_grouped_inputs_compile_fullgraph() -> None:
    from pgs_supervision import AgentForecast, EgoStart, ntps_hinge

    dist, overlap = torch.rand(5) * 4, torch.rand(5) > 0.3
    torch.testing.assert_close(
        torch.compile(ntps_hinge, fullgraph=True)(dist, 3.0, overlap),
        ntps_hinge(dist, 3.0, overlap),
    )
    ego, agent, size = head_on()
    probs = torch.tensor([[[0.9, 0.1]]])
    agents = AgentForecast(agent.expand(1, 1, 1, 6, 2).repeat(1, 1, 2, 1, 1), size,
                           scores=probs, score_type="probabilities")  # fmt: skip
    start = EgoStart(torch.zeros(1, 2), torch.zeros(1))

    def f(e: torch.Tensor) -> torch.Tensor:
        return ntps_loss(e, agents, agent_modes="weighted", ego_start=start)

    torch.testing.assert_close(torch.compile(f, fullgraph=True)(ego), f(ego))


@pytest.mark.parametrize("huge", [1e37, 3e38, math.inf, math.nan])
def test_absurd_agent_sizes_are_invalid_agents(huge: float) -> None:
    """A 1e37 m agent (an overflowed exp of a log size) is ignored, as a non-finite one.

    Its hinge margin would be 5e36 per step: the sum over steps overflowed to inf.
    """
    ego, agent, size = head_on()
    agents = torch.cat([agent, agent], 1)  # (1, 2, T, 2): the same car twice
    sizes = torch.cat([size, torch.tensor([[[huge, 1.8]]])], 1)
    loss = ntps_loss(ego, agents, sizes)
    assert torch.isfinite(loss)
    torch.testing.assert_close(loss, ntps_loss(ego, agent, size))
    mask = torch.tensor([[True, False]])
    torch.testing.assert_close(loss, ntps_loss(ego, agents, sizes, agent_mask=mask))
    big = torch.tensor([[[999.0, 1.8]]])  # up to 1 km a box counts
    assert ntps_loss(ego, agent, big) > ntps_loss(ego, agent, size)


def test_absurd_ego_sizes() -> None:
    ego, agent, size = head_on()
    with pytest.raises(
        ValueError, match=r"`ego_size` must be \(length, width\) in metres, at most"
    ):
        ntps_loss(ego, agent, size, ego_size=(1e37, 1.8))
    as_point = ntps_loss(ego, agent, size, ego_size=torch.tensor([0.0, 0.0]))
    loss = ntps_loss(ego, agent, size, ego_size=torch.tensor([1e37, 1.8]))
    torch.testing.assert_close(loss, as_point)  # a tensor's absurd size: a point, as NaN is
