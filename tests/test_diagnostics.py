"""Input diagnostics: each porting mistake is named once; correct scenes never warn."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from pgs_supervision import (
    AgentForecast,
    EgoStart,
    PGSLoss,
    filter_relevant_lanes,
    ntps_loss,
    pgs_loss,
)
from pgs_supervision import diagnostics as diag
from pgs_supervision.adapters import library_to_lidar

T = 6
DT = 0.5


@pytest.fixture(autouse=True)
def fresh_diagnostics() -> Iterator[None]:
    diag.reset()
    diag.configure(enabled=True, every=0)
    yield
    diag.reset()
    diag.configure(enabled=True, every=0)


def scene(b: int = 4, lateral: float = 3.5, speed: float = 10.0) -> dict[str, torch.Tensor]:
    """Three straight lanes (+ padding), the expert changing to the left lane, 3 cars."""
    xs = torch.linspace(-10.0, 60.0, 20)
    lanes = [torch.stack((xs, torch.full_like(xs, y)), -1) for y in (0.0, 3.5, -3.5)]
    cl = torch.zeros(b, 5, 20, 2)
    cl[:, :3] = torch.stack(lanes)
    lane_mask = torch.zeros(b, 5, dtype=torch.bool)
    lane_mask[:, :3] = True
    t = torch.arange(1, T + 1) * DT
    x = speed * t
    y = lateral * (1 - torch.cos(math.pi * t / t[-1])) / 2
    gt = torch.stack((x, y), -1).expand(b, T, 2).clone()
    agent_traj = torch.zeros(b, 4, T, 2)
    agent_size = torch.zeros(b, 4, 2)
    for a, (x0, y0, v) in enumerate([(15.0, 0.0, 8.0), (-5.0, 3.5, 12.0), (20.0, -3.5, 9.0)]):
        agent_traj[:, a, :, 0] = x0 + v * t
        agent_traj[:, a, :, 1] = y0
        agent_size[:, a] = torch.tensor([4.6, 1.9]) if a != 2 else torch.tensor([11.0, 2.5])
    agent_mask = torch.tensor([True, True, True, False]).expand(b, 4).clone()
    return {
        "centerlines": cl,
        "lane_mask": lane_mask,
        "gt": gt,
        "agent_traj": agent_traj,
        "agent_size": agent_size,
        "agent_mask": agent_mask,
    }


def codes(
    s: dict[str, torch.Tensor],
    *,
    lane_mask: bool = True,
    agent_mask: bool = True,
    ego_heading: torch.Tensor | None = None,
) -> set[str]:
    """Finding codes of both check sites (lane filter and loss) on a scene."""
    b = s["centerlines"].shape[0]
    heading = torch.zeros(b) if ego_heading is None else ego_heading
    mask = s["lane_mask"] if lane_mask else None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lanes = filter_relevant_lanes(s["centerlines"], ego_heading=heading, lane_mask=mask)
        agents = AgentForecast(
            s["agent_traj"], s["agent_size"], mask=s["agent_mask"] if agent_mask else None
        )
        pgs_loss(
            torch.zeros(b, 3), s["gt"], lanes, s["gt"], agent_traj=agents,
            ego_start=EgoStart(heading=heading),
        )  # fmt: skip
    found = {str(w.message).split("[")[1].split("]")[0] for w in caught
             if issubclass(w.category, diag.InputWarning)}  # fmt: skip
    return found


def test_correct_scene_is_silent() -> None:
    assert codes(scene()) == set()


@pytest.mark.parametrize(
    ("mistake", "code"),
    [
        ("vad_frame", "frame"),
        ("vad_frame", "lane_direction"),
        ("vad_frame", "side_lanes"),
        ("offsets", "offsets"),
        ("unmasked_lanes", "lane_padding"),
        ("unmasked_agents", "agent_padding"),
        ("centimetres", "centimetres"),
        ("centimetres", "no_current"),
        ("degrees", "degrees"),
        ("swapped_sizes", "agent_size"),
        ("log_sizes", "agent_size"),
    ],
)
def test_each_mistake_is_named(mistake: str, code: str) -> None:
    s = scene()
    kwargs: dict = {}
    if mistake == "vad_frame":  # VAD's LiDAR frame (x right, y forward) fed as is
        for k in ("centerlines", "gt", "agent_traj"):
            s[k] = library_to_lidar(s[k])
    elif mistake == "offsets":
        s["gt"] = torch.diff(s["gt"], dim=1, prepend=torch.zeros(4, 1, 2))
    elif mistake == "unmasked_lanes":
        kwargs["lane_mask"] = False
    elif mistake == "unmasked_agents":
        kwargs["agent_mask"] = False
    elif mistake == "centimetres":
        for k in ("centerlines", "gt", "agent_traj", "agent_size"):
            s[k] = s[k] * 100
    elif mistake == "degrees":  # a world-frame heading of 90 degrees given as 90
        kwargs["ego_heading"] = torch.full((4,), 90.0)
    elif mistake == "swapped_sizes":
        s["agent_size"] = s["agent_size"].flip(-1)
    elif mistake == "log_sizes":
        s["agent_size"] = s["agent_size"].clamp(min=1e-3).log()
        s["agent_size"][:, 0] = torch.tensor([-0.4, -0.5])  # and a pedestrian: ln < 0
    assert code in codes(s, **kwargs)


def test_warns_once_per_code_and_checks_first_or_every_nth_call(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    syncs = []
    real_host = diag._host
    monkeypatch.setattr(diag, "_host", lambda stats: syncs.append(1) or real_host(stats))
    s = scene()
    s["gt"] = torch.diff(s["gt"], dim=1, prepend=torch.zeros(4, 1, 2))  # offsets
    loss = PGSLoss(w_ntps=0.0)
    lanes = filter_relevant_lanes(s["centerlines"], lane_mask=s["lane_mask"])
    syncs.clear()
    with pytest.warns(diag.InputWarning, match=r"\[offsets\].*cumsum"):
        loss(torch.zeros(4, 3), s["gt"], lanes, s["gt"])
    assert len(syncs) == 1  # one host sync for all statistics of the call
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(5):  # not checked again (every=0), and warned once anyway
            loss(torch.zeros(4, 3), s["gt"], lanes, s["gt"])
    assert len(syncs) == 1
    diag.reset()
    diag.configure(every=3)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        for _ in range(7):
            loss(torch.zeros(4, 3), s["gt"], lanes, s["gt"])
    assert len(syncs) == 1 + 3  # calls 1, 3 and 6
    diag.reset()
    diag.configure(enabled=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loss(torch.zeros(4, 3), s["gt"], lanes, s["gt"])
    assert len(syncs) == 4


def _modal_agents(s: dict[str, torch.Tensor], scores: torch.Tensor, kind: str) -> AgentForecast:
    """The scene's agents with K = 3 modes (the same path three times) and these scores."""
    traj = s["agent_traj"][:, :, None].expand(-1, -1, 3, -1, -1)
    return AgentForecast(traj, s["agent_size"], s["agent_mask"], scores, kind)


