"""Trajectory-set scoring: ``sat.first_collision`` against ``box_overlap`` + a reduction.

The oracle below materialises the (..., N, A, T) overlap mask with the public
``box_overlap`` and reduces it with a Python loop; ``first_collision`` must give exactly
its answers (the C kernel runs the same pair test as ``box_overlap``'s kernel, so even
touching pairs agree bit for bit).
"""

from __future__ import annotations

import math
from itertools import product

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from pgs_supervision import _cpu, _reference, sat

OPS = torch.ops.pgs_supervision
needs_kernels = pytest.mark.skipif(not _cpu.available(), reason="no C kernels installed")


def oracle(
    ego: torch.Tensor,
    agents: torch.Tensor,
    ego_mask: torch.Tensor | None = None,
    agent_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The full mask through ``box_overlap``, reduced candidate by candidate."""
    hit = sat.box_overlap(ego.unsqueeze(-3), agents.unsqueeze(-4))  # (..., N, A, T)
    if ego_mask is not None:
        hit = hit & ego_mask.unsqueeze(-2)
    if agent_mask is not None:
        if agent_mask.dim() == agents.dim() - 2:  # (..., A)
            agent_mask = agent_mask.unsqueeze(-1)
        hit = hit & agent_mask.unsqueeze(-3)
    num, num_agents, steps = hit.shape[-3:]
    flat = hit.reshape(math.prod(hit.shape[:-3]), num, num_agents, steps)
    step = torch.full(flat.shape[:2], -1, dtype=torch.long)
    agent = torch.full(flat.shape[:2], -1, dtype=torch.long)
    rows = flat.tolist()
    for i, n in product(range(flat.shape[0]), range(num)):
        for t in range(steps):
            who = [a for a in range(num_agents) if rows[i][n][a][t]]
            if who:
                step[i, n], agent[i, n] = t, who[0]
                break
    return step.view(hit.shape[:-2]), agent.view(hit.shape[:-2])


def assert_scores(
    ego: torch.Tensor,
    agents: torch.Tensor,
    ego_mask: torch.Tensor | None = None,
    agent_mask: torch.Tensor | None = None,
) -> sat.FirstCollision:
    out = sat.first_collision(ego, agents, ego_mask=ego_mask, agent_mask=agent_mask)
    step, agent = oracle(ego, agents, ego_mask, agent_mask)
    assert out.step.dtype == torch.long and out.agent.dtype == torch.long
    assert out.step.shape == step.shape and out.agent.shape == agent.shape
    assert torch.equal(out.step, step), (out.step, step)
    assert torch.equal(out.agent, agent), (out.agent, agent)
    return out


def random_boxes(shape: tuple[int, ...], g: torch.Generator, extent: float = 12.0) -> torch.Tensor:
    """Boxes in an ``extent`` square, 3-5 m long, 1.5-2.5 m wide, any heading."""
    x = torch.rand(*shape, 5, generator=g, dtype=torch.float64)
    x[..., :2] *= extent
    x[..., 2] = 3 + 2 * x[..., 2]
    x[..., 3] = 1.5 + x[..., 3]
    x[..., 4] = (x[..., 4] - 0.5) * 2 * math.pi
    return x.to(torch.float32)


def touching_copy(
    boxes: torch.Tensor, g: torch.Generator, size: torch.Tensor, *, corner_only: bool = False
) -> torch.Tensor:
    """Boxes of ``size`` (length, width) touching ``boxes`` (..., 5).

    Side to side or corner to corner, in float64 and then rounded to float32: on the
    boundary to within an ulp.
    """
    b = boxes.double()
    h, half = b[..., 4], 0.5 * b[..., 2:4]
    other = 0.5 * size.double().expand_as(half)
    kind = torch.randint(2 if corner_only else 0, 3, h.shape, generator=g)
    # offsets in the box's own frame: ahead, beside, diagonal (corner to corner)
    along = torch.where(kind == 1, 0.0, half[..., 0] + other[..., 0])
    across = torch.where(kind == 0, 0.0, half[..., 1] + other[..., 1])
    sign = torch.where(torch.rand(h.shape, generator=g, dtype=torch.float64) < 0.5, -1.0, 1.0)
    c, s = torch.cos(h), torch.sin(h)
    out = b.clone()
    out[..., 0] = b[..., 0] + sign * (along * c - across * s)
    out[..., 1] = b[..., 1] + sign * (along * s + across * c)
    out[..., 2:4] = size.double()
    return out.to(torch.float32)


def lead_shapes(draw: st.DrawFn) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Two leading shapes that broadcast (each dim equal, or 1 on one side)."""
    dims = draw(st.lists(st.integers(1, 3), max_size=2))
    a, b = [], []
    for n in dims:
        side = draw(st.sampled_from(["both", "a", "b"]))
        a.append(1 if side == "b" else n)
        b.append(1 if side == "a" else n)
    return tuple(a), tuple(b)


@st.composite
def scenes(draw: st.DrawFn) -> tuple[torch.Tensor, ...]:
    """Candidate and agent boxes with masks: random, touching, nested, far, stationary."""
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    lead_e, lead_a = lead_shapes(draw)
    num, num_agents, steps = (
        draw(st.integers(0, 6)),
        draw(st.integers(0, 6)),
        draw(st.integers(0, 4)),
    )
    kind = draw(st.sampled_from(["random", "touching", "nested", "far", "stationary"]))
    ego = random_boxes((*lead_e, num, steps), g)
    agents = random_boxes((*lead_a, num_agents, steps), g)
    if kind == "stationary":
        agents = agents[..., :1, :].expand_as(agents).clone()
    elif kind == "far":
        agents[..., :2] += 1e3
    elif kind in ("touching", "nested") and num and num_agents and steps:
        # agent a at step t derived from candidate a % N of the first batch element
        src = ego.reshape(-1, num, steps, 5)[0][torch.arange(num_agents) % num]  # (A, T, 5)
        if kind == "touching":
            derived = touching_copy(src, g, agents[..., 2:4].reshape(-1, num_agents, steps, 2)[0])
        else:  # a smaller box inside, turned
            derived = src.clone()
            derived[..., 2:4] *= 0.4
            derived[..., 4] += 0.7
        agents = derived.expand_as(agents).clone()
    special = draw(st.sampled_from(["none", "nan", "inf"]))
    if special != "none":
        value = math.nan if special == "nan" else math.inf
        for x in (ego, agents):
            flat = x.view(-1, 5)
            if flat.shape[0]:
                rows = torch.rand(flat.shape[0], generator=g) < 0.3
                flat[rows, draw(st.integers(0, 4))] = value
    ego_mask = agent_mask = None
    if draw(st.booleans()):
        ego_mask = torch.rand((*lead_e, num, steps), generator=g) < 0.8
    mask_kind = draw(st.sampled_from(["none", "agent", "step"]))
    if mask_kind == "agent":
        agent_mask = torch.rand((*lead_a, num_agents), generator=g) < 0.8
    elif mask_kind == "step":
        agent_mask = torch.rand((*lead_a, num_agents, steps), generator=g) < 0.8
    return ego, agents, ego_mask, agent_mask


@given(scenes())
def test_first_collision_equals_box_overlap_reduced(scene: tuple[torch.Tensor, ...]) -> None:
    assert_scores(*scene)


@given(scenes())
def test_first_collision_reference_equals_box_overlap_reduced(
    scene: tuple[torch.Tensor, ...],
) -> None:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PGS_KERNELS", "reference")
        assert_scores(*scene)


@needs_kernels
@pytest.mark.parametrize("num_agents", [1, 16, 70])
def test_near_touching_pairs_agree_bit_for_bit(num_agents: int) -> None:
    """Thousands of pairs within an ulp of touching, at every heading, agree bit for bit.

    The kernel's pair test is box_overlap's (same operands, same contraction into FMAs).
    """
    g = torch.Generator().manual_seed(num_agents)
    batch, steps = 4000 // num_agents, 3
    ego = random_boxes((batch, 1, steps), g)
    size = random_boxes((batch, num_agents, steps), g)[..., 2:4]
    agents = touching_copy(ego.expand(batch, num_agents, steps, 5), g, size)
    out = sat.first_collision(ego, agents)
    hit = sat.box_overlap(ego, agents)  # (batch, A, T): the candidate against each agent
    fraction = hit.float().mean().item()
    assert 0.05 < fraction < 0.95, fraction  # on the boundary: both answers occur
    step, agent = oracle(ego, agents)
    assert torch.equal(out.step, step)
    assert torch.equal(out.agent, agent)


@needs_kernels
def test_bounding_circle_rejection_keeps_boundary_pairs() -> None:
    """Similar boxes (one aspect ratio) corner to corner on their diagonal.

    The centre distance equals the sum of the half diagonals, so the circle test is on its
    boundary to within an ulp: a circle test even 1e-6 (relative) tighter than the boxes'
    would skip pairs that box_overlap calls touching (the margin keeps it on the safe side
    of every rounding).
    """
    g = torch.Generator().manual_seed(7)
    ego = random_boxes((4000, 1, 1), g)
    index = torch.arange(4000)  # pairs 100 m apart: no other box is near a pair
    ego[:, 0, 0, 0] += 100.0 * (index % 64)
    ego[:, 0, 0, 1] += 100.0 * (index // 64)
    scale = 0.5 + torch.rand(4000, 1, 1, 1, generator=g)
    agents = touching_copy(ego, g, ego[..., 2:4] * scale, corner_only=True)
    hit = sat.box_overlap(ego, agents)
    assert 0.05 < hit.float().mean().item() < 0.95
    out = sat.first_collision(ego, agents)
    assert torch.equal(out.step, torch.where(hit[..., 0], 0, -1))
    # the outer-product kernel of the broadcast box_overlap has the same circle test
    outer = sat.box_overlap(ego[:, None, 0], agents[None, :, 0])  # (4000, 4000, 1)
    assert torch.equal(outer.diagonal()[0], hit[:, 0, 0])


def test_hand_computed_cases() -> None:
    """4 x 2 boxes at heading 0 unless stated.

    Candidate 0 moves along +x (x = 0, 5, 10); agent 0 waits at x = 14 (touches at step 2),
    agent 1 at x = 9, y = 1.5 (overlaps at step 1); agent 2 drives at y = 30 (never).
    Candidate 1 stays at the origin turned by 45 degrees as a 2 x 2 square (half diagonal
    sqrt 2): agent 3 is a 2 x 2 square at (2.45, -40) for two steps, then at (2.45, 0): its
    rear edge at 1.45 > sqrt(2), so it misses; agent 4 corner-touches candidate 2 only.
    Candidate 2 (4 x 2 at (0, -20)) touches agent 4 = a 4 x 2 box at (4, -18) corner to
    corner on the diagonal at step 0 (centre distance = the sum of the half diagonals, so
    the bounding-circle test sits exactly on its boundary).
    """
    box = torch.tensor
    ego = torch.stack(
        [
            box([[0.0, 0, 4, 2, 0], [5, 0, 4, 2, 0], [10, 0, 4, 2, 0]]),
            box([[0.0, 0, 2, 2, math.pi / 4]] * 3),
            box([[0.0, -20, 4, 2, 0]] * 3),
        ]
    )
    agents = torch.stack(
        [
            box([[14.0, 0, 4, 2, 0]] * 3),
            box([[40.0, 0, 4, 2, 0], [9, 1.5, 4, 2, 0], [40, 0, 4, 2, 0]]),
            box([[0.0, 30, 4, 2, 0], [5, 30, 4, 2, 0], [10, 30, 4, 2, 0]]),
            box([[2.45, -40, 2, 2, 0], [2.45, -40, 2, 2, 0], [2.45, 0, 2, 2, 0]]),
            box([[4.0, -18, 4, 2, 0], [40, 40, 4, 2, 0], [40, 40, 4, 2, 0]]),
        ]
    )
    out = assert_scores(ego, agents)
    assert out.step.tolist() == [1, -1, 0]
    assert out.agent.tolist() == [1, -1, 4]
    # masking agent 1 leaves agent 0's touch at step 2; masking step 1 of the candidate too
    mask = torch.tensor([True, False, True, True, True])
    out = assert_scores(ego, agents, agent_mask=mask)
    assert out.step.tolist() == [2, -1, 0] and out.agent.tolist() == [0, -1, 4]
    ego_mask = torch.tensor([[True, False, True]] * 3)
    out = assert_scores(ego, agents, ego_mask=ego_mask)
    assert out.step.tolist() == [2, -1, 0] and out.agent.tolist() == [0, -1, 4]
    # the 45-degree square reaches 2.45 - 1 - sqrt(2) < 0 once agent 3 is at x = 2.4
    closer = agents.clone()
    closer[3, 2, 0] = 2.4
    out = assert_scores(ego, closer)
    assert out.step.tolist() == [1, 2, 0] and out.agent.tolist() == [1, 3, 4]
    # several agents at the same step: the lowest index
    both = agents.clone()
    both[0, 1] = both[1, 1]
    out = assert_scores(ego, both)
    assert out.step.tolist() == [1, -1, 0] and out.agent.tolist() == [0, -1, 4]


def test_nan_boxes_never_collide() -> None:
    ego = torch.tensor([[[0.0, 0, 4, 2, 0]]])
    for field in range(5):
        agents = ego.clone()  # the same box: overlaps unless a field is NaN
        agents[0, 0, field] = math.nan
        assert sat.first_collision(ego, agents).step.tolist() == [-1]
        assert sat.first_collision(agents, ego).step.tolist() == [-1]
    assert sat.first_collision(ego, ego.clone()).step.tolist() == [0]


@pytest.mark.parametrize(
    ("num", "num_agents", "steps"), [(0, 3, 4), (3, 0, 4), (3, 4, 0), (0, 0, 0)]
)
def test_empty_sets(num: int, num_agents: int, steps: int) -> None:
    g = torch.Generator().manual_seed(0)
    ego, agents = random_boxes((2, num, steps), g), random_boxes((2, num_agents, steps), g)
    out = sat.first_collision(ego, agents, agent_mask=torch.ones(2, num_agents, dtype=torch.bool))
    assert out.step.shape == (2, num) and out.agent.shape == (2, num)
    assert (out.step == -1).all() and (out.agent == -1).all()


def test_many_steps_and_agents_cross_tiles() -> None:
    """T > 64 (candidates' axes in several tiles) and A > 64.

    The only collision of candidate 0 is agent 69 at step 100; candidate 1 collides at step
    3 (early exit in the first tile).
    """
    steps, num_agents = 130, 70
    t = torch.arange(steps, dtype=torch.float32)
    ego = torch.zeros(2, steps, 5)
    ego[:, :, 0] = t  # drives along x, 1 m per step
    ego[:, :, 2:4] = torch.tensor([4.0, 2.0])
    ego[1, :, 1] = 50.0
    agents = torch.zeros(num_agents, steps, 5)
    agents[:, :, 1] = -100.0 - 10 * torch.arange(num_agents, dtype=torch.float32)[:, None]
    agents[:, :, 2:4] = torch.tensor([4.0, 2.0])
    agents[69, 100, 0], agents[69, 100, 1] = 102.0, 1.0  # overlaps at step 100 only
    agents[5, 3, 0], agents[5, 3, 1] = 3.0, 50.0
    out = assert_scores(ego, agents)
    assert out.step.tolist() == [100, 3] and out.agent.tolist() == [69, 5]


@needs_kernels
def test_threads_give_the_same_answers() -> None:
    g = torch.Generator().manual_seed(3)
    ego, agents = random_boxes((1500, 6), g, 200.0), random_boxes((64, 6), g, 200.0)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = sat.first_collision(ego, agents)
        torch.set_num_threads(4)
        many = sat.first_collision(ego, agents)
    finally:
        torch.set_num_threads(threads)
    step, agent = oracle(ego, agents)
    assert 0.2 < (step >= 0).float().mean().item() < 0.9
    assert torch.equal(one.step, step) and torch.equal(one.agent, agent)
    assert torch.equal(many.step, step) and torch.equal(many.agent, agent)


@needs_kernels
def test_kernel_equals_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    """Random scenes (no pair near the boundary): C kernel == eager reference."""
    g = torch.Generator().manual_seed(1)
    ego, agents = random_boxes((3, 200, 6), g, 100.0), random_boxes((1, 40, 6), g, 100.0)
    ego_mask = torch.rand(3, 200, 6, generator=g) < 0.9
    agent_mask = torch.rand(3, 40, generator=g) < 0.9
    fast = sat.first_collision(ego, agents, ego_mask=ego_mask, agent_mask=agent_mask)
    monkeypatch.setenv("PGS_KERNELS", "reference")
    ref = sat.first_collision(ego, agents, ego_mask=ego_mask, agent_mask=agent_mask)
    assert 0.2 < (ref.step >= 0).float().mean().item() < 0.95
    assert torch.equal(fast.step, ref.step) and torch.equal(fast.agent, ref.agent)


def test_dtypes_and_no_gradient() -> None:
    g = torch.Generator().manual_seed(2)
    ego, agents = random_boxes((30, 4), g), random_boxes((8, 4), g)
    expected = oracle(ego.double(), agents.double())
    out64 = sat.first_collision(ego.double(), agents.double())
    assert torch.equal(out64.step, expected[0]) and torch.equal(out64.agent, expected[1])
    half = sat.first_collision(ego.half(), agents.half())  # computed in float32
    expected = oracle(ego.half().float(), agents.half().float())
    assert torch.equal(half.step, expected[0])
    grad = sat.first_collision(ego.requires_grad_(), agents)
    assert not grad.step.requires_grad


def test_vmap_equals_batch() -> None:
    g = torch.Generator().manual_seed(4)
    ego, agents = random_boxes((3, 20, 5), g), random_boxes((3, 6, 5), g)
    mask = torch.rand(3, 6, 5, generator=g) < 0.7
    batched = OPS.first_collision(ego, agents, None, mask)
    mapped = torch.vmap(lambda e, a, m: OPS.first_collision(e[None], a[None], None, m[None]))(
        ego, agents, mask
    )
    assert torch.equal(mapped[0][:, 0], batched[0]) and torch.equal(mapped[1][:, 0], batched[1])


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"ego_boxes": torch.zeros(3, 4, 4)}, ValueError, r"`ego_boxes` must have shape"),
        ({"ego_boxes": torch.zeros(4, 5)}, ValueError, r"`ego_boxes` must have shape"),
        (
            {"agent_boxes": torch.zeros(2, 7, 5)},
            ValueError,
            r"`agent_boxes` must have shape \(\.\.\., A, T, 5\) = \(\.\.\., A, 4, 5\), "
            r"got \(2, 7, 5\)",
        ),
        ({"ego_boxes": torch.zeros(3, 4, 5, dtype=torch.long)}, TypeError, r"`ego_boxes`.*dtype"),
        ({"agent_boxes": [[0.0] * 5]}, TypeError, r"`agent_boxes` must be a torch.Tensor"),
        ({"ego_mask": torch.ones(3, 5, dtype=torch.bool)}, ValueError, r"`ego_mask`.*\(3, 5\)"),
        ({"ego_mask": torch.ones(3, 4)}, TypeError, r"`ego_mask` must be a bool tensor"),
        ({"agent_mask": torch.ones(3, dtype=torch.bool)}, ValueError, r"`agent_mask`.*\(3,\)"),
        (
            {"agent_mask": torch.ones(1, 2, 2, 4, dtype=torch.bool)},
            ValueError,
            r"`agent_mask` must have shape \(A, T\) or \(A\) with A, T = \(2, 4\), "
            r"got \(1, 2, 2, 4\)",
        ),
        (
            {"ego_boxes": torch.zeros(2, 3, 4, 5), "agent_boxes": torch.zeros(3, 2, 4, 5)},
            ValueError,
            r"leading dimensions of `ego_boxes` \(2,\) and `agent_boxes` \(3,\) do not broadcast",
        ),
    ],
)
def test_bad_inputs_name_the_argument(kwargs: dict, error: type, match: str) -> None:
    args = {"ego_boxes": torch.zeros(3, 4, 5), "agent_boxes": torch.zeros(2, 4, 5), **kwargs}
    ego, agents = args.pop("ego_boxes"), args.pop("agent_boxes")
    with pytest.raises(error, match=match):
        sat.first_collision(ego, agents, **args)


