"""Input diagnostics: the common porting mistakes, found once, named with their fix.

Wrong conventions rarely raise: a scene in VAD's frame (x right, y forward) still gives
a plausible loss, per-step offsets label a lane change as CURRENT, zero-padded lanes
become the CURRENT slot. The checks here look at the *values* of one batch and warn
(:class:`InputWarning`, once per kind of mistake) when

* the expert mostly does not move along the ego heading (``frame``);
* the CURRENT lane's direction disagrees with the ego heading (``lane_direction``);
* LEFT/RIGHT candidates lie ahead or behind rather than beside (``side_lanes``);
* lanes exist but CURRENT is empty for most samples (``no_current``);
* trajectories look like per-step offsets instead of positions (``offsets``);
* the scale looks like centimetres (``centimetres``) or headings like degrees
  (``degrees``);
* rows of exactly zero look like unmasked padding (``lane_padding``, ``agent_padding``);
* agent sizes look swapped (width, length) or log-encoded (``agent_size``);
* agent mode scores look like probabilities but are passed as logits (``agent_scores``).

When: :func:`pgs_supervision.filter_relevant_lanes` (lane checks),
:func:`pgs_supervision.pgs_loss` (trajectory and agent checks) and
:func:`pgs_supervision.ntps_loss` (agent checks) run them on their first call and then
every ``every``-th call (default 0: the first call only). Each run costs one
host-device synchronisation (all statistics come back in one ``tolist``); no other call
synchronises. Never while ``torch.compile`` traces. Switch them off with
``configure(enabled=False)`` or ``PGS_DIAGNOSTICS=0`` in the environment; call
:func:`diagnose` yourself to get the findings as a list.

A correct scene never warns: the thresholds leave room for turns, merges, braking and
mixed traffic (tested on the reference planner's data and on generated scenes).
"""

from __future__ import annotations

import math
import os
import warnings
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "Finding",
    "InputWarning",
    "configure",
    "diagnose",
    "diagnose_lanes",
    "reset",
]


class InputWarning(UserWarning):
    """A batch whose values look like a frame, unit or padding mistake."""


class Finding(NamedTuple):
    """One suspected input mistake.

    Attributes:
        code: short name of the check (e.g. ``"frame"``), the key of warn-once.
        message: what was seen, the likely mistake and its fix.
    """

    code: str
    message: str


class _State:
    """Switches and counters of the automatic checks (module-global, process-local)."""

    def __init__(self) -> None:
        flag = os.environ.get("PGS_DIAGNOSTICS", "1").strip().lower()
        self.enabled = flag not in ("0", "false", "no", "off")
        self.every = 0
        self.calls: dict[str, int] = {}
        self.warned: set[str] = set()


_STATE = _State()


def configure(*, enabled: bool | None = None, every: int | None = None) -> None:
    """Switch the automatic checks on/off or run them every ``every``-th call too.

    Args:
        enabled: False turns the automatic checks off (``diagnose`` still works).
        every: also check every ``every``-th call of each site; 0: the first call only.
    """
    if enabled is not None:
        if not isinstance(enabled, bool):
            raise TypeError(f"`enabled` must be a bool, got {type(enabled).__name__}")
        _STATE.enabled = enabled
    if every is not None:
        if isinstance(every, bool) or not isinstance(every, int) or every < 0:
            raise ValueError(f"`every` must be a non-negative int, got {every!r}")
        _STATE.every = every


def reset() -> None:
    """Forget the call counts and the warnings given (the next call checks and warns)."""
    _STATE.calls.clear()
    _STATE.warned.clear()


def _due(site: str) -> bool:
    """Count a call of ``site``; True when this call is to be checked (no tensor access)."""
    if not _STATE.enabled or torch.compiler.is_compiling():
        return False
    n = _STATE.calls.get(site, 0) + 1
    _STATE.calls[site] = n
    return n == 1 or (_STATE.every > 0 and n % _STATE.every == 0)


def _warn(findings: list[Finding]) -> None:
    for f in findings:
        if f.code not in _STATE.warned:
            _STATE.warned.add(f.code)
            warnings.warn(f"pgs_supervision [{f.code}]: {f.message}", InputWarning, stacklevel=4)


