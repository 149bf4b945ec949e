"""The PGS losses: MTPS, STPS, NTPS and their weighted sum, as functions and Modules.

Each loss is a function (``mtps_loss``) and an ``nn.Module`` (``MTPSLoss``) that only
holds hyper-parameters and delegates to it. Every loss

* accepts ``reduction`` in ``"none" | "mean" | "sum"``;
* computes half-precision inputs in float32 and returns float32 (float64 stays float64);
* returns exactly ``0.0`` with a gradient path when there is nothing to supervise (no
  valid sample, step or overlap), never NaN;
* is free of host-device synchronisation and traces under
  ``torch.compile(fullgraph=True)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ._validation import (
    Dims,
    check_floating,
    check_reduction,
    check_same_device,
    compute_dtype,
    reduce_loss,
)
from .sat import _trajectory_overlap
from .targets import (
    IGNORE_INDEX,
    NUM_SLOTS,
    LaneSlot,
    RelevantLanes,
    label_target_lane,
    stps_targets,
)

__all__ = [
    "BENCH2DRIVE_EGO_SIZE",
    "MTPSLoss",
    "NTPSLoss",
    "PGSLoss",
    "PGSLossOutput",
    "STPSLoss",
    "mtps_loss",
    "ntps_loss",
    "pgs_loss",
    "stps_loss",
]

BENCH2DRIVE_EGO_SIZE = (4.892, 1.837)
"""(length, width) in metres of the Bench2Drive ego (a Lincoln MKZ), the paper's benchmark."""


def _check_class_weights(class_weights: Tensor | None, num_classes: int) -> None:
    if class_weights is None:
        return
    Dims().check("class_weights", class_weights, f"{num_classes}")
    check_floating("class_weights", class_weights)


# --------------------------------------------------------------------------- MTPS


def mtps_loss(
    logits: Tensor,
    target: Tensor,
    valid: Tensor | None = None,
    *,
    class_weights: Tensor | None = None,
    ignore_index: int = IGNORE_INDEX,
    reduction: str = "mean",
) -> Tensor:
    """Target-lane classification loss of MTPS: weighted cross-entropy over lane slots.

    Logits of empty slots (``valid`` False) are removed from the softmax, so an empty
    slot gets probability exactly 0 and no gradient. With all slots valid this equals
    ``torch.nn.functional.cross_entropy(logits, target, weight=class_weights,
    ignore_index=ignore_index, reduction=reduction)``.

    A sample is supervised when its target is a class index (not ``ignore_index``) whose
    slot is valid; other samples (including a target pointing at an empty slot, which
    :func:`~pgs_supervision.label_target_lane` never produces) contribute 0 and do not
    count in the mean.

    Args:
        logits: (B, C) slot scores before softmax, C = 3 for (CURRENT, LEFT, RIGHT).
        target: (B,) long labels in ``[0, C)`` or ``ignore_index``.
        valid: (B, C) bool, True for slots that hold a lane (``RelevantLanes.valid``);
            ``None``: all valid.
        class_weights: (C,) per-class weights, e.g. from
            :func:`~pgs_supervision.inverse_frequency_weights`. ``None``: all 1.
        ignore_index: label of unsupervised samples.
        reduction: ``"none"`` gives (B,) weighted per-sample losses (0 where not
            supervised); ``"mean"`` the weighted mean ``sum_i w_{y_i} l_i / sum_i
            w_{y_i}`` over supervised samples; ``"sum"`` the sum.

    Returns:
        The loss, float32 (float64 for float64 logits).

    Shape:
        - logits: (B, C); target: (B,); valid: (B, C); class_weights: (C,)
        - output: (B,) for ``"none"``, else ()
    """
    check_reduction(reduction)
    dims = Dims()
    dims.check("logits", logits, "B C", kind="float")
    dims.check("target", target, "B", kind="index")
    dims.optional("valid", valid, "B C", kind="bool")
    _check_class_weights(class_weights, logits.shape[1])
    check_same_device("logits", logits, target=target, valid=valid, class_weights=class_weights)
    dtype = compute_dtype(logits)
    x = logits.to(dtype)
    num_classes = x.shape[1]
    in_range = (target >= 0) & (target < num_classes) & (target != ignore_index)
    tgt = target.clamp(0, max(num_classes - 1, 0)).long()
    if valid is None:
        slot_ok = torch.ones_like(x, dtype=torch.bool)
    else:
        # A row without any valid slot is fully unmasked: it is never supervised (its
        # target slot is invalid) and keeps log_softmax finite.
        slot_ok = valid | ~valid.any(dim=-1, keepdim=True)
    masked = torch.where(slot_ok, x, torch.full_like(x, float("-inf")))
    if num_classes == 0:
        return reduce_loss(x.sum(-1), x.sum(-1), reduction)
    logp = torch.log_softmax(masked, dim=-1).gather(1, tgt[:, None]).squeeze(1)
    target_ok = slot_ok.gather(1, tgt[:, None]).squeeze(1)
    if valid is not None:
        target_ok = target_ok & valid.any(dim=-1)
    active = in_range & target_ok
    weight = active.to(dtype)
    if class_weights is not None:
        weight = weight * class_weights.to(dtype)[tgt]
    per_sample = torch.where(active, -logp, torch.zeros_like(logp)) * weight
    return reduce_loss(per_sample, weight, reduction)