# --------------------------------------------------------------------------- the full mask


def _regular(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """box_overlap on dense copies: the elementwise kernel, not the outer-product one."""
    shape = torch.broadcast_shapes(a.shape, b.shape)
    return sat.box_overlap(a.expand(shape).contiguous(), b.expand(shape).contiguous())


@needs_kernels
@pytest.mark.parametrize("lead", [(), (3,)])
@pytest.mark.parametrize("steps", [1, 5, 70])
def test_broadcast_box_overlap_equals_the_elementwise_kernel(
    lead: tuple[int, ...], steps: int
) -> None:
    """The broadcast box_overlap of trajectory sets equals the elementwise kernel.

    ``box_overlap(ego[..., :, None], agents[..., None])`` takes the outer-product kernel
    (per-box work once, the circle test) and gives the elementwise kernel's masks bit for
    bit, near-touching pairs (agent n touches candidate n) included.
    """
    g = torch.Generator().manual_seed(steps)
    num = 120
    ego = random_boxes((*lead, num, steps), g, 30.0)
    size = random_boxes((*lead, num, steps), g)[..., 2:4]
    agents = touching_copy(ego, g, size)
    a, b = ego.unsqueeze(-3), agents.unsqueeze(-4)
    shape = torch.broadcast_shapes(a.shape, b.shape)
    grid = _cpu._grid(shape[:-1], a.expand(shape).stride()[:-1], b.expand(shape).stride()[:-1])
    assert _cpu._outer_grid(grid) is not None  # the outer-product kernel runs
    fast = sat.box_overlap(a, b)
    diagonal = fast.diagonal(dim1=-3, dim2=-2)
    assert 0.05 < diagonal.float().mean().item() < 0.95  # boundary pairs, both answers
    assert torch.equal(fast, _regular(a, b))
    assert fast.float().mean().item() < 0.5  # far pairs too


@needs_kernels
def test_broadcast_box_overlap_special_values() -> None:
    g = torch.Generator().manual_seed(9)
    ego, agents = random_boxes((64, 3), g), random_boxes((33, 3), g)
    ego[5, 1, 0] = math.nan
    ego[6, 2, 4] = math.inf
    agents[7, 0, 2] = math.inf
    agents[8, 1, 1] = -math.inf
    agents[9, 2, 3] = math.nan
    agents[10] = ego[11]  # identical boxes overlap
    fast = sat.box_overlap(ego[:, None], agents[None])
    assert fast[11, 10].all()
    assert torch.equal(fast, _regular(ego[:, None], agents[None]))
    # a 2-D outer product (one box per row and column) and the transposed broadcast
    assert torch.equal(sat.box_overlap(ego[:, None, 0], agents[None, :, 0]), fast[..., 0])
    assert torch.equal(
        sat.box_overlap(agents[:, None], ego[None]), _regular(agents[:, None], ego[None])
    )


@pytest.mark.slow
def test_compiles_fullgraph() -> None:
    """The op is traced (fake kernel), not its reference: equal answers, no graph break."""
    g = torch.Generator().manual_seed(6)
    ego, agents = random_boxes((2, 40, 6), g, 30.0), random_boxes((2, 9, 6), g, 30.0)
    mask = torch.rand(2, 9, generator=g) < 0.8

    def score(e: torch.Tensor, a: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(sat.first_collision(e, a, agent_mask=m))

    torch._dynamo.reset()
    compiled = torch.compile(score, fullgraph=True)(ego, agents, mask)
    eager = score(ego, agents, mask)
    assert (eager[0] >= 0).any() and (eager[0] < 0).any()
    assert torch.equal(compiled[0], eager[0]) and torch.equal(compiled[1], eager[1])


def test_empty_batch() -> None:
    ego, agents = torch.zeros(0, 4, 6, 5), torch.zeros(0, 3, 6, 5)
    out = sat.first_collision(ego, agents, agent_mask=torch.ones(0, 3, dtype=torch.bool))
    assert out.step.shape == (0, 4) and out.agent.shape == (0, 4)


def test_reference_with_the_box_overlap_op_and_small_blocks() -> None:
    """The CUDA kernel's path (the box_overlap op as the pair test, blocks), here on CPU.

    Blocks of 7 candidates give the one-block answers.
    """
    g = torch.Generator().manual_seed(8)
    ego, agents = random_boxes((2, 30, 5), g, 25.0), random_boxes((2, 6, 5), g, 25.0)
    mask = torch.rand(2, 6, 5, generator=g) < 0.8
    whole = _reference.first_collision(ego, agents, None, mask)
    blocked = _reference.first_collision(
        ego, agents, None, mask, overlap=OPS.box_overlap, block=7 * 6 * 5
    )
    expected = oracle(ego, agents, agent_mask=mask)
    assert 0.1 < (expected[0] >= 0).float().mean().item() < 0.9
    for out in (whole, blocked):
        assert torch.equal(out[0], expected[0]) and torch.equal(out[1], expected[1])