def due() -> bool:
    """Whether this :func:`pgs_supervision.pgs_loss` call is checked (counts the call)."""
    return _due("loss")


def check_once(**scene: object) -> list[Finding]:
    """:func:`diagnose` and warn once per finding code (the automatic check of the loss)."""
    findings = diagnose(**scene)  # type: ignore[arg-type]  # the loss passes the right types
    _warn(findings)
    return findings


# --------------------------------------------------------------------------- statistics


def _max(x: Tensor, dim: int | None = None) -> Tensor:
    """Maximum with 0 as the value of an empty reduction (no error on empty tensors)."""
    if dim is None:
        return torch.cat([x.flatten(), x.new_zeros(1)]).amax()
    return torch.cat([x, x.new_zeros((*x.shape[:-1], 1))], dim=-1).amax(-1)


def _frac(flags: Tensor, eligible: Tensor) -> tuple[Tensor, Tensor]:
    """(fraction of ``eligible`` entries with ``flags``, number eligible), as float tensors."""
    n = eligible.sum().to(torch.float64)
    k = (flags & eligible).sum().to(torch.float64)
    return k / n.clamp(min=1), n


def _ego_pose(ego_start: object, batch: int, like: Tensor) -> tuple[Tensor, Tensor]:
    xy = getattr(ego_start, "xy", None)
    heading = getattr(ego_start, "heading", None)
    e = torch.zeros(batch, 2, dtype=like.dtype, device=like.device) if xy is None else xy
    h = torch.zeros(batch, dtype=like.dtype, device=like.device) if heading is None else heading
    return torch.nan_to_num(e.to(like.dtype)), torch.nan_to_num(h.to(like.dtype))


def _expert_stats(gt: Tensor, mask: Tensor | None, e: Tensor, h: Tensor) -> dict[str, Tensor]:
    """Frame, offsets and scale statistics of the expert trajectory (B, T, 2)."""
    valid = torch.isfinite(gt).all(-1) if mask is None else torch.isfinite(gt).all(-1) & mask
    rel = torch.where(valid[..., None], gt - e[:, None], torch.zeros_like(gt))
    fwd = rel[..., 0] * torch.cos(h)[:, None] + rel[..., 1] * torch.sin(h)[:, None]
    dist = torch.linalg.vector_norm(rel, dim=-1)
    far, far_i = torch.where(valid, dist, torch.zeros_like(dist)).max(-1)
    moving = far > 2.0
    off_heading = fwd.gather(1, far_i[:, None]).squeeze(1) < 0.5 * far  # > 60 degrees
    stats = {}
    stats["frame"], stats["frame_n"] = _frac(off_heading, moving)
    # Positions: the longest later step is about as long as the first; per-step offsets:
    # consecutive offsets differ by a * dt^2, a small fraction of the first offset v * dt.
    # A first step under 2 m is not judged: a slow car that stops within one step looks
    # the same in both forms (from 2 m on, that takes braking harder than 6 m/s^2).
    step = torch.linalg.vector_norm(rel[:, 1:] - rel[:, :-1], dim=-1)  # (B, T-1)
    step_ok = valid[:, 1:] & valid[:, :-1]
    later = _max(torch.where(step_ok, step, torch.zeros_like(step)), -1)
    first = dist[:, 0] if gt.shape[1] > 0 else far
    eligible = valid[:, 0] & (first > 2.0) & (step_ok.sum(-1) >= 2)
    stats["offsets"], stats["offsets_n"] = _frac(later < 0.2 * first, eligible)
    stats["gt_far"] = _max(far)
    return stats