def _score_codes(agents: AgentForecast) -> set[str]:
    s = scene()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ntps_loss(s["gt"], agents)
    return {str(w.message).split("[")[1].split("]")[0] for w in caught
            if issubclass(w.category, diag.InputWarning)}  # fmt: skip


@pytest.mark.parametrize("form", ["softmax", "sigmoid"])
def test_probabilities_passed_as_logits_warn_once(form: str) -> None:
    """An adapter's scores unpacked into ntps_loss by hand, without their score type."""
    s = scene()
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(4, 4, 3, generator=g) * 2
    probs = logits.softmax(-1) if form == "softmax" else logits.sigmoid()
    assert "agent_scores" in _score_codes(_modal_agents(s, probs, "logits"))
    diag.reset()
    assert "agent_scores" not in _score_codes(_modal_agents(s, probs, "probabilities"))
    diag.reset()
    assert "agent_scores" not in _score_codes(_modal_agents(s, logits, "logits"))
    diag.reset()  # PGSLoss too, once
    lanes = filter_relevant_lanes(s["centerlines"], lane_mask=s["lane_mask"])
    with pytest.warns(diag.InputWarning, match=r"\[agent_scores\].*'probabilities'"):
        PGSLoss()(torch.zeros(4, 3), s["gt"], lanes, s["gt"], agent_traj=_modal_agents(
            s, probs, "logits"))  # fmt: skip