class MTPSLoss(nn.Module):
    """Module form of :func:`mtps_loss` (weighted cross-entropy over lane slots).

    Args:
        class_weights: (3,) class weights, registered as a buffer (moves with
            ``.to(device)``, saved in ``state_dict``); the paper used
            ``[1.074, 32.480, 26.505]``, i.e. 1/frequency on its training set
            (:class:`~pgs_supervision.LaneClassCounter` computes them for yours).
            ``None``: unweighted.
        ignore_index: label of unsupervised samples.
        reduction: ``"none" | "mean" | "sum"``.

    Shape:
        - logits: (B, 3); target: (B,); valid: (B, 3)
        - output: (B,) for ``"none"``, else ()
    """

    class_weights: Tensor | None

    def __init__(
        self,
        class_weights: Tensor | None = None,
        ignore_index: int = IGNORE_INDEX,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        self.reduction = check_reduction(reduction)
        self.ignore_index = int(ignore_index)
        if class_weights is not None:
            if not isinstance(class_weights, Tensor):
                class_weights = torch.as_tensor(class_weights, dtype=torch.float32)
            _check_class_weights(class_weights, NUM_SLOTS)
            if not bool(torch.isfinite(class_weights).all()) or bool((class_weights < 0).any()):
                raise ValueError(
                    f"`class_weights` must be finite and non-negative, got {class_weights.tolist()}"
                )
            class_weights = class_weights.detach().clone()
        self.register_buffer("class_weights", class_weights)

    def forward(self, logits: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
        """See :func:`mtps_loss`."""
        return mtps_loss(
            logits,
            target,
            valid,
            class_weights=self.class_weights,
            ignore_index=self.ignore_index,
            reduction=self.reduction,
        )

    def extra_repr(self) -> str:
        """Hyper-parameters shown in ``repr``."""
        w = (
            None
            if self.class_weights is None
            else [round(v, 3) for v in self.class_weights.tolist()]
        )
        return f"class_weights={w}, ignore_index={self.ignore_index}, reduction={self.reduction!r}"


# --------------------------------------------------------------------------- STPS


def stps_loss(
    pred: Tensor,
    target: Tensor,
    mask: Tensor | None = None,
    *,
    reduction: str = "mean",
) -> Tensor:
    """Trajectory regression loss of STPS: per-step L1 norm, masked mean (paper Eq. 11).

    ``loss = (1/N) sum_{b,t valid} ||pred_bt - target_bt||_1`` with N the number of valid
    steps in the batch. Steps whose target is non-finite are invalid.

    Args:
        pred: (B, T, 2) planned ego trajectory.
        target: (B, T, 2) regression target (e.g. :func:`~pgs_supervision.stps_targets`),
            treated as a constant.
        mask: (B, T) bool valid steps; ``None``: all valid.
        reduction: ``"none"`` gives (B, T) per-step losses (0 at invalid steps);
            ``"mean"`` the mean over valid steps; ``"sum"`` the sum.

    Returns:
        The loss, float32 (float64 for float64 inputs).

    Shape:
        - pred: (B, T, 2); target: (B, T, 2); mask: (B, T)
        - output: (B, T) for ``"none"``, else ()
    """
    check_reduction(reduction)
    dims = Dims()
    dims.check("pred", pred, "B T 2")
    dims.check("target", target, "B T 2")
    check_floating("pred", pred)
    check_floating("target", target)
    dims.optional("mask", mask, "B T", kind="bool")
    check_same_device("pred", pred, target=target, mask=mask)
    dtype = compute_dtype(pred, target)
    tgt = target.detach().to(dtype)
    ok = torch.isfinite(tgt).all(-1)
    if mask is not None:
        ok = ok & mask
    diff = torch.where(ok.unsqueeze(-1), pred.to(dtype) - tgt, torch.zeros_like(tgt))
    per_step = diff.abs().sum(-1)
    return reduce_loss(per_step, ok.to(dtype), reduction)


class STPSLoss(nn.Module):
    """Module form of :func:`stps_loss` (masked mean of per-step L1 norms).

    Args:
        reduction: ``"none" | "mean" | "sum"``.

    Shape:
        - pred: (B, T, 2); target: (B, T, 2); mask: (B, T)
        - output: (B, T) for ``"none"``, else ()
    """

    def __init__(self, reduction: str = "mean") -> None:
        super().__init__()
        self.reduction = check_reduction(reduction)

    def forward(self, pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
        """See :func:`stps_loss`."""
        return stps_loss(pred, target, mask, reduction=self.reduction)

    def extra_repr(self) -> str:
        """Hyper-parameters shown in ``repr``."""
        return f"reduction={self.reduction!r}"


# --------------------------------------------------------------------------- NTPS

AGENT_MODES = ("top1", "all", "weighted")


class _NTPSTerms(NamedTuple):
    per_sample: Tensor  # (B,) hinge sum per sample
    collisions: Tensor  # (B, A, T) bool, any (selected) mode overlapping
    num_pairs: Tensor  # () long, overlapping (agent[, mode], t) pairs


def _size_tensor(name: str, size: tuple[float, float] | Tensor, batch: int, like: Tensor) -> Tensor:
    """Ego size as a (B, 2) tensor."""
    if isinstance(size, Tensor):
        check_floating(name, size)
        check_same_device("ego_traj", like, **{name: size})
        if size.shape == (2,):
            size = size.expand(batch, 2)
        Dims().check(name, size, f"{batch} 2")
        return size.to(like.dtype)
    if len(size) != 2 or not all(isinstance(v, (int, float)) and v >= 0 for v in size):
        raise ValueError(f"`{name}` must be (length, width) in metres, got {size!r}")
    return torch.tensor(
        [float(size[0]), float(size[1])], dtype=like.dtype, device=like.device
    ).expand(batch, 2)


def _safe_sqrt(sq: Tensor) -> Tensor:
    """``sqrt`` of a squared norm with a finite (zero) gradient at 0 (coinciding centres)."""
    nonzero = sq > 0
    return torch.where(nonzero, torch.sqrt(torch.where(nonzero, sq, torch.ones_like(sq))), sq)


def _default_start(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Start point and heading extrapolated backwards from the first offset.

    Args:
        x: (T, ...) x coordinates, time-major.
        y: (T, ...) y coordinates.

    Returns:
        ``(start_x, start_y, heading)``, each (...).
    """
    if x.shape[0] > 1:
        sx = torch.nan_to_num(x[1] - x[0])
        sy = torch.nan_to_num(y[1] - y[0])
    else:
        sx, sy = torch.zeros_like(x[0]), torch.zeros_like(y[0])
    start_x = torch.nan_to_num(x[0]) - sx
    start_y = torch.nan_to_num(y[0]) - sy
    return start_x, start_y, torch.atan2(sy, sx)


def _top1_time_major(agents: Tensor, scores: Tensor) -> tuple[Tensor, Tensor]:
    """X and y of each agent's best-scoring mode, time-major.

    Args:
        agents: (B, A, K, T, 2) multi-modal agent trajectories.
        scores: (B, A, K) mode scores (the first maximum wins, as ``argmax``).

    Returns:
        ``(x, y)``, each (T, B, 1, A), contiguous; differentiable in ``agents``.
    """
    batch, num_agents, num_modes = scores.shape
    best = scores.argmax(dim=-1)  # (B, A)
    # One row per (b, a): index_select on the flattened modes is ~3x faster than gather
    # or advanced indexing here, and differentiable like them.
    rows = torch.arange(batch * num_agents, device=scores.device) * num_modes + best.reshape(-1)
    flat = agents.reshape(batch * num_agents * num_modes, *agents.shape[3:])
    sel = flat.index_select(0, rows).view(batch, num_agents, 1, *agents.shape[3:])
    x, y = (sel[..., i].permute(3, 0, 2, 1).contiguous() for i in (0, 1))
    return x, y


def _ntps_terms(
    ego_traj: Tensor,
    agent_traj: Tensor,
    agent_size: Tensor,
    *,
    margin: float | None,
    ego_size: tuple[float, float] | Tensor,
    agent_modes: str,
    detach_agents: bool,
    agent_mask: Tensor | None,
    agent_scores: Tensor | None,
    ego_start_xy: Tensor | None,
    ego_start_heading: Tensor | None,
    agent_start_xy: Tensor | None,
    agent_start_heading: Tensor | None,
) -> _NTPSTerms:
    if agent_modes not in AGENT_MODES:
        raise ValueError(f"`agent_modes` must be one of {AGENT_MODES}, got {agent_modes!r}")
    if margin is not None and not (isinstance(margin, (int, float)) and margin >= 0):
        raise ValueError(f"`margin` must be a non-negative number or None, got {margin!r}")
    dims = Dims()
    dims.check("ego_traj", ego_traj, "B T 2", kind="float")
    multimodal = agent_traj.dim() == 5
    dims.check("agent_traj", agent_traj, "B A K T 2" if multimodal else "B A T 2")
    check_floating("agent_traj", agent_traj)
    dims.check("agent_size", agent_size, "B A 2", kind="float")
    dims.optional("agent_mask", agent_mask, "B A", kind="bool")
    if agent_scores is not None:
        if not multimodal:
            raise ValueError(
                "`agent_scores` (B, A, K) needs multi-modal `agent_traj` (B, A, K, T, 2), "
                f"got agent_traj of shape {tuple(agent_traj.shape)}"
            )
        dims.check("agent_scores", agent_scores, "B A K", kind="float")
    elif multimodal and agent_modes != "all" and agent_traj.shape[2] > 1:
        raise ValueError(
            f"agent_modes={agent_modes!r} with K = {agent_traj.shape[2]} modes needs "
            "`agent_scores` (B, A, K); pass them or use agent_modes='all'"
        )
    dims.optional("ego_start_xy", ego_start_xy, "B 2")
    dims.optional("ego_start_heading", ego_start_heading, "B")
    dims.optional("agent_start_xy", agent_start_xy, "B A 2")
    dims.optional("agent_start_heading", agent_start_heading, "B A")
    check_same_device(
        "ego_traj",
        ego_traj,
        agent_traj=agent_traj,
        agent_size=agent_size,
        agent_mask=agent_mask,
        agent_scores=agent_scores,
        ego_start_xy=ego_start_xy,
        ego_start_heading=ego_start_heading,
        agent_start_xy=agent_start_xy,
        agent_start_heading=agent_start_heading,
    )

    dtype = compute_dtype(ego_traj, agent_traj)
    batch, num_agents = agent_size.shape[:2]
    dev = ego_traj.device
    ego = ego_traj.to(dtype)
    agents = agent_traj.to(dtype)
    size = agent_size.to(dtype)
    scores = None if agent_scores is None else agent_scores.to(dtype)
    if detach_agents:
        agents, size = agents.detach(), size.detach()
        scores = None if scores is None else scores.detach()
    if not multimodal:
        agents = agents.unsqueeze(2)  # (B, A, 1, T, 2)
    num_modes = agents.shape[2]

    # Mode selection: "top1" keeps one mode per agent before any geometry is built; the
    # geometry is time-major (T, B, M, A): per-agent operands broadcast over outer dims
    # and per-step ego operands over the inner ones, so every elementwise kernel runs long
    # contiguous (vectorised) inner loops. On (B, A, M, T) the inner loop is T = 6 long and
    # a broadcast operand made each kernel ~10x slower (78 vs 8 us per op, B=32, A=300).
    mode_weight: Tensor | None = None
    if agent_modes == "top1" and num_modes > 1:
        assert scores is not None
        ax_raw, ay_raw = _top1_time_major(agents, scores)
    else:
        if agent_modes == "weighted" and num_modes > 1:
            assert scores is not None
            mode_weight = torch.softmax(scores, dim=-1).transpose(1, 2).contiguous()
        ax_raw = agents[..., 0].permute(3, 0, 2, 1).contiguous()  # (T, B, M, A)
        ay_raw = agents[..., 1].permute(3, 0, 2, 1).contiguous()
    modes_used = ax_raw.shape[2]
    ex = ego[..., 0].t().contiguous()  # (T, B)
    ey = ego[..., 1].t().contiguous()
    # Centre offsets agent - ego (T, B, M, A). Non-finite agent steps never overlap (the
    # mask below tests them); zeroed here only so that their hinge and gradient are finite.
    dx = torch.nan_to_num(ax_raw, nan=0.0, posinf=0.0, neginf=0.0) - ex[:, :, None, None]
    dy = torch.nan_to_num(ay_raw, nan=0.0, posinf=0.0, neginf=0.0) - ey[:, :, None, None]

    with torch.no_grad():
        ego_det = ego.detach()
        e_start = torch.zeros(3, batch, dtype=dtype, device=dev)  # x, y, heading
        if ego_start_xy is not None:
            e_start[:2] = ego_start_xy.to(dtype).t()
        if ego_start_heading is not None:
            e_start[2] = ego_start_heading.to(dtype)
        esize = _size_tensor("ego_size", ego_size, batch, ego_det)
        ax_d, ay_d = ax_raw.detach(), ay_raw.detach()
        if agent_start_xy is None or agent_start_heading is None:
            a_start = torch.stack(_default_start(ax_d, ay_d))  # (3, B, M, A)
        else:
            a_start = torch.empty(3, batch, modes_used, num_agents, dtype=dtype, device=dev)
        if agent_start_xy is not None:
            a_start[:2] = agent_start_xy.to(dtype).permute(2, 0, 1).unsqueeze(2)
        if agent_start_heading is not None:
            a_start[2] = agent_start_heading.to(dtype).unsqueeze(1)
        asize = torch.nan_to_num(size.detach()).clamp(min=0)  # (B, A, 2)
        # Headings from the raw positions: an offset touching a non-finite step is
        # invalid, so the steps after a gap keep the last good heading.
        overlap = _trajectory_overlap(  # (T, B, M, A)
            ax_d,
            ay_d,
            ex.detach(),
            ey.detach(),
            a_start,
            e_start,
            asize.permute(2, 0, 1).contiguous(),
            esize.t().contiguous(),
        )
        if agent_mask is not None:
            overlap = overlap & agent_mask[None, :, None]
        if margin is None:
            r_ego = 0.5 * torch.linalg.vector_norm(esize, dim=-1)  # (B,)
            r_agent = 0.5 * torch.linalg.vector_norm(asize, dim=-1)  # (B, A)
            beta = (r_ego[:, None] + r_agent)[None, :, None]  # (1, B, 1, A)
        else:
            beta = torch.full((), float(margin), dtype=dtype, device=dev)

    centre_gap = _safe_sqrt(dx * dx + dy * dy)  # (T, B, M, A)
    hinge = torch.relu(beta - centre_gap)
    if mode_weight is not None:
        hinge = hinge * mode_weight
    contrib = torch.where(overlap, hinge, torch.zeros_like(hinge))
    per_sample = contrib.sum(dim=(0, 2, 3))
    collisions = overlap.any(dim=2).permute(1, 2, 0)  # (B, A, T)
    return _NTPSTerms(per_sample, collisions, overlap.sum())


def ntps_loss(
    ego_traj: Tensor,
    agent_traj: Tensor,
    agent_size: Tensor,
    *,
    margin: float | None = None,
    ego_size: tuple[float, float] | Tensor = BENCH2DRIVE_EGO_SIZE,
    agent_modes: str = "top1",
    detach_agents: bool = True,
    agent_mask: Tensor | None = None,
    agent_scores: Tensor | None = None,
    ego_start_xy: Tensor | None = None,
    ego_start_heading: Tensor | None = None,
    agent_start_xy: Tensor | None = None,
    agent_start_heading: Tensor | None = None,
    reduction: str = "mean",
) -> Tensor:
    r"""Negative supervision of NTPS: push the ego plan away from predicted agent boxes.

    Future boxes of the ego and of every agent are built from their trajectories and
    sizes, with each step's heading from its offset to the previous point
    (:func:`~pgs_supervision.sat.trajectory_boxes`). Where the ego box and an agent box
    overlap at step ``t`` (SAT, :func:`~pgs_supervision.sat.box_overlap`; the mask carries
    no gradient), the step contributes the hinge (paper Eq. 12)

    .. math:: \max(0, \beta - \|\hat{x}^{ego}_t - \hat{x}^{agent}_t\|_2)

    summed over (agent, t) per sample. Gradients flow to ``ego_traj`` only (with
    ``detach_agents``): the ego must move away, the agents' forecasts must not be bent.

    Choosing ``margin`` (``beta``): two boxes can overlap only while their centres are
    closer than the sum of their circumradii ``R = 0.5 sqrt(length^2 + width^2)``; a
    margin below ``R_ego + R_agent`` leaves overlapping steps without gradient (e.g. a
    nose-to-tail overlap of two cars at 4.5 m with ``beta = 3``). The default
    ``margin=None`` uses ``R_ego + R_agent`` of each pair (5.2 m for two 4.9 x 1.8 m
    cars, 3.1 m for the ego and a pedestrian): every overlapping step is penalised and
    the penalty vanishes with the overlap. A float sets one margin for all pairs.

    Args:
        ego_traj: (B, T, 2) planned ego positions (box centres), metres.
        agent_traj: (B, A, T, 2) or (B, A, K, T, 2) predicted agent positions.
        agent_size: (B, A, 2) agent (length, width).
        margin: hinge margin ``beta`` in metres; ``None``: per pair ``R_ego + R_agent``.
        ego_size: ego (length, width), a pair or a (B, 2) / (2,) tensor; default the
            Bench2Drive ego.
        agent_modes: ``"top1"`` (highest score; the default), ``"all"`` (every mode as
            an agent) or ``"weighted"`` (hinge weighted by the mode probability
            ``softmax(agent_scores)``).
        detach_agents: stop gradients into agent trajectories, sizes and scores.
        agent_mask: (B, A) bool real agents; non-finite agent steps are ignored too.
        agent_scores: (B, A, K) mode logits (softmax over K gives probabilities).
        ego_start_xy: (B, 2) current ego position; default the origin (ego frame).
        ego_start_heading: (B,) current ego heading; default 0.
        agent_start_xy: (B, A, 2) current agent centres; default extrapolated backwards
            from the first offset (so the first heading is the first offset's).
        agent_start_heading: (B, A) current agent headings (a parked car keeps its
            yaw); default the first offset's direction.
        reduction: ``"none"``: (B,) per-sample sums; ``"mean"``: batch mean of them;
            ``"sum"``: their sum.

    Returns:
        The loss, float32 (float64 for float64 inputs); 0 with a gradient path when no
        box overlaps or there are no agents.

    Shape:
        - ego_traj: (B, T, 2); agent_traj: (B, A, T, 2) or (B, A, K, T, 2)
        - agent_size: (B, A, 2); agent_mask: (B, A); agent_scores: (B, A, K)
        - output: (B,) for ``"none"``, else ()
    """
    check_reduction(reduction)
    terms = _ntps_terms(
        ego_traj,
        agent_traj,
        agent_size,
        margin=margin,
        ego_size=ego_size,
        agent_modes=agent_modes,
        detach_agents=detach_agents,
        agent_mask=agent_mask,
        agent_scores=agent_scores,
        ego_start_xy=ego_start_xy,
        ego_start_heading=ego_start_heading,
        agent_start_xy=agent_start_xy,
        agent_start_heading=agent_start_heading,
    )
    per = terms.per_sample
    return reduce_loss(per, torch.ones_like(per), reduction)


class NTPSLoss(nn.Module):
    """Module form of :func:`ntps_loss` (hinge on SAT-overlapping future boxes).

    Args:
        margin: hinge margin in metres; ``None`` (default): per pair the sum of the
            two boxes' circumradii, see :func:`ntps_loss` for how to choose it.
        ego_size: ego (length, width) in metres.
        agent_modes: ``"top1" | "all" | "weighted"``.
        detach_agents: stop gradients into agent predictions.
        reduction: ``"none" | "mean" | "sum"``.

    Shape:
        - ego_traj: (B, T, 2); agent_traj: (B, A, T, 2) or (B, A, K, T, 2)
        - agent_size: (B, A, 2); agent_mask: (B, A); agent_scores: (B, A, K)
        - output: (B,) for ``"none"``, else ()
    """

    def __init__(
        self,
        margin: float | None = None,
        ego_size: tuple[float, float] = BENCH2DRIVE_EGO_SIZE,
        agent_modes: str = "top1",
        detach_agents: bool = True,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        if agent_modes not in AGENT_MODES:
            raise ValueError(f"`agent_modes` must be one of {AGENT_MODES}, got {agent_modes!r}")
        if margin is not None and not (
            isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0
        ):
            raise ValueError(f"`margin` must be a non-negative number or None, got {margin!r}")
        if len(ego_size) != 2 or min(ego_size) < 0:
            raise ValueError(f"`ego_size` must be (length, width) in metres, got {ego_size!r}")
        self.margin = None if margin is None else float(margin)
        self.ego_size = (float(ego_size[0]), float(ego_size[1]))
        self.agent_modes = agent_modes
        self.detach_agents = bool(detach_agents)
        self.reduction = check_reduction(reduction)

    def forward(
        self,
        ego_traj: Tensor,
        agent_traj: Tensor,
        agent_size: Tensor,
        *,
        agent_mask: Tensor | None = None,
        agent_scores: Tensor | None = None,
        ego_start_xy: Tensor | None = None,
        ego_start_heading: Tensor | None = None,
        agent_start_xy: Tensor | None = None,
        agent_start_heading: Tensor | None = None,
    ) -> Tensor:
        """See :func:`ntps_loss`."""
        return ntps_loss(
            ego_traj,
            agent_traj,
            agent_size,
            margin=self.margin,
            ego_size=self.ego_size,
            agent_modes=self.agent_modes,
            detach_agents=self.detach_agents,
            agent_mask=agent_mask,
            agent_scores=agent_scores,
            ego_start_xy=ego_start_xy,
            ego_start_heading=ego_start_heading,
            agent_start_xy=agent_start_xy,
            agent_start_heading=agent_start_heading,
            reduction=self.reduction,
        )

    def extra_repr(self) -> str:
        """Hyper-parameters shown in ``repr``."""
        return (
            f"margin={self.margin}, ego_size={self.ego_size}, agent_modes={self.agent_modes!r}, "
            f"detach_agents={self.detach_agents}, reduction={self.reduction!r}"
        )


# --------------------------------------------------------------------------- PGS


class PGSLossOutput(NamedTuple):
    """Every term and diagnostic of :class:`PGSLoss`.

    Attributes:
        total: () the weighted sum to back-propagate.
        mtps: () MTPS cross-entropy (unweighted; 0 when its weight is 0).
        stps: () STPS L1 to the centerline-snapped target (unweighted).
        ntps: () NTPS hinge (unweighted).
        imitation: () L1 to the expert trajectory (unweighted).
        target_lane: (B,) long label of the target slot, ``IGNORE_INDEX`` where none.
        stps_target: (B, T, 2) the STPS regression target.
        stps_snapped: (B, T) bool, True where the target was snapped to the centerline.
        plan: (B, T, 2) the ego trajectory that was supervised (the target slot's with
            per-slot trajectories, CURRENT's for ignored samples).
        collisions: (B, A, T) bool, ego/agent box overlaps found by the SAT (all False
            when NTPS is off).
        num_collisions: () long, overlapping (agent[, mode], step) pairs.
        num_ignored: () long, samples without a target lane.
    """

    total: Tensor
    mtps: Tensor
    stps: Tensor
    ntps: Tensor
    imitation: Tensor
    target_lane: Tensor
    stps_target: Tensor
    stps_snapped: Tensor
    plan: Tensor
    collisions: Tensor
    num_collisions: Tensor
    num_ignored: Tensor


def _pgs_targets(
    lanes: RelevantLanes,
    gt_traj: Tensor,
    gt_mask: Tensor | None,
    radius: float | Tensor,
    horizon: int | None,
    terminal: int,
    snap: bool,
    mode: str,
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """The no-gradient part of :func:`pgs_loss`: target lane and (``snap``) STPS target.

    Returns ``(target_lane, stps_target, stps_snapped)``, the last two None without
    ``snap``.
    """
    target_lane = label_target_lane(
        lanes, gt_traj, gt_mask=gt_mask, horizon=horizon, terminal=terminal
    )
    if not snap:
        return target_lane, None, None
    snapped = stps_targets(lanes, target_lane, gt_traj, radius, gt_mask=gt_mask, mode=mode)
    return target_lane, snapped.points, snapped.snapped


def _check_weights(**weights: float) -> None:
    for name, w in weights.items():
        if not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
            raise ValueError(f"`{name}` must be a finite non-negative number, got {w!r}")


def pgs_loss(
    lane_logits: Tensor | None,
    ego_traj: Tensor,
    lanes: RelevantLanes | None,
    gt_traj: Tensor,
    *,
    gt_mask: Tensor | None = None,
    agent_traj: Tensor | None = None,
    agent_size: Tensor | None = None,
    agent_mask: Tensor | None = None,
    agent_scores: Tensor | None = None,
    ego_start_xy: Tensor | None = None,
    ego_start_heading: Tensor | None = None,
    agent_start_xy: Tensor | None = None,
    agent_start_heading: Tensor | None = None,
    w_mtps: float = 1.0,
    w_stps: float = 0.3,
    w_ntps: float = 1.0,
    w_imitation: float = 0.0,
    class_weights: Tensor | None = None,
    label_horizon: int | None = None,
    label_terminal: int = 1,
    stps_radius: float | Tensor = 1.75,
    stps_mode: str = "point",
    ntps_margin: float | None = None,
    ego_size: tuple[float, float] | Tensor = BENCH2DRIVE_EGO_SIZE,
    agent_modes: str = "top1",
    detach_agents: bool = True,
) -> PGSLossOutput:
    """The PGS part of the paper's objective ``L'_total`` (Eq. 13), with its labels.

    ``total = w_mtps * MTPS + w_stps * STPS + w_ntps * NTPS + w_imitation * L1(plan, gt)``.
    The labels are built here from the :class:`~pgs_supervision.RelevantLanes` the planner
    used in its forward pass: the target lane (:func:`~pgs_supervision.label_target_lane`)
    and the STPS target (:func:`~pgs_supervision.stps_targets`). With per-slot ego
    trajectories (B, 3, T, 2), the target slot's trajectory is the supervised ``plan``;
    ignored samples (no target lane) supervise the CURRENT slot with the un-snapped expert
    trajectory. A term whose weight is 0 is not computed at all (its entry is a constant
    0 outside the graph), so the paper's ablations are weight settings:

    ============  ======  ======  ======  ===========
    variant       w_mtps  w_stps  w_ntps  w_imitation
    ============  ======  ======  ======  ===========
    Base          0       0       0       1
    +STPS         0       0.3     0       1
    +STPS+MTPS    1       0.3     0       1
    All           1       0.3     1       1
    NTPS only     0       0       1       1
    self          1       0.3     1       0
    ============  ======  ======  ======  ===========

    Args:
        lane_logits: (B, 3) slot scores; may be ``None`` when ``w_mtps == 0``.
        ego_traj: (B, 3, T, 2) per-slot or (B, T, 2) single planned trajectory.
        lanes: the planner's relevant lanes; may be ``None`` when ``w_mtps`` and
            ``w_stps`` are 0 (then no target lane is computed).
        gt_traj: (B, T, 2) expert trajectory.
        gt_mask: (B, T) bool valid expert steps.
        agent_traj: (B, A, T, 2) or (B, A, K, T, 2) predicted agent motion (needed when
            ``w_ntps > 0``).
        agent_size: (B, A, 2) agent (length, width).
        agent_mask: (B, A) bool real agents.
        agent_scores: (B, A, K) agent mode logits.
        ego_start_xy: (B, 2) current ego position (default origin).
        ego_start_heading: (B,) current ego heading (default 0).
        agent_start_xy: (B, A, 2) current agent centres.
        agent_start_heading: (B, A) current agent headings.
        w_mtps: weight of MTPS (paper 1.0).
        w_stps: weight of STPS (paper 0.3).
        w_ntps: weight of NTPS (paper 1.0).
        w_imitation: weight of the imitation L1 (0: the PGS terms only).
        class_weights: (3,) MTPS class weights (paper ``[1.074, 32.480, 26.505]``).
        label_horizon: steps of the expert trajectory used for the label (paper: 2 s,
            i.e. 4 steps at 2 Hz); ``None``: all.
        label_terminal: number of last kept points averaged for the label.
        stps_radius: snapping radius ``w`` in metres. The paper leaves it open; the
            default 1.75 m is half the standard 3.5 m lane width, so every expert point
            inside the target lane snaps and points of a lane change in progress keep
            the expert's path.
        stps_mode: ``"point"`` (paper) or ``"segment"``, see
            :func:`~pgs_supervision.snap_to_centerline`.
        ntps_margin: NTPS hinge margin, see :func:`ntps_loss`.
        ego_size: ego (length, width) in metres.
        agent_modes: ``"top1" | "all" | "weighted"``, see :func:`ntps_loss`.
        detach_agents: stop NTPS gradients into agent predictions.

    Returns:
        :class:`PGSLossOutput`.

    Shape:
        - lane_logits: (B, 3); ego_traj: (B, 3, T, 2) or (B, T, 2); gt_traj: (B, T, 2)
        - agent_traj: (B, A, T, 2) or (B, A, K, T, 2); agent_size: (B, A, 2)
        - output total/mtps/stps/ntps/imitation: (); target_lane: (B,);
          stps_target, plan: (B, T, 2); collisions: (B, A, T)
    """
    _check_weights(w_mtps=w_mtps, w_stps=w_stps, w_ntps=w_ntps, w_imitation=w_imitation)
    dims = Dims()
    per_slot = ego_traj.dim() == 4
    dims.check("ego_traj", ego_traj, "B 3 T 2" if per_slot else "B T 2", kind="float")
    dims.check("gt_traj", gt_traj, "B T 2", kind="float")
    dims.optional("gt_mask", gt_mask, "B T", kind="bool")
    if lane_logits is not None:
        dims.check("lane_logits", lane_logits, "B 3")
    elif w_mtps > 0:
        raise ValueError("`lane_logits` (B, 3) is required when w_mtps > 0")
    if lanes is not None:
        dims.check("lanes.valid", lanes.valid, "B 3")
    elif w_mtps > 0 or w_stps > 0:
        raise ValueError("`lanes` (RelevantLanes) is required when w_mtps > 0 or w_stps > 0")
    if w_ntps > 0 and (agent_traj is None or agent_size is None):
        raise ValueError(
            "`agent_traj` and `agent_size` are required when w_ntps > 0 "
            "(pass tensors with A = 0 for scenes without agents)"
        )
    check_same_device("ego_traj", ego_traj, gt_traj=gt_traj, lane_logits=lane_logits)

    dtype = compute_dtype(ego_traj, gt_traj)
    batch, steps = gt_traj.shape[0], gt_traj.shape[1]
    dev = ego_traj.device
    zero = torch.zeros((), dtype=dtype, device=dev)

    snap = w_stps > 0 and lanes is not None
    stps_target: Tensor | None = None
    stps_snapped: Tensor | None = None
    if lanes is not None:
        args = (lanes, gt_traj, gt_mask, stps_radius, label_horizon, label_terminal, snap)
        target_lane, stps_target, stps_snapped = _pgs_targets(*args, stps_mode)
    else:
        target_lane = torch.full((batch,), IGNORE_INDEX, dtype=torch.long, device=dev)
    ignored = (target_lane < 0) | (target_lane >= NUM_SLOTS)

    if per_slot:
        slot = torch.where(ignored, torch.full_like(target_lane, LaneSlot.CURRENT), target_lane)
        plan = ego_traj.gather(1, slot[:, None, None, None].expand(batch, 1, steps, 2)).squeeze(1)
    else:
        plan = ego_traj

    if stps_target is None or stps_snapped is None:
        stps_target = gt_traj.detach().to(dtype)
        stps_snapped = torch.zeros(batch, steps, dtype=torch.bool, device=dev)

    mtps = (
        mtps_loss(
            lane_logits,
            target_lane,
            lanes.valid,
            class_weights=class_weights,
        )
        if w_mtps > 0 and lane_logits is not None and lanes is not None
        else zero
    )
    stps = stps_loss(plan, stps_target, gt_mask) if w_stps > 0 else zero
    imitation = stps_loss(plan, gt_traj, gt_mask) if w_imitation > 0 else zero

    num_agents = 0 if agent_size is None else agent_size.shape[1]
    if w_ntps > 0 and agent_traj is not None and agent_size is not None:
        terms = _ntps_terms(
            plan,
            agent_traj,
            agent_size,
            margin=ntps_margin,
            ego_size=ego_size,
            agent_modes=agent_modes,
            detach_agents=detach_agents,
            agent_mask=agent_mask,
            agent_scores=agent_scores,
            ego_start_xy=ego_start_xy,
            ego_start_heading=ego_start_heading,
            agent_start_xy=agent_start_xy,
            agent_start_heading=agent_start_heading,
        )
        ntps = reduce_loss(terms.per_sample, torch.ones_like(terms.per_sample), "mean")
        collisions, num_collisions = terms.collisions, terms.num_pairs
    else:
        ntps = zero
        collisions = torch.zeros(batch, num_agents, steps, dtype=torch.bool, device=dev)
        num_collisions = torch.zeros((), dtype=torch.long, device=dev)

    total = zero
    for weight, term in ((w_mtps, mtps), (w_stps, stps), (w_ntps, ntps), (w_imitation, imitation)):
        if weight > 0:
            total = total + weight * term
    return PGSLossOutput(
        total=total,
        mtps=mtps,
        stps=stps,
        ntps=ntps,
        imitation=imitation,
        target_lane=target_lane,
        stps_target=stps_target,
        stps_snapped=stps_snapped,
        plan=plan,
        collisions=collisions,
        num_collisions=num_collisions,
        num_ignored=ignored.sum(),
    )


class PGSLoss(nn.Module):
    """The combined PGS objective; Module form of :func:`pgs_loss`.

    Args:
        w_mtps: weight of MTPS (paper 1.0).
        w_stps: weight of STPS (paper 0.3).
        w_ntps: weight of NTPS (paper 1.0).
        w_imitation: weight of the imitation L1 (default 0: PGS terms only; set 1.0 to
            add the usual imitation loss here rather than in your planner).
        class_weights: (3,) MTPS class weights, a registered buffer.
        label_horizon: expert steps used for the target-lane label (paper: 2 s).
        label_terminal: last kept points averaged for the label.
        stps_radius: STPS snapping radius in metres (default half a 3.5 m lane).
        stps_mode: ``"point"`` (paper) or ``"segment"``.
        ntps_margin: NTPS hinge margin (``None``: per-pair sum of circumradii).
        ego_size: ego (length, width) in metres (default Bench2Drive's).
        agent_modes: ``"top1" | "all" | "weighted"``.
        detach_agents: stop NTPS gradients into agent predictions.

    Example:
        >>> import torch
        >>> from pgs_supervision import PGSLoss, filter_relevant_lanes
        >>> xs = torch.linspace(-10.0, 40.0, 20)
        >>> road = torch.stack([torch.stack([xs, torch.full_like(xs, y)], -1)
        ...                     for y in (0.0, 3.5, -3.5)])[None]
        >>> lanes = filter_relevant_lanes(road)
        >>> gt = torch.stack([torch.linspace(2, 12, 6), torch.zeros(6)], -1)[None]
        >>> plan = torch.zeros(1, 3, 6, 2, requires_grad=True)
        >>> out = PGSLoss(w_ntps=0.0)(torch.zeros(1, 3), plan, lanes, gt)
        >>> out.target_lane
        tensor([0])
        >>> out.total.backward()

    Shape:
        - lane_logits: (B, 3); ego_traj: (B, 3, T, 2) or (B, T, 2); gt_traj: (B, T, 2)
        - agent_traj: (B, A, T, 2) or (B, A, K, T, 2); agent_size: (B, A, 2)
        - output: :class:`PGSLossOutput`
    """

    class_weights: Tensor | None

    def __init__(
        self,
        w_mtps: float = 1.0,
        w_stps: float = 0.3,
        w_ntps: float = 1.0,
        w_imitation: float = 0.0,
        *,
        class_weights: Tensor | None = None,
        label_horizon: int | None = None,
        label_terminal: int = 1,
        stps_radius: float = 1.75,
        stps_mode: str = "point",
        ntps_margin: float | None = None,
        ego_size: tuple[float, float] = BENCH2DRIVE_EGO_SIZE,
        agent_modes: str = "top1",
        detach_agents: bool = True,
    ) -> None:
        super().__init__()
        _check_weights(w_mtps=w_mtps, w_stps=w_stps, w_ntps=w_ntps, w_imitation=w_imitation)
        if stps_mode not in ("point", "segment"):
            raise ValueError(f"`stps_mode` must be 'point' or 'segment', got {stps_mode!r}")
        if not isinstance(stps_radius, (int, float)) or stps_radius < 0:
            raise ValueError(f"`stps_radius` must be a non-negative number, got {stps_radius!r}")
        if label_horizon is not None and (not isinstance(label_horizon, int) or label_horizon < 1):
            raise ValueError(
                f"`label_horizon` must be a positive int or None, got {label_horizon!r}"
            )
        if not isinstance(label_terminal, int) or label_terminal < 1:
            raise ValueError(f"`label_terminal` must be a positive int, got {label_terminal!r}")
        self.w_mtps, self.w_stps = float(w_mtps), float(w_stps)
        self.w_ntps, self.w_imitation = float(w_ntps), float(w_imitation)
        self.mtps = MTPSLoss(class_weights)
        self.ntps = NTPSLoss(ntps_margin, ego_size, agent_modes, detach_agents)
        self.label_horizon = label_horizon
        self.label_terminal = label_terminal
        self.stps_radius = float(stps_radius)
        self.stps_mode = stps_mode

    def forward(
        self,
        lane_logits: Tensor | None,
        ego_traj: Tensor,
        lanes: RelevantLanes | None,
        gt_traj: Tensor,
        *,
        gt_mask: Tensor | None = None,
        agent_traj: Tensor | None = None,
        agent_size: Tensor | None = None,
        agent_mask: Tensor | None = None,
        agent_scores: Tensor | None = None,
        ego_start_xy: Tensor | None = None,
        ego_start_heading: Tensor | None = None,
        agent_start_xy: Tensor | None = None,
        agent_start_heading: Tensor | None = None,
    ) -> PGSLossOutput:
        """See :func:`pgs_loss`."""
        return pgs_loss(
            lane_logits,
            ego_traj,
            lanes,
            gt_traj,
            gt_mask=gt_mask,
            agent_traj=agent_traj,
            agent_size=agent_size,
            agent_mask=agent_mask,
            agent_scores=agent_scores,
            ego_start_xy=ego_start_xy,
            ego_start_heading=ego_start_heading,
            agent_start_xy=agent_start_xy,
            agent_start_heading=agent_start_heading,
            w_mtps=self.w_mtps,
            w_stps=self.w_stps,
            w_ntps=self.w_ntps,
            w_imitation=self.w_imitation,
            class_weights=self.mtps.class_weights,
            label_horizon=self.label_horizon,
            label_terminal=self.label_terminal,
            stps_radius=self.stps_radius,
            stps_mode=self.stps_mode,
            ntps_margin=self.ntps.margin,
            ego_size=self.ntps.ego_size,
            agent_modes=self.ntps.agent_modes,
            detach_agents=self.ntps.detach_agents,
        )

    def extra_repr(self) -> str:
        """Hyper-parameters shown in ``repr``."""
        return (
            f"w_mtps={self.w_mtps}, w_stps={self.w_stps}, w_ntps={self.w_ntps}, "
            f"w_imitation={self.w_imitation}, label_horizon={self.label_horizon}, "
            f"stps_radius={self.stps_radius}, stps_mode={self.stps_mode!r}"
        )