def _agent_stats(agents: object) -> dict[str, Tensor]:
    """Padding, size and heading statistics of an ``AgentForecast``."""
    traj: Tensor = agents.traj  # type: ignore[attr-defined]
    size: Tensor = agents.size  # type: ignore[attr-defined]
    mask: Tensor | None = agents.mask  # type: ignore[attr-defined]
    real = torch.isfinite(size).all(-1)
    if mask is not None:
        real = real & mask
    flat = traj.flatten(2)  # (B, A, K*T*2)
    zero_row = (flat == 0).all(-1) & (size == 0).all(-1)
    length, width = size[..., 0], size[..., 1]
    big = torch.maximum(length, width) > 2.5
    stats = {}
    stats["agent_padding"] = (zero_row & real).sum().to(torch.float64)
    stats["agent_negative"] = ((size < 0).any(-1) & real).sum().to(torch.float64)
    stats["agent_swapped"], stats["agent_swapped_n"] = _frac(width > length, big & real)
    positions = traj if traj.dim() == 4 else traj[:, :, 0]
    steps = torch.linalg.vector_norm(positions[:, :, 1:] - positions[:, :, :-1], dim=-1)
    fast = (_max(torch.nan_to_num(steps, nan=0.0), -1) > 1.5) & real & ~zero_row
    stats["agent_fast"] = fast.sum().to(torch.float64)
    stats["agent_big"] = (big & real).sum().to(torch.float64)
    stats.update(_score_stats(agents, real))
    heading = agents.start_heading  # type: ignore[attr-defined]
    stats["agent_heading"] = (
        _max(torch.nan_to_num(heading.abs(), nan=0.0, posinf=0.0)).to(torch.float64)
        if heading is not None
        else size.new_zeros((), dtype=torch.float64)
    )
    return stats


def _score_stats(agents: object, real: Tensor) -> dict[str, Tensor]:
    """How many real agents' mode scores given as logits look like probabilities."""
    scores: Tensor | None = agents.scores  # type: ignore[attr-defined]
    kind = agents.score_type  # type: ignore[attr-defined]
    if scores is None or kind != "logits" or scores.dim() != 3 or scores.shape[-1] < 2:
        return {}
    s = scores.detach().to(torch.float64)
    eligible = real & torch.isfinite(s).all(-1)
    unit = ((s >= 0) & (s <= 1)).all(-1)
    normalised = unit & ((s.sum(-1) - 1).abs() <= 1e-3)
    stats = {}
    stats["scores_softmax"], stats["scores_n"] = _frac(normalised, eligible)
    stats["scores_unit"] = _frac(unit, eligible)[0]
    # How much of [0, 1] the scores cover: an untrained head's logits cluster (within
    # 0.33-0.76 in the reference planner's first step), sigmoid probabilities spread.
    picked = eligible[..., None].expand_as(s)
    low = torch.where(picked, s, torch.full_like(s, math.inf)).amin() if s.numel() else s.sum()
    high = torch.where(picked, s, torch.full_like(s, -math.inf)).amax() if s.numel() else s.sum()
    stats["scores_span"] = torch.nan_to_num(high - low, nan=0.0, posinf=0.0, neginf=0.0)
    return stats


def _host(stats: dict[str, Tensor]) -> dict[str, float]:
    """All statistics to Python floats in one transfer (the diagnostics' one sync)."""
    if not stats:
        return {}
    names = list(stats)
    values = torch.stack([stats[k].detach().to(torch.float64).reshape(()) for k in names])
    return dict(zip(names, values.cpu().tolist(), strict=True))


_TWO_PI = 2 * math.pi + 1e-3


def _trajectory_findings(v: dict[str, float]) -> list[Finding]:
    out = []
    if v.get("frame_n", 0) >= 1 and v["frame"] > 0.5:
        out.append(Finding("frame", (
            f"the expert moves more than 60 degrees off the ego heading in {v['frame']:.0%} of "
            "the moving samples: the frame is likely not the library's (x forward, y left); "
            "VAD/SparseDrive's LiDAR frame (x right, y forward) converts with "
            "adapters.lidar_to_library, or pass ego_start.heading"
        )))  # fmt: skip
    if v.get("offsets_n", 0) >= 1 and v["offsets"] > 0.5:
        out.append(Finding("offsets", (
            f"the expert trajectory looks like per-step offsets in {v['offsets']:.0%} of the "
            "samples (steps after the first barely change): pass positions, e.g. "
            "offsets.cumsum(dim=-2)"
        )))  # fmt: skip
    if v.get("gt_far", 0) > 400:
        out.append(Finding("centimetres", (
            f"the expert trajectory reaches {v['gt_far']:.0f} units from the ego: the unit "
            "looks like centimetres; the library works in metres (divide by 100)"
        )))  # fmt: skip
    return out