def test_an_untrained_heads_clustered_logits_in_unit_interval_do_not_warn() -> None:
    """An untrained mode head's logits, clustered inside [0, 1], are not a finding.

    The reference planner's first step: all within 0.33-0.76, nearly the same per mode for
    every agent.
    """
    s = scene()
    g = torch.Generator().manual_seed(1)
    logits = torch.tensor([0.40, 0.55, 0.68]) + 0.07 * torch.randn(4, 4, 3, generator=g)
    assert bool(((logits >= 0) & (logits <= 1)).all())
    diag.reset()
    assert "agent_scores" not in _score_codes(_modal_agents(s, logits, "logits"))
    diag.reset()  # sigmoid probabilities of a trained head spread over [0, 1]: a finding
    spread = torch.rand(4, 4, 3, generator=g) * 0.1 + torch.tensor([0.02, 0.45, 0.88])
    assert "agent_scores" in _score_codes(_modal_agents(s, spread, "logits"))


def test_the_score_check_reads_nothing_when_diagnostics_are_off(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    s = scene()
    probs = torch.full((4, 4, 3), 1 / 3)
    diag.configure(enabled=False)
    monkeypatch.setattr(diag, "_host", lambda stats: pytest.fail("a host sync"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ntps_loss(s["gt"], _modal_agents(s, probs, "logits"))


def test_diagnose_returns_findings_without_warning() -> None:
    s = scene()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        found = diag.diagnose(gt_traj=library_to_lidar(s["gt"]))
    assert [f.code for f in found] == ["frame"]
    assert "lidar_to_library" in found[0].message
    with pytest.raises(ValueError, match="`every`"):
        diag.configure(every=-1)


def test_environment_switch(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PGS_DIAGNOSTICS", "0")
    assert not diag._State().enabled
    monkeypatch.setenv("PGS_DIAGNOSTICS", "1")
    assert diag._State().enabled


def test_no_check_under_compile() -> None:
    s = scene()
    lanes = filter_relevant_lanes(s["centerlines"], lane_mask=s["lane_mask"])
    diag.reset()
    fn = torch.compile(lambda g: pgs_loss(torch.zeros(4, 3), g, lanes, g, w_ntps=0).total,
                       fullgraph=True)  # fmt: skip
    torch.testing.assert_close(fn(s["gt"]), pgs_loss(torch.zeros(4, 3), s["gt"], lanes,
                                                      s["gt"], w_ntps=0).total)  # fmt: skip


@given(
    theta=st.floats(-math.pi, math.pi),
    shift=st.tuples(st.floats(-500, 500), st.floats(-500, 500)),
    width=st.floats(3.0, 3.75),
    offset=st.floats(-0.8, 0.8),
    speed=st.floats(0.0, 35.0),
    accel=st.floats(-6.0, 3.0),
    lateral=st.sampled_from([0.0, 3.5, -3.5]),
    dt=st.sampled_from([0.1, 0.5]),
    steps=st.integers(3, 12),
    radius=st.sampled_from([math.inf, 200.0, -150.0]),
    seed=st.integers(0, 2**16),
)
def test_hypothesis_correct_scenes_never_warn(
    theta: float, shift: tuple[float, float], width: float, offset: float, speed: float,
    accel: float, lateral: float, dt: float, steps: int, radius: float, seed: int,
) -> None:  # fmt: skip
    """Roads (straight or curved), lane changes, braking, mixed traffic, any pose."""
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(-10.0, 60.0, 25, dtype=torch.float64)
    # Lane centres at -W, 0, W around the ego's lane, bent with curvature 1/radius.
    kappa = 0.0 if math.isinf(radius) else 1.0 / radius
    lines = []
    for k in (-1, 0, 1):
        y0 = k * width - offset  # the ego is `offset` off its lane centre
        lines.append(torch.stack((s, y0 + 0.5 * kappa * s * s), -1))
    cl = torch.stack(lines)[None]
    tt = torch.arange(1, steps + 1, dtype=torch.float64) * dt
    v_end = max(speed + accel * tt[-1].item(), 0.0)
    stop = tt[-1] if v_end > 0 or accel >= 0 else torch.tensor(speed / -accel)
    tc = torch.minimum(tt, stop)
    x = speed * tc + 0.5 * accel * tc * tc
    move = lateral * (1 - torch.cos(math.pi * tt / tt[-1])) / 2 if x[-1] > 12 else 0 * tt
    gt = torch.stack((x, 0.5 * kappa * x * x + move), -1)[None]
    na = 6
    kind = torch.randint(0, 3, (na,), generator=g)  # car, truck, pedestrian
    sizes = torch.tensor([[4.6, 1.9], [11.0, 2.5], [0.6, 0.6]], dtype=torch.float64)[kind]
    lane = torch.randint(-1, 2, (na,), generator=g).double() * width - offset
    x0 = torch.rand(na, generator=g, dtype=torch.float64) * 60 - 15
    v = torch.where(kind == 2, 1.2, torch.rand(na, generator=g, dtype=torch.float64) * 30)
    ax = x0[:, None] + v[:, None] * tt
    agents = torch.stack((ax, lane[:, None] + 0.5 * kappa * ax * ax), -1)[None]
    # The whole scene in a world frame: rotated by theta, shifted.
    c, sn = math.cos(theta), math.sin(theta)
    rot = torch.tensor([[c, -sn], [sn, c]], dtype=torch.float64)
    origin = torch.tensor(shift, dtype=torch.float64)

    def world(p: torch.Tensor) -> torch.Tensor:
        return (p @ rot.T + origin).float()

    ego_xy, ego_h = origin.float()[None], torch.tensor([theta], dtype=torch.float32)
    agent_h = torch.full((1, na), theta)
    with warnings.catch_warnings():
        warnings.simplefilter("error", diag.InputWarning)
        diag.reset()
        lanes = filter_relevant_lanes(world(cl), ego_xy, ego_h)
        pgs_loss(
            torch.zeros(1, 3), world(gt), lanes, world(gt),
            agent_traj=AgentForecast(world(agents), sizes[None].float(),
                                     start_heading=agent_h),
            ego_start=EgoStart(ego_xy, ego_h),
        )  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("name", ["highway", "merge", "roundabout", "intersection"])
def test_reference_planner_data_never_warns(name: str) -> None:
    pytest.importorskip("highway_env")
    from examples.vad_like.worlds.highway.data import generate_episode

    ep = {k: torch.as_tensor(v) for k, v in generate_episode(name, 0).items()}
    states = ep["agent_states"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", diag.InputWarning)
        lanes = filter_relevant_lanes(
            ep["centerlines"], lane_mask=ep["lane_mask"], point_mask=ep["point_mask"]
        )
        agents = AgentForecast(
            ep["agent_future"], states[..., 3:5], mask=ep["agent_mask"],
            start_xy=states[..., :2], start_heading=states[..., 2],
        )  # fmt: skip
        found = diag.diagnose(
            lanes=lanes, gt_traj=ep["ego_future"], gt_mask=ep["ego_future_mask"], agents=agents
        )
    assert found == []


def test_regression_slow_car_stopping_in_one_step_is_not_offsets() -> None:
    """Shrunk hypothesis example: 2 m/s braking at 3 m/s^2, 0.5 s steps (positions)."""
    t = torch.arange(1, 4) * 0.5
    tc = torch.minimum(t, torch.tensor(2.0 / 3.0))
    gt = torch.stack((2.0 * tc - 1.5 * tc * tc, torch.zeros(3)), -1)[None]
    assert diag.diagnose(gt_traj=gt) == []
    # The same first step at highway speed, then constant: per-step offsets.
    offsets = torch.tensor([[[5.0, 0.0], [5.05, 0.0], [5.1, 0.0]]])
    assert [f.code for f in diag.diagnose(gt_traj=offsets)] == ["offsets"]