def _agent_findings(v: dict[str, float]) -> list[Finding]:
    out = []
    if v.get("agent_padding", 0) > 0:
        out.append(Finding("agent_padding", (
            f"{v['agent_padding']:.0f} agents have all-zero trajectories and sizes but count as "
            "real: this looks like unmasked padding; pass agent_mask (True = real agent)"
        )))  # fmt: skip
    # Logits of a trained head are rarely all in [0, 1]; probabilities always are. Summing
    # to 1 over the modes is a softmax's output; all in [0, 1] over many agents while
    # spanning most of it, sigmoids' (an untrained head's logits cluster in a narrow band,
    # which may lie in [0, 1]: not a finding).
    n = v.get("scores_n", 0)
    sigmoid_like = n >= 4 and v["scores_unit"] == 1.0 and v.get("scores_span", 1.0) >= 0.75
    if n >= 1 and (v["scores_softmax"] > 0.5 or sigmoid_like):
        what = "sum to 1 over the K modes" if v["scores_softmax"] > 0.5 else "lie in [0, 1]"
        out.append(Finding("agent_scores", (
            f"the agents' mode scores {what} (as probabilities do) but agent_score_type is "
            "'logits': the modes would be weighted by softmax(p), nearly uniformly; pass "
            "agent_score_type='probabilities' (an adapter's PGSInputs says so itself: pass "
            "it, or its .agents, whole)"
        )))  # fmt: skip
    log_like = v.get("agent_negative", 0) > 0 or (
        v.get("agent_fast", 0) >= 4 and v.get("agent_big", 0) == 0
    )
    if log_like:
        out.append(Finding("agent_size", (
            "agent sizes look log-encoded (negative sizes, or no vehicle longer than 2.5 m "
            "among fast-moving agents): decode them with .exp() (VAD/SparseDrive boxes "
            "store log sizes)"
        )))  # fmt: skip
    elif v.get("agent_swapped_n", 0) >= 2 and v["agent_swapped"] > 0.5:
        out.append(Finding("agent_size", (
            f"{v['agent_swapped']:.0%} of the vehicles are wider than long: agent_size looks "
            "like (width, length); the library expects (length, width)"
        )))  # fmt: skip
    return out


def _heading_finding(largest: float, name: str) -> list[Finding]:
    if largest <= _TWO_PI:
        return []
    return [Finding("degrees", (
        f"`{name}` reaches {largest:.1f}, beyond 2 pi: headings look like degrees; the "
        "library takes radians (torch.deg2rad)"
    ))]  # fmt: skip


@torch.no_grad()
def diagnose(
    *,
    lanes: object = None,
    gt_traj: Tensor | None = None,
    gt_mask: Tensor | None = None,
    agents: object = None,
    ego_start: object = None,
) -> list[Finding]:
    """Check one batch for frame, unit and padding mistakes; one host sync, no warning.

    Args:
        lanes: :class:`pgs_supervision.RelevantLanes` (its slot geometry is checked).
        gt_traj: (B, T, 2) expert trajectory, library frame.
        gt_mask: (B, T) bool valid expert steps.
        agents: :class:`pgs_supervision.AgentForecast`.
        ego_start: :class:`pgs_supervision.EgoStart` (default origin, heading 0).

    Returns:
        The findings, empty for a correct scene.

    Shape:
        - gt_traj: (B, T, 2); gt_mask: (B, T)
    """
    stats: dict[str, Tensor] = {}
    heading = getattr(ego_start, "heading", None)
    if heading is not None:
        stats["ego_heading"] = _max(torch.nan_to_num(heading.abs(), nan=0.0, posinf=0.0))
    if gt_traj is not None and gt_traj.dim() == 3 and gt_traj.shape[0] * gt_traj.shape[1] > 0:
        e, h = _ego_pose(ego_start, gt_traj.shape[0], gt_traj.float())
        stats.update(_expert_stats(gt_traj.float(), gt_mask, e, h))
    if lanes is not None and getattr(lanes, "points", None) is not None:
        batch = lanes.points.shape[0]  # type: ignore[attr-defined]
        e, h = _ego_pose(ego_start, batch, lanes.points.float())  # type: ignore[attr-defined]
        stats.update(_slot_stats(lanes, e, h))
    if agents is not None and agents.size.shape[1] > 0:  # type: ignore[attr-defined]
        stats.update(_agent_stats(agents))
    v = _host(stats)
    findings = _trajectory_findings(v) + _slot_findings(v) + _agent_findings(v)
    findings += _heading_finding(v.get("ego_heading", 0.0), "ego_start.heading")
    findings += _heading_finding(v.get("agent_heading", 0.0), "agent_start_heading")
    return _dedupe(findings)


def _dedupe(findings: list[Finding]) -> list[Finding]:
    seen: set[str] = set()
    out = []
    for f in findings:
        if f.code not in seen:
            seen.add(f.code)
            out.append(f)
    return out


# --------------------------------------------------------------------------- lanes


def _slot_stats(lanes: object, e: Tensor, h: Tensor) -> dict[str, Tensor]:
    """Direction of the CURRENT slot and position of the side slots relative to the ego."""
    pts: Tensor = lanes.points.float()  # type: ignore[attr-defined]  # (B, 3, P, 2)
    pmask: Tensor = lanes.point_mask  # type: ignore[attr-defined]
    valid: Tensor = lanes.valid & pmask.any(-1)  # type: ignore[attr-defined]
    cos_h, sin_h = torch.cos(h)[:, None], torch.sin(h)[:, None]
    rel = pts - e[:, None, None]
    fwd = rel[..., 0] * cos_h[..., None] + rel[..., 1] * sin_h[..., None]  # (B, 3, P)
    lat = -rel[..., 0] * sin_h[..., None] + rel[..., 1] * cos_h[..., None]
    dist = torch.where(pmask, torch.hypot(fwd, lat), torch.full_like(fwd, math.inf))
    stats = {}
    if pts.shape[2] > 0:
        near = dist.argmin(-1, keepdim=True)
        f_near, l_near = fwd.gather(-1, near).squeeze(-1), lat.gather(-1, near).squeeze(-1)
        beside = f_near.abs() > 2 * l_near.abs()  # (B, 3)
        side_flags, side_ok = beside[:, 1:], valid[:, 1:]
        stats["side"], stats["side_n"] = _frac(side_flags, side_ok)
        # Local lane direction: from the nearest point to the next valid one (or from
        # the previous one), so curved lanes (roundabouts) are judged where the ego is.
        num_points = pts.shape[2]
        idx = torch.arange(num_points, device=pts.device)
        nxt = torch.where(pmask & (idx > near), idx, num_points).amin(-1, keepdim=True)
        prv = torch.where(pmask & (idx < near), idx, -1).amax(-1, keepdim=True)
        has_next = nxt < num_points
        head = torch.where(has_next, nxt, near).clamp(max=num_points - 1)
        tail = torch.where(has_next, near, prv).clamp(min=0)
        df = (fwd.gather(-1, head) - fwd.gather(-1, tail)).squeeze(-1)
        dl = (lat.gather(-1, head) - lat.gather(-1, tail)).squeeze(-1)
        seg = torch.hypot(df, dl)
        off = df < 0.5 * seg  # > 60 degrees from the heading
        ok = valid[:, 0] & (seg[:, 0] > 1e-3) & (has_next | (prv >= 0)).squeeze(-1)[:, 0]
        stats["lane_dir"], stats["lane_dir_n"] = _frac(off[:, 0], ok)
    return stats


def _slot_findings(v: dict[str, float]) -> list[Finding]:
    out = []
    if v.get("lane_dir_n", 0) >= 1 and v["lane_dir"] > 0.5:
        out.append(Finding("lane_direction", (
            f"the CURRENT lane runs more than 60 degrees off the ego heading in "
            f"{v['lane_dir']:.0%} of the samples: the lanes and the ego heading are in "
            "different frames (VAD's LiDAR frame: adapters.lidar_to_library) or polylines "
            "are reversed"
        )))  # fmt: skip
    if v.get("side_n", 0) >= 1 and v["side"] > 0.5:
        out.append(Finding("side_lanes", (
            f"{v['side']:.0%} of the LEFT/RIGHT lanes lie ahead of or behind the ego rather "
            "than beside it: x/y are likely swapped or the frame is rotated (library frame: "
            "x forward, y left)"
        )))  # fmt: skip
    return out


def _lane_stats(
    centerlines: Tensor, valid: Tensor, ego: Tensor, width: Tensor, current: Tensor
) -> dict[str, Tensor]:
    """Padding, emptiness and scale of the raw centerlines (B, L, P, 2)."""
    pts = torch.where(valid[..., None], centerlines, torch.zeros_like(centerlines))
    zero_lane = valid.sum(-1) >= 2
    zero_lane = zero_lane & ((pts == 0).all(-1) | ~valid).all(-1)
    has_lane = valid.any(-1).any(-1)
    rel = torch.linalg.vector_norm(pts - ego[:, None, None], dim=-1)
    extent = _max(torch.where(valid, rel, torch.zeros_like(rel)).flatten(1), -1)
    stats = {}
    stats["lane_padding"] = zero_lane.sum().to(torch.float64)
    stats["no_current"], stats["no_current_n"] = _frac(~current, has_lane)
    stats["lane_far"] = _max(torch.where(has_lane, extent, torch.zeros_like(extent)))
    stats["lane_width"] = _max(width)
    return stats


def _lane_findings(v: dict[str, float]) -> list[Finding]:
    out = []
    if v.get("lane_padding", 0) > 0:
        out.append(Finding("lane_padding", (
            f"{v['lane_padding']:.0f} lanes are all exactly zero but count as valid: this "
            "looks like unmasked padding (a zero lane through the ego becomes CURRENT); "
            "pass lane_mask (True = real lane)"
        )))  # fmt: skip
    if v.get("lane_far", 0) > 1000:
        out.append(Finding("centimetres", (
            f"centerline points reach {v['lane_far']:.0f} units from the ego: the unit looks "
            "like centimetres; the library works in metres (divide by 100)"
        )))  # fmt: skip
    if v.get("no_current_n", 0) >= 1 and v["no_current"] > 0.5:
        out.append(Finding("no_current", (
            f"lanes exist but the CURRENT slot is empty in {v['no_current']:.0%} of the "
            "samples: check that the lanes and ego_xy share one frame and unit (metres) and "
            f"that lane_width ({v['lane_width']:.2f} m) fits the map"
        )))  # fmt: skip
    return out


@torch.no_grad()
def diagnose_lanes(
    centerlines: Tensor,
    valid: Tensor,
    ego_xy: Tensor,
    ego_heading: Tensor,
    width: Tensor,
    current: Tensor,
) -> list[Finding]:
    """Checks of the lane filter's raw inputs; one host sync, no warning.

    Args:
        centerlines: (B, L, P, 2) centerlines.
        valid: (B, L, P) bool, points that count (mask and finite).
        ego_xy: (B, 2) ego position.
        ego_heading: (B,) ego heading, radians.
        width: (B,) lane width, metres.
        current: (B,) bool, whether the CURRENT slot was filled.

    Returns:
        The findings, empty for a correct scene.

    Shape:
        - centerlines: (B, L, P, 2); valid: (B, L, P); ego_xy: (B, 2)
        - ego_heading, width, current: (B,)
    """
    stats = _lane_stats(centerlines.float(), valid, ego_xy.float(), width, current)
    stats["ego_heading"] = _max(ego_heading.abs())
    v = _host(stats)
    return _lane_findings(v) + _heading_finding(v["ego_heading"], "ego_heading")


def ntps_due() -> bool:
    """Whether this :func:`pgs_supervision.ntps_loss` call is checked (counts the call)."""
    return _due("ntps")


def lanes_due() -> bool:
    """Whether this lane-filter call is checked (counts the call)."""
    return _due("lanes")


def check_lanes(*args: Tensor) -> None:
    """:func:`diagnose_lanes` and warn once per finding code (the filter's automatic check)."""
    _warn(diagnose_lanes(*args))
