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

import functools
import math
import weakref
from typing import Any, NamedTuple

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch._subclasses.fake_tensor import is_fake

from . import _ops, _reference
from . import diagnostics as _diagnostics
from ._validation import (
    Dims,
    check_choice,
    check_floating,
    check_int,
    check_number,
    check_reduction,
    check_same_device,
    check_tensor,
    compute_dtype,
    reduce_loss,
)
from .inputs import SCORE_TYPES, AgentForecast, EgoStart, PGSInputs
from .sat import _trajectory_overlap
from .targets import (
    IGNORE_INDEX,
    NUM_SLOTS,
    LaneSlot,
    RelevantLanes,
    Snapped,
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
    "ntps_hinge",
    "ntps_loss",
    "pgs_loss",
    "stps_loss",
]

BENCH2DRIVE_EGO_SIZE = (4.892, 1.837)
"""(length, width) in metres of the Bench2Drive ego (a Lincoln MKZ), the paper's benchmark."""


def _check_class_weights(class_weights: Tensor | None, num_classes: int) -> None:
    """Shape and dtype of class weights (values: :func:`_class_weight_buffer`, no sync)."""
    if class_weights is None:
        return
    Dims().check("class_weights", class_weights, f"{num_classes}", kind="float")


def _check_class_weight_values(w: Tensor) -> None:
    """Finite, non-negative, with a positive sum (one host read of the C values).

    All-zero weights (e.g. the inverse frequencies of an empty count) would make every MTPS
    loss 0 without a word; negative or NaN ones train towards the wrong classes.
    """
    w = w.detach()
    finite, negative, total = torch.stack(
        [torch.isfinite(w).all().to(w.dtype), (w < 0).any().to(w.dtype), w.sum()]
    ).tolist()
    if not finite or negative or not total > 0:
        raise ValueError(
            f"`class_weights` must be finite and non-negative with a positive sum, got {w.tolist()}"
        )


#: The class-weight tensors of functional calls whose values were checked:
#: ``id -> (weak reference, version counter)`` (see :func:`mtps_loss`).
_CHECKED_WEIGHTS: dict[int, tuple[weakref.ref[Tensor], int]] = {}


def _forget_weights(key: int, ref: weakref.ref[Tensor]) -> None:
    if _CHECKED_WEIGHTS.get(key, (None, 0))[0] is ref:
        del _CHECKED_WEIGHTS[key]


def _check_class_weights_once(w: Tensor) -> None:
    """Check the values the first time a tensor is seen, and again after in-place changes.

    Never while tracing, where values cannot be read.
    """
    if torch.compiler.is_compiling() or is_fake(w):
        return
    try:
        version = w._version
    except RuntimeError:  # an inference tensor: no version counter
        version = -1
    key = id(w)
    seen = _CHECKED_WEIGHTS.get(key)
    if seen is not None and seen[0]() is w and seen[1] == version:
        return
    _check_class_weight_values(w)
    ref = weakref.ref(w, functools.partial(_forget_weights, key))
    _CHECKED_WEIGHTS[key] = (ref, version)


def _class_weight_buffer(class_weights: object) -> Tensor | None:
    """Class weights of a Module, checked once at construction (a host read, not per step)."""
    if class_weights is None:
        return None
    if not isinstance(class_weights, Tensor):
        if isinstance(class_weights, (str, bytes)) or not hasattr(class_weights, "__len__"):
            raise TypeError(
                "`class_weights` must be a tensor or a sequence of 3 numbers, "
                f"got {type(class_weights).__name__}"
            )
        class_weights = torch.as_tensor(class_weights, dtype=torch.float32)
    _check_class_weights(class_weights, NUM_SLOTS)
    _check_class_weight_values(class_weights)
    return class_weights.detach().clone()


#: How the ``"mean"`` of MTPS is normalised under ``torch.distributed`` (see :func:`mtps_loss`).
NORMALIZATIONS = ("local", "global")


def _mean_denominator(weight: Tensor, normalize: str, group: Any) -> tuple[Tensor, int]:
    """The weight sum a mean divides by, and the factor it multiplies the sum by.

    ``"global"`` with torch.distributed initialised: the sum over the ranks of ``group``
    (one all-reduce of one scalar, traceable: functional collectives) and the world size.
    """
    local = weight.sum()
    if normalize == "local" or not (dist.is_available() and dist.is_initialized()):
        return local, 1
    import torch.distributed._functional_collectives as funcol  # where distributed is built

    group = dist.group.WORLD if group is None else group
    total = funcol.all_reduce(local.detach(), "sum", group)
    return total, dist.get_world_size(group)


# --------------------------------------------------------------------------- MTPS


def mtps_loss(
    logits: Tensor,
    target: Tensor,
    valid: Tensor | None = None,
    *,
    class_weights: Tensor | None = None,
    ignore_index: int = IGNORE_INDEX,
    reduction: str = "mean",
    normalize: str = "local",
    group: Any = None,
) -> Tensor:
    """Target-lane classification loss of MTPS (paper Eq. 11): weighted cross-entropy.

    Logits of empty slots (``valid`` False) are removed from the softmax, so an empty
    slot gets probability exactly 0 and no gradient. With all slots valid this equals
    ``torch.nn.functional.cross_entropy(logits, target, weight=class_weights,
    ignore_index=ignore_index, reduction=reduction)``.

    A sample is supervised when its target is a class index (not ``ignore_index``) whose
    slot is valid; other samples (including a target pointing at an empty slot, which
    :func:`pgs_supervision.label_target_lane` never produces) contribute 0 and do not
    count in the mean.

    Args:
        logits: (B, C) slot scores before softmax, C = 3 for (CURRENT, LEFT, RIGHT).
        target: (B,) long labels in ``[0, C)`` or ``ignore_index``.
        valid: (B, C) bool, True for slots that hold a lane (``RelevantLanes.valid``);
            ``None``: all valid.
        class_weights: (C,) per-class weights, e.g. from
            :func:`pgs_supervision.inverse_frequency_weights`; finite, non-negative, with
            a positive sum (else ValueError). ``None``: all 1. The values are checked the
            first time a weights tensor is seen, one host read (on CUDA one
            synchronisation), and not again while the same, unmodified tensor comes back
            (a tensor changed in place is read again); not while ``torch.compile`` traces
            (a trace cannot read values). Every call would synchronise every step; never
            would let negative or NaN weights train towards the wrong classes silently.
            The Modules check theirs at construction.
        ignore_index: label of unsupervised samples.
        reduction: ``"none"`` gives (B,) weighted per-sample losses (0 where not
            supervised); ``"mean"`` the weighted mean ``sum_i w_{y_i} l_i / sum_i
            w_{y_i}`` over supervised samples; ``"sum"`` the sum.
        normalize: what the ``"mean"`` divides by under ``torch.distributed`` (DDP).
            ``"local"`` (default): this rank's weight sum; each rank's loss is the mean
            of its own shard, so with class weights the gradient DDP averages differs
            from that of one process on the global batch (a rank holding the rare,
            heavily weighted classes has a larger weight sum). ``"global"``: the weight
            sum over the ranks of ``group`` (one all-reduce of a scalar in the forward
            pass: every rank must call the loss), times the world size, so that DDP's
            average of the ranks' gradients is the gradient of the global batch's
            weighted mean (each rank's value is its share times the world size; their
            mean over the ranks is the global mean). Without an initialised process
            group both are the same; ``"none"`` and ``"sum"`` are not affected.
        group: the process group of ``"global"`` (``None``: the default group).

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
    check_choice("normalize", normalize, NORMALIZATIONS)
    _check_class_weights(class_weights, logits.shape[1])
    check_same_device("logits", logits, target=target, valid=valid, class_weights=class_weights)
    if class_weights is not None:
        _check_class_weights_once(class_weights)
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
    if num_classes == 0:
        return reduce_loss(x.sum(-1), x.sum(-1), reduction)
    target_ok = slot_ok.gather(1, tgt[:, None]).squeeze(1)
    if valid is not None:
        target_ok = target_ok & valid.any(dim=-1)
    active = in_range & target_ok
    # Unsupervised rows are zeroed before the softmax: their (possibly NaN) logits must
    # not reach the gradient through log_softmax's backward.
    x = torch.where(active[:, None], x, torch.zeros_like(x))
    masked = torch.where(slot_ok, x, torch.full_like(x, float("-inf")))
    logp = torch.log_softmax(masked, dim=-1).gather(1, tgt[:, None]).squeeze(1)
    weight = active.to(dtype)
    if class_weights is not None:
        weight = weight * class_weights.to(dtype)[tgt]
    per_sample = torch.where(active, -logp, torch.zeros_like(logp)) * weight
    if reduction != "mean" or normalize == "local":
        return reduce_loss(per_sample, weight, reduction)
    denominator, world = _mean_denominator(weight, normalize, group)
    return per_sample.sum() * world / denominator.clamp(min=torch.finfo(dtype).tiny)


class MTPSLoss(nn.Module):
    """Module form of :func:`mtps_loss` (weighted cross-entropy over lane slots).

    Args:
        class_weights: (3,) class weights, registered as a buffer (moves with
            ``.to(device)``, saved in ``state_dict``); the paper used
            ``[1.074, 32.480, 26.505]``, i.e. 1/frequency on its training set
            (:class:`pgs_supervision.LaneClassCounter` computes them for yours).
            ``None``: unweighted.
        ignore_index: label of unsupervised samples.
        reduction: ``"none" | "mean" | "sum"``.
        normalize: ``"local"`` or ``"global"``: under DDP, whether the mean divides by
            this rank's weight sum or by the sum over all ranks (see :func:`mtps_loss`;
            ``"global"`` makes DDP's gradient that of the global batch).
        group: the process group of ``"global"`` (``None``: the default group).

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
        *,
        normalize: str = "local",
        group: Any = None,
    ) -> None:
        super().__init__()
        self.reduction = check_reduction(reduction)
        self.ignore_index = check_int("ignore_index", ignore_index, minimum=-(2**63))
        self.normalize = check_choice("normalize", normalize, NORMALIZATIONS)
        self.group = group
        self.register_buffer("class_weights", _class_weight_buffer(class_weights))

    def forward(self, logits: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
        """See :func:`mtps_loss`."""
        return mtps_loss(
            logits,
            target,
            valid,
            class_weights=self.class_weights,
            ignore_index=self.ignore_index,
            reduction=self.reduction,
            normalize=self.normalize,
            group=self.group,
        )

    def extra_repr(self) -> str:
        """Hyper-parameters shown in ``repr``."""
        w = (
            None
            if self.class_weights is None
            else [round(v, 3) for v in self.class_weights.tolist()]
        )
        return (
            f"class_weights={w}, ignore_index={self.ignore_index}, "
            f"reduction={self.reduction!r}, normalize={self.normalize!r}"
        )


# --------------------------------------------------------------------------- STPS


def stps_loss(
    pred: Tensor,
    target: Tensor,
    mask: Tensor | None = None,
    *,
    reduction: str = "mean",
) -> Tensor:
    """Trajectory regression loss of STPS: per-step L1 norm, masked mean (paper Eq. 14).

    ``loss = (1/N) sum_{b,t valid} ||pred_bt - target_bt||_1`` with N the number of valid
    steps in the batch. Steps whose target is non-finite are invalid.

    Args:
        pred: (B, T, 2) planned ego trajectory.
        target: (B, T, 2) regression target (e.g. :func:`pgs_supervision.stps_targets`),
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


class _NTPSConfig(NamedTuple):
    """Checked NTPS settings (one checker for the function and the Module)."""

    margin: float | None
    ego_size: tuple[float, float] | Tensor
    agent_modes: str
    detach_agents: bool


class _NTPSTerms(NamedTuple):
    per_sample: Tensor  # (B,) hinge sum per sample
    collisions: Tensor  # (B, A, T) bool, any (selected) mode overlapping
    num_pairs: Tensor  # () long, overlapping (agent[, mode], t) pairs


#: The largest box length or width (metres) NTPS takes for a road user. Beyond it a size is
#: a decoding error (the exp of an unclipped log size, a unit mistake), and the agent is
#: invalid, as one with a non-finite size is (DESIGN: non-finite perception inputs are
#: invalid, never NaN or inf in a result): a 1e37 m box would make the hinge margin, and
#: the loss, overflow.
_MAX_BOX_SIZE = 1000.0


def _valid_size(size: Tensor) -> Tensor:
    """(..., 2) sizes -> (...) bool: finite and at most ``_MAX_BOX_SIZE`` (NaN fails)."""
    return (size.abs() <= _MAX_BOX_SIZE).all(-1)


def _clean_size(size: Tensor) -> Tensor:
    """Sizes with the invalid ones zeroed and the negative ones clamped to 0."""
    return torch.where(_valid_size(size).unsqueeze(-1), size, 0.0).clamp(min=0)


def _check_ego_size(ego_size: object) -> tuple[float, float] | Tensor:
    """A (length, width) pair of finite non-negative floats, or a tensor (checked later)."""
    if isinstance(ego_size, Tensor):
        check_floating("ego_size", ego_size)
        return ego_size
    if not isinstance(ego_size, (tuple, list)) or len(ego_size) != 2:
        raise ValueError(f"`ego_size` must be (length, width) in metres, got {ego_size!r}")
    length = check_number("ego_size[0] (length)", ego_size[0])
    width = check_number("ego_size[1] (width)", ego_size[1])
    if max(length, width) > _MAX_BOX_SIZE:
        raise ValueError(
            f"`ego_size` must be (length, width) in metres, at most {_MAX_BOX_SIZE:g}, got "
            f"{ego_size!r}"
        )
    return (length, width)


def _ntps_config(
    margin: object,
    ego_size: object,
    agent_modes: object,
    detach_agents: object,
    margin_name: str = "margin",
) -> _NTPSConfig:
    """Check the NTPS settings; ``ego_size=None`` is Bench2Drive's ego."""
    check_choice("agent_modes", agent_modes, AGENT_MODES)
    if margin is not None:
        margin = check_number(margin_name, margin)
    if not isinstance(detach_agents, bool):
        raise TypeError(f"`detach_agents` must be a bool, got {type(detach_agents).__name__}")
    if ego_size is None:
        ego_size = BENCH2DRIVE_EGO_SIZE
    return _NTPSConfig(margin, _check_ego_size(ego_size), str(agent_modes), detach_agents)


def _size_tensor(size: tuple[float, float] | Tensor, batch: int, like: Tensor) -> Tensor:
    """Ego size as a (B, 2) tensor."""
    if isinstance(size, Tensor):
        check_same_device("ego_traj", like, ego_size=size)
        if size.shape == (2,):
            size = size.expand(batch, 2)
        Dims().check("ego_size", size, f"{batch} 2")
        return _clean_size(size.to(like.dtype))  # invalid sizes: a point
    return torch.tensor(size, dtype=like.dtype, device=like.device).expand(batch, 2)


def ntps_hinge(distance: Tensor, margin: Tensor | float, overlap: Tensor) -> Tensor:
    r"""The per-step NTPS term of the paper's Eq. 15: a hinge on the centre distance.

    .. math:: \ell_t = \max(0, \beta - \|\hat{x}^{ego}_t - \hat{x}^{agent}_t\|_2)
              \quad \text{for } t \in T_{coll}, \qquad 0 \text{ otherwise}

    The sum of these terms over (agent, t) is the NTPS loss of :func:`ntps_loss`.

    Args:
        distance: (...) centre distance ``||ego_t - agent_t||_2``, metres.
        margin: ``beta`` in metres, a float or a tensor broadcasting to ``distance``.
        overlap: (...) bool, True on the collision steps ``T_coll`` (boxes overlap).

    Returns:
        (...) the hinge where ``overlap``, 0 elsewhere; its gradient pushes the centres
        apart while they are closer than the margin.

    Shape:
        - distance: (...); margin: () or broadcastable; overlap: (...)
        - output: (...)

    Example:
        >>> import torch
        >>> ntps_hinge(torch.tensor([1.0, 4.0, 1.0]), 3.0, torch.tensor([True, True, False]))
        tensor([2., 0., 0.])
    """
    return _reference.hinge(distance, margin, overlap)


def _default_start(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Start point and heading extrapolated backwards from the first offset.

    Args:
        x: (T, ...) x coordinates, time-major.
        y: (T, ...) y coordinates.

    Returns:
        ``(start_x, start_y, heading)``, each (...); zeros for T = 0.
    """
    if x.shape[0] == 0:
        zeros = x.new_zeros(x.shape[1:])
        return zeros, zeros, zeros
    if x.shape[0] > 1:
        sx = torch.nan_to_num(x[1] - x[0])
        sy = torch.nan_to_num(y[1] - y[0])
    else:
        sx, sy = torch.zeros_like(x[0]), torch.zeros_like(y[0])
    start_x = torch.nan_to_num(x[0]) - sx
    start_y = torch.nan_to_num(y[0]) - sy
    return start_x, start_y, torch.atan2(sy, sx)


def _clean_scores(scores: Tensor, score_type: str) -> Tensor:
    """Mode scores with non-finite values made harmless (no host sync).

    Logits: NaN becomes -inf (the mode is never picked, weight 0), +inf the largest
    finite value. Probabilities: NaN becomes 0, values are clamped to [0, 1].
    """
    if score_type == "logits":
        big = torch.finfo(scores.dtype).max
        return torch.nan_to_num(scores, nan=-math.inf, posinf=big, neginf=-math.inf)
    return torch.nan_to_num(scores, nan=0.0, posinf=1.0, neginf=0.0).clamp(0.0, 1.0)


def _mode_weights(scores: Tensor, score_type: str) -> Tensor:
    """(B, A, K) mode weights summing to 1 over K, or 0 where no mode is plausible.

    Logits: ``softmax``. Probabilities (independent per-mode sigmoids): normalised by
    their sum, so the best mode of VAD-style scores keeps its share. An agent whose
    logits are all -inf (or NaN), or whose probabilities are all 0, gets weight 0.
    """
    s = _clean_scores(scores, score_type)
    tiny = torch.finfo(s.dtype).tiny
    if score_type == "probabilities":
        return s / s.sum(-1, keepdim=True).clamp(min=tiny)
    ok = s > -math.inf
    top = torch.where(ok, s, torch.finfo(s.dtype).min).amax(-1, keepdim=True)
    e = torch.where(ok, torch.exp(torch.where(ok, s, top) - top), 0.0)
    return e / e.sum(-1, keepdim=True).clamp(min=tiny)


def _top1_time_major(agents: Tensor, scores: Tensor) -> tuple[Tensor, Tensor]:
    """X and y of each agent's best-scoring mode, time-major (the ``top1_modes`` op).

    Args:
        agents: (B, A, K, T, 2) multi-modal agent trajectories.
        scores: (B, A, K) cleaned mode scores (the first maximum wins, as ``argmax``).

    Returns:
        ``(x, y)``, each (T, B, 1, A), contiguous; differentiable in ``agents`` (the op's
        gradient goes to the chosen modes) when they require a gradient.
    """
    picked: Tensor = _ops.OP["top1_modes"](agents, scores)
    x, y = picked.unsqueeze(3).unbind(0)
    return x, y


def _as_forecast(
    agent_traj: Tensor | AgentForecast | PGSInputs,
    agent_size: Tensor | None,
    score_type: str,
    **tensors: Tensor | None,
) -> AgentForecast:
    """The agent arguments of the losses as one :class:`AgentForecast`.

    ``agent_traj`` may already be an ``AgentForecast`` or a ``PGSInputs``; then no other
    agent argument may be given (two sources of one tensor would be ambiguous).
    """
    if isinstance(agent_traj, (AgentForecast, PGSInputs)):
        given = [k for k, v in tensors.items() if v is not None]
        given += ["agent_size"] if agent_size is not None else []
        given += ["agent_score_type"] if score_type != "logits" else []
        if given:
            raise ValueError(
                f"`agent_traj` is a {type(agent_traj).__name__}: give the agent fields in it, "
                f"not as the arguments {given}"
            )
        return agent_traj.agents if isinstance(agent_traj, PGSInputs) else agent_traj
    if agent_size is None:
        raise ValueError("`agent_size` (B, A, 2) is required with an `agent_traj` tensor")
    return AgentForecast(
        agent_traj,
        agent_size,
        mask=tensors.get("mask"),
        scores=tensors.get("scores"),
        score_type=score_type,
        start_xy=tensors.get("start_xy"),
        start_heading=tensors.get("start_heading"),
    )


def _check_forecast(ego_traj: Tensor, agents: AgentForecast, start: EgoStart) -> bool:
    """Shape/dtype/device checks of the NTPS inputs; returns whether K is present."""
    dims = Dims()
    dims.check("ego_traj", ego_traj, "B T 2", kind="float")
    traj = check_tensor("agent_traj", agents.traj)
    multimodal = traj.dim() == 5
    dims.check("agent_traj", traj, "B A K T 2" if multimodal else "B A T 2", kind="float")
    dims.check("agent_size", agents.size, "B A 2", kind="float")
    dims.optional("agent_mask", agents.mask, "B A", kind="bool")
    check_choice("agent_score_type", agents.score_type, SCORE_TYPES)
    if agents.scores is not None and not multimodal:
        raise ValueError(
            "`agent_scores` (B, A, K) needs multi-modal `agent_traj` (B, A, K, T, 2), "
            f"got agent_traj of shape {tuple(traj.shape)}"
        )
    dims.optional("agent_scores", agents.scores, "B A K", kind="float")
    dims.optional("ego_start_xy", start.xy, "B 2", kind="float")
    dims.optional("ego_start_heading", start.heading, "B", kind="float")
    dims.optional("agent_start_xy", agents.start_xy, "B A 2", kind="float")
    dims.optional("agent_start_heading", agents.start_heading, "B A", kind="float")
    check_same_device(
        "ego_traj",
        ego_traj,
        **{f"agent_{k}": v for k, v in agents._asdict().items() if isinstance(v, Tensor)},
        ego_start_xy=start.xy,
        ego_start_heading=start.heading,
    )
    return multimodal


def _select_modes(
    agents: Tensor, scores: Tensor | None, score_type: str, agent_modes: str
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Time-major (T, B, M, A) agent x, y of the modes NTPS uses, and their weights.

    The geometry is time-major: per-agent operands broadcast over outer dims and per-step
    ego operands over the inner ones, so every elementwise kernel runs long contiguous
    inner loops. ``"top1"`` keeps one mode per agent before any geometry is built.
    """
    num_modes = agents.shape[2]
    if num_modes > 1 and agent_modes != "all" and scores is None:
        raise ValueError(
            f"agent_modes={agent_modes!r} with K = {num_modes} modes needs "
            "`agent_scores` (B, A, K); pass them or use agent_modes='all'"
        )
    if agent_modes == "top1" and num_modes > 1 and scores is not None:
        ax, ay = _top1_time_major(agents, _clean_scores(scores, score_type))
        return ax, ay, None
    weight = None
    if agent_modes == "weighted" and num_modes > 1 and scores is not None:
        weight = _mode_weights(scores, score_type).transpose(1, 2).contiguous()  # (B, K, A)
    ax = agents[..., 0].permute(3, 0, 2, 1).contiguous()  # (T, B, M, A)
    ay = agents[..., 1].permute(3, 0, 2, 1).contiguous()
    return ax, ay, weight


def _start_states(
    ax: Tensor, ay: Tensor, agents: AgentForecast, start: EgoStart, batch: int
) -> tuple[Tensor, Tensor]:
    """Agent (3, B, M, A) and ego (3, B) start states (x, y, heading), no gradient."""
    dtype, dev = ax.dtype, ax.device
    e_start = torch.zeros(3, batch, dtype=dtype, device=dev)
    if start.xy is not None:
        e_start[:2] = torch.nan_to_num(start.xy.to(dtype)).t()
    if start.heading is not None:
        e_start[2] = torch.nan_to_num(start.heading.to(dtype))
    a_start = torch.stack(_default_start(ax, ay))  # (3, B, M, A)
    if agents.start_xy is not None:
        a_start[:2] = torch.nan_to_num(agents.start_xy.to(dtype)).permute(2, 0, 1).unsqueeze(2)
    if agents.start_heading is not None:
        a_start[2] = torch.nan_to_num(agents.start_heading.to(dtype)).unsqueeze(1)
    return a_start, e_start


def _overlap_mask(
    ax: Tensor, ay: Tensor, ego: Tensor, agents: AgentForecast, a_start: Tensor,
    e_start: Tensor, asize: Tensor, esize: Tensor,
) -> Tensor:  # fmt: skip
    """(T, B, M, A) bool SAT overlap of the future ego and agent boxes (no gradient)."""
    if ax.shape[0] == 0:  # T = 0: no step, no overlap
        return torch.zeros(ax.shape, dtype=torch.bool, device=ax.device)
    ex, ey = ego[..., 0].t().contiguous(), ego[..., 1].t().contiguous()  # (T, B)
    # Headings from the raw positions: an offset touching a non-finite step is invalid,
    # so the steps after a gap keep the last good heading.
    overlap = _trajectory_overlap(
        ax, ay, ex, ey, a_start, e_start, asize.permute(2, 0, 1).contiguous(),
        esize.t().contiguous(),
    )  # fmt: skip
    real = _valid_size(agents.size)  # non-finite or absurd sizes: not an agent
    if agents.mask is not None:
        real = real & agents.mask
    return overlap & real[None, :, None]


def _ntps_terms(
    ego_traj: Tensor,
    agents: AgentForecast,
    start: EgoStart,
    cfg: _NTPSConfig,
    *,
    diagnose: bool = False,
) -> _NTPSTerms:
    """The NTPS hinge sums (Eq. 15) and overlap masks of a checked configuration.

    ``diagnose``: run the agent diagnostics when they are due (``ntps_loss``' own calls;
    ``pgs_loss`` runs its own diagnostics).
    """
    multimodal = _check_forecast(ego_traj, agents, start)
    if diagnose and _diagnostics.ntps_due():
        _diagnostics.check_once(agents=agents, ego_start=start)
    dtype = compute_dtype(ego_traj, agents.traj)
    batch = agents.size.shape[0]
    ego = ego_traj.to(dtype)
    traj, size = agents.traj.to(dtype), agents.size.to(dtype)
    scores = None if agents.scores is None else agents.scores.to(dtype)
    if cfg.detach_agents:
        traj, size = traj.detach(), size.detach()
        scores = None if scores is None else scores.detach()
    traj = traj if multimodal else traj.unsqueeze(2)  # (B, A, K, T, 2)
    ax, ay, mode_weight = _select_modes(traj, scores, agents.score_type, cfg.agent_modes)
    with torch.no_grad():
        ax_d, ay_d = ax.detach(), ay.detach()
        a_start, e_start = _start_states(ax_d, ay_d, agents, start, batch)
        esize = _size_tensor(cfg.ego_size, batch, ego)
        asize = _clean_size(size.detach())  # (B, A, 2)
        overlap = _overlap_mask(ax_d, ay_d, ego.detach(), agents, a_start, e_start, asize, esize)
        if cfg.margin is None:  # hypot: no overflow for huge (mis-decoded) sizes
            r_ego = 0.5 * torch.hypot(esize[..., 0], esize[..., 1])  # (B,)
            r_agent = 0.5 * torch.hypot(asize[..., 0], asize[..., 1])  # (B, A)
            beta = r_ego[:, None] + r_agent  # (B, A)
        else:
            beta = torch.full((batch, ax.shape[-1]), cfg.margin, dtype=dtype, device=ego.device)
    if mode_weight is None:
        mode_weight = torch.ones((), dtype=dtype, device=ego.device).expand(ax.shape[1:])
    # Eq. 15 summed over (t, mode, agent) per sample: the ntps_hinge_sum op (one C pass
    # forward and backward on CPU; the reference's ntps_hinge chain elsewhere).
    per_sample = _ops.OP["ntps_hinge_sum"](
        ax, ay, ego[..., 0].t(), ego[..., 1].t(), overlap, beta, mode_weight
    )
    collisions = overlap.any(dim=2).permute(1, 2, 0)  # (B, A, T)
    return _NTPSTerms(per_sample, collisions, torch.count_nonzero(overlap))


def ntps_loss(
    ego_traj: Tensor,
    agent_traj: Tensor | AgentForecast | PGSInputs,
    agent_size: Tensor | None = None,
    *,
    margin: float | None = None,
    ego_size: tuple[float, float] | Tensor | None = None,
    agent_modes: str = "top1",
    detach_agents: bool = True,
    agent_mask: Tensor | None = None,
    agent_scores: Tensor | None = None,
    agent_score_type: str = "logits",
    ego_start: EgoStart | None = None,
    ego_start_xy: Tensor | None = None,
    ego_start_heading: Tensor | None = None,
    agent_start_xy: Tensor | None = None,
    agent_start_heading: Tensor | None = None,
    reduction: str = "mean",
) -> Tensor:
    r"""Negative supervision of NTPS: push the ego plan away from predicted agent boxes.

    Future boxes of the ego and of every agent are built from their trajectories and
    sizes, with each step's heading from its offset to the previous point
    (:func:`pgs_supervision.sat.trajectory_boxes`). Where the ego box and an agent box
    overlap at step ``t`` (SAT, :func:`pgs_supervision.sat.box_overlap`; the mask carries
    no gradient), the step contributes the hinge of the paper's Eq. 15
    (:func:`ntps_hinge`)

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

    Mode scores: ``agent_score_type="logits"`` (softmax over K gives the probabilities)
    or ``"probabilities"`` (per-mode values in [0, 1] such as VAD's sigmoids; the
    adapters' :class:`pgs_supervision.PGSInputs` say so themselves). Scores that look
    like probabilities given as logits (every real agent's in [0, 1], or summing to 1
    over K) warn once (:mod:`pgs_supervision.diagnostics`, code ``agent_scores``, on the
    checked calls only: no host sync otherwise). Non-finite scores are never NaN in the
    result: a NaN logit is -inf (never picked, weight 0), +inf the largest float; an agent
    whose logits are all -inf (or whose probabilities are all 0) gets weight 0 under
    ``"weighted"`` and its first mode under ``"top1"``.

    Args:
        ego_traj: (B, T, 2) planned ego positions (box centres), metres.
        agent_traj: (B, A, T, 2) or (B, A, K, T, 2) predicted agent positions, or an
            :class:`pgs_supervision.AgentForecast` / :class:`pgs_supervision.PGSInputs`
            holding every agent field (then give none of the agent arguments).
        agent_size: (B, A, 2) agent (length, width); agents with a non-finite size, or
            one beyond 1 km (a decoding error, no road user), are ignored.
        margin: hinge margin ``beta`` in metres; ``None``: per pair ``R_ego + R_agent``.
        ego_size: ego (length, width), a pair or a (B, 2) / (2,) tensor; ``None``: the
            ``PGSInputs``' ego size when given one, else :data:`BENCH2DRIVE_EGO_SIZE`. A
            pair beyond 1 km raises; a tensor's non-finite or absurd rows count as 0.
        agent_modes: ``"top1"`` (highest score; the default), ``"all"`` (every mode as
            an agent) or ``"weighted"`` (hinge weighted by the mode probability).
        detach_agents: stop gradients into agent trajectories, sizes and scores.
        agent_mask: (B, A) bool real agents; non-finite agent steps are ignored too.
        agent_scores: (B, A, K) mode scores, of type ``agent_score_type``.
        agent_score_type: ``"logits"`` or ``"probabilities"``.
        ego_start: :class:`pgs_supervision.EgoStart`, the grouped form of the next two.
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
        box overlaps, there are no agents or no steps.

    Shape:
        - ego_traj: (B, T, 2); agent_traj: (B, A, T, 2) or (B, A, K, T, 2)
        - agent_size: (B, A, 2); agent_mask: (B, A); agent_scores: (B, A, K)
        - output: (B,) for ``"none"``, else ()
    """
    check_reduction(reduction)
    inputs_ego = agent_traj.ego_size if isinstance(agent_traj, PGSInputs) else None
    cfg = _ntps_config(margin, _one_ego_size(ego_size, inputs_ego), agent_modes, detach_agents)
    agents = _as_forecast(
        agent_traj,
        agent_size,
        agent_score_type,
        mask=agent_mask,
        scores=agent_scores,
        start_xy=agent_start_xy,
        start_heading=agent_start_heading,
    )
    start = _as_ego_start(ego_start, ego_start_xy, ego_start_heading)
    terms = _ntps_terms(check_tensor("ego_traj", ego_traj), agents, start, cfg, diagnose=True)
    per = terms.per_sample
    return reduce_loss(per, torch.ones_like(per), reduction)


def _one_ego_size(
    ego_size: tuple[float, float] | Tensor | None, from_inputs: tuple[float, float] | None
) -> tuple[float, float] | Tensor | None:
    """The ego size to use; raise when the argument and the ``PGSInputs`` disagree."""
    if from_inputs is None:
        return ego_size
    if ego_size is None:
        return from_inputs
    mine = _check_ego_size(ego_size)
    theirs = _check_ego_size(from_inputs)
    if isinstance(mine, Tensor) or isinstance(theirs, Tensor) or not _same_pair(mine, theirs):
        raise ValueError(
            f"`ego_size` {ego_size!r} disagrees with the inputs' ego_size {from_inputs!r}; "
            "pass one of them (ego_size=None takes the inputs')"
        )
    return mine


def _same_pair(a: tuple[float, float], b: tuple[float, float]) -> bool:
    return abs(a[0] - b[0]) <= 1e-6 and abs(a[1] - b[1]) <= 1e-6


def _as_ego_start(
    ego_start: EgoStart | None, xy: Tensor | None, heading: Tensor | None
) -> EgoStart:
    """The ego start state from the grouped or the separate arguments (not both)."""
    if ego_start is None:
        return EgoStart(xy, heading)
    if not isinstance(ego_start, EgoStart):
        raise TypeError(f"`ego_start` must be an EgoStart, got {type(ego_start).__name__}")
    if xy is not None or heading is not None:
        raise ValueError("pass either `ego_start` or `ego_start_xy`/`ego_start_heading`")
    return ego_start


class NTPSLoss(nn.Module):
    """Module form of :func:`ntps_loss` (hinge on SAT-overlapping future boxes).

    Args:
        margin: hinge margin in metres; ``None`` (default): per pair the sum of the
            two boxes' circumradii, see :func:`ntps_loss` for how to choose it.
        ego_size: ego (length, width) in metres; ``None``: the ``PGSInputs``' when the
            forward gets one, else :data:`BENCH2DRIVE_EGO_SIZE`.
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
        ego_size: tuple[float, float] | None = None,
        agent_modes: str = "top1",
        detach_agents: bool = True,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        _ntps_config(margin, ego_size, agent_modes, detach_agents)  # the function's checker
        self.margin = margin
        self.ego_size = ego_size
        self.agent_modes = agent_modes
        self.detach_agents = detach_agents
        self.reduction = check_reduction(reduction)

    def forward(
        self,
        ego_traj: Tensor,
        agent_traj: Tensor | AgentForecast | PGSInputs,
        agent_size: Tensor | None = None,
        *,
        agent_mask: Tensor | None = None,
        agent_scores: Tensor | None = None,
        agent_score_type: str = "logits",
        ego_start: EgoStart | None = None,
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
            agent_score_type=agent_score_type,
            ego_start=ego_start,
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


class _PGSConfig(NamedTuple):
    """Checked settings of :func:`pgs_loss` (one checker for the function and Module)."""

    weights: tuple[float, float, float, float]  # mtps, stps, ntps, imitation
    label_horizon: int | None
    label_terminal: int
    stps_radius: float | Tensor
    stps_mode: str
    ntps: _NTPSConfig
    mtps_normalize: str = "local"


def _pgs_config(
    w_mtps: object,
    w_stps: object,
    w_ntps: object,
    w_imitation: object,
    label_horizon: object,
    label_terminal: object,
    stps_radius: object,
    stps_mode: object,
    ntps: _NTPSConfig,
    mtps_normalize: object = "local",
) -> _PGSConfig:
    weights = (
        check_number("w_mtps", w_mtps),
        check_number("w_stps", w_stps),
        check_number("w_ntps", w_ntps),
        check_number("w_imitation", w_imitation),
    )
    horizon = None if label_horizon is None else check_int("label_horizon", label_horizon)
    terminal = check_int("label_terminal", label_terminal)
    if isinstance(stps_radius, Tensor):
        check_floating("stps_radius", stps_radius)
        radius: float | Tensor = stps_radius
    else:
        radius = check_number("stps_radius", stps_radius)
    mode = check_choice("stps_mode", stps_mode, ("point", "segment"))
    normalize = check_choice("mtps_normalize", mtps_normalize, NORMALIZATIONS)
    return _PGSConfig(weights, horizon, terminal, radius, mode, ntps, normalize)


def _pgs_targets(
    lanes: RelevantLanes | None, gt_traj: Tensor, gt_mask: Tensor | None, cfg: _PGSConfig
) -> tuple[Tensor, Snapped]:
    """The no-gradient part of :func:`pgs_loss`: target lane and STPS target.

    Without lanes every sample is ignored; without STPS the target is the expert.
    """
    batch, steps = gt_traj.shape[:2]
    dev = gt_traj.device
    if lanes is None:
        target_lane = torch.full((batch,), IGNORE_INDEX, dtype=torch.long, device=dev)
    else:
        target_lane = label_target_lane(
            lanes, gt_traj, gt_mask=gt_mask, horizon=cfg.label_horizon, terminal=cfg.label_terminal
        )
    if lanes is None or cfg.weights[1] == 0:
        dtype = compute_dtype(gt_traj)
        unsnapped = torch.zeros(batch, steps, dtype=torch.bool, device=dev)
        return target_lane, Snapped(gt_traj.detach().to(dtype), unsnapped)
    snapped = stps_targets(
        lanes, target_lane, gt_traj, cfg.stps_radius, gt_mask=gt_mask, mode=cfg.stps_mode
    )
    return target_lane, snapped


def _check_pgs_inputs(
    lane_logits: Tensor | None,
    ego_traj: Tensor,
    lanes: RelevantLanes | None,
    gt_traj: Tensor,
    gt_mask: Tensor | None,
    agents: AgentForecast | None,
    cfg: _PGSConfig,
) -> None:
    w_mtps, w_stps, w_ntps, _ = cfg.weights
    dims = Dims()
    per_slot = check_tensor("ego_traj", ego_traj).dim() == 4
    dims.check("ego_traj", ego_traj, "B 3 T 2" if per_slot else "B T 2", kind="float")
    dims.check("gt_traj", gt_traj, "B T 2", kind="float")
    dims.optional("gt_mask", gt_mask, "B T", kind="bool")
    if lane_logits is not None:
        dims.check("lane_logits", lane_logits, "B 3", kind="float")
    elif w_mtps > 0:
        raise ValueError("`lane_logits` (B, 3) is required when w_mtps > 0")
    if lanes is not None:
        if not isinstance(lanes, RelevantLanes):
            raise TypeError(f"`lanes` must be RelevantLanes, got {type(lanes).__name__}")
        dims.check("lanes.valid", lanes.valid, "B 3", kind="bool")
    elif w_mtps > 0 or w_stps > 0:
        raise ValueError("`lanes` (RelevantLanes) is required when w_mtps > 0 or w_stps > 0")
    if w_ntps > 0 and agents is None:
        raise ValueError(
            "`agent_traj` and `agent_size` are required when w_ntps > 0 "
            "(pass tensors with A = 0 for scenes without agents)"
        )
    check_same_device("ego_traj", ego_traj, gt_traj=gt_traj, lane_logits=lane_logits)


def _supervised_plan(ego_traj: Tensor, target_lane: Tensor) -> Tensor:
    """(B, T, 2): the target slot's trajectory (CURRENT's for ignored samples)."""
    if ego_traj.dim() == 3:
        return ego_traj
    batch, _, steps, _ = ego_traj.shape
    ignored = (target_lane < 0) | (target_lane >= NUM_SLOTS)
    slot = torch.where(ignored, torch.full_like(target_lane, LaneSlot.CURRENT), target_lane)
    return ego_traj.gather(1, slot[:, None, None, None].expand(batch, 1, steps, 2)).squeeze(1)


def _unpack_inputs(
    ego_traj: Tensor | PGSInputs,
    gt_traj: Tensor | None,
    gt_mask: Tensor | None,
    agents: AgentForecast | None,
    ego_start: EgoStart,
) -> tuple[Tensor, Tensor, Tensor | None, AgentForecast | None, EgoStart]:
    """``(ego_traj, gt_traj, gt_mask, agents, ego_start)`` from a ``PGSInputs`` or as given."""
    if not isinstance(ego_traj, PGSInputs):
        if gt_traj is None:
            raise ValueError("`gt_traj` (B, T, 2) is required with an `ego_traj` tensor")
        return ego_traj, gt_traj, gt_mask, agents, ego_start
    given = [
        name
        for name, v in (("gt_traj", gt_traj), ("gt_mask", gt_mask), ("agents", agents))
        if v is not None
    ]
    if given or ego_start != EgoStart():
        raise ValueError(
            f"`ego_traj` is a PGSInputs: do not also pass {given or ['ego_start']}, "
            "they are read from it"
        )
    if ego_traj.gt_traj is None:
        raise ValueError("the PGSInputs has no expert trajectory (`gt_traj` is None)")
    return ego_traj.ego_traj, ego_traj.gt_traj, ego_traj.gt_mask, ego_traj.agents, EgoStart()


def pgs_loss(
    lane_logits: Tensor | None,
    ego_traj: Tensor | PGSInputs,
    lanes: RelevantLanes | None,
    gt_traj: Tensor | None = None,
    *,
    gt_mask: Tensor | None = None,
    agent_traj: Tensor | AgentForecast | None = None,
    agent_size: Tensor | None = None,
    agent_mask: Tensor | None = None,
    agent_scores: Tensor | None = None,
    agent_score_type: str = "logits",
    ego_start: EgoStart | None = None,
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
    ego_size: tuple[float, float] | Tensor | None = None,
    agent_modes: str = "top1",
    detach_agents: bool = True,
    mtps_normalize: str = "local",
) -> PGSLossOutput:
    """The PGS part of the paper's objective ``L'_total`` (Eq. 16), with its labels.

    ``total = w_mtps * MTPS + w_stps * STPS + w_ntps * NTPS + w_imitation * L1(plan, gt)``
    (MTPS Eq. 11, STPS Eq. 14, NTPS Eq. 15). The labels are built here from the
    :class:`pgs_supervision.RelevantLanes` the planner used in its forward pass: the
    target lane (:func:`pgs_supervision.label_target_lane`) and the STPS target
    (:func:`pgs_supervision.stps_targets`). With per-slot ego trajectories (B, 3, T, 2),
    the target slot's trajectory is the supervised ``plan``; ignored samples (no target
    lane) supervise the CURRENT slot with the un-snapped expert trajectory. A term whose
    weight is 0 is not computed at all (its entry is a constant 0 outside the graph), so
    the paper's ablations are weight settings:

    | variant    | w_mtps | w_stps | w_ntps | w_imitation |
    |------------|--------|--------|--------|-------------|
    | Base       | 0      | 0      | 0      | 1           |
    | +STPS      | 0      | 0.3    | 0      | 1           |
    | +STPS+MTPS | 1      | 0.3    | 0      | 1           |
    | All        | 1      | 0.3    | 1      | 1           |
    | NTPS only  | 0      | 0      | 1      | 1           |
    | self       | 1      | 0.3    | 1      | 0           |

    The first call (and every N-th, see :mod:`pgs_supervision.diagnostics`) checks the
    inputs for frame, unit and padding mistakes and warns once per finding.

    Args:
        lane_logits: (B, 3) slot scores; may be ``None`` when ``w_mtps == 0``.
        ego_traj: (B, 3, T, 2) per-slot or (B, T, 2) single planned trajectory, or an
            adapter's :class:`pgs_supervision.PGSInputs` (then the expert trajectory,
            agents, ego start and ego size come from it: pass none of them).
        lanes: the planner's relevant lanes; may be ``None`` when ``w_mtps`` and
            ``w_stps`` are 0 (then no target lane is computed).
        gt_traj: (B, T, 2) expert trajectory.
        gt_mask: (B, T) bool valid expert steps.
        agent_traj: (B, A, T, 2) or (B, A, K, T, 2) predicted agent motion, or an
            :class:`pgs_supervision.AgentForecast` (needed when ``w_ntps > 0``).
        agent_size: (B, A, 2) agent (length, width).
        agent_mask: (B, A) bool real agents.
        agent_scores: (B, A, K) agent mode scores, of type ``agent_score_type``.
        agent_score_type: ``"logits"`` or ``"probabilities"``, see :func:`ntps_loss`.
        ego_start: :class:`pgs_supervision.EgoStart`, the grouped form of the next two.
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
            :func:`pgs_supervision.snap_to_centerline`.
        ntps_margin: NTPS hinge margin, see :func:`ntps_loss`.
        ego_size: ego (length, width) in metres; ``None``: the ``PGSInputs``' when given
            one, else :data:`BENCH2DRIVE_EGO_SIZE`. A value that disagrees with the
            ``PGSInputs``' raises.
        agent_modes: ``"top1" | "all" | "weighted"``, see :func:`ntps_loss`.
        detach_agents: stop NTPS gradients into agent predictions.
        mtps_normalize: ``"local"`` or ``"global"``, the MTPS mean's normalisation under
            DDP (see :func:`mtps_loss`: ``"global"`` all-reduces its weight sum, so
            DDP's gradient is that of the global batch).

    Returns:
        :class:`PGSLossOutput`.

    Shape:
        - lane_logits: (B, 3); ego_traj: (B, 3, T, 2) or (B, T, 2); gt_traj: (B, T, 2)
        - agent_traj: (B, A, T, 2) or (B, A, K, T, 2); agent_size: (B, A, 2)
        - output total/mtps/stps/ntps/imitation: (); target_lane: (B,);
          stps_target, plan: (B, T, 2); collisions: (B, A, T)
    """
    from_inputs = ego_traj.ego_size if isinstance(ego_traj, PGSInputs) else None
    ego_size = _one_ego_size(ego_size, from_inputs)
    ntps_cfg = _ntps_config(ntps_margin, ego_size, agent_modes, detach_agents, "ntps_margin")
    cfg = _pgs_config(
        w_mtps, w_stps, w_ntps, w_imitation, label_horizon, label_terminal, stps_radius,
        stps_mode, ntps_cfg, mtps_normalize,
    )  # fmt: skip
    _check_class_weights(class_weights, NUM_SLOTS)
    agents = None
    if agent_traj is not None:
        agents = _as_forecast(
            agent_traj, agent_size, agent_score_type, mask=agent_mask, scores=agent_scores,
            start_xy=agent_start_xy, start_heading=agent_start_heading,
        )  # fmt: skip
    start = _as_ego_start(ego_start, ego_start_xy, ego_start_heading)
    ego, gt, mask, agents, start = _unpack_inputs(ego_traj, gt_traj, gt_mask, agents, start)
    return _pgs_terms(lane_logits, ego, lanes, gt, mask, agents, start, class_weights, cfg)


def _pgs_terms(
    lane_logits: Tensor | None,
    ego_traj: Tensor,
    lanes: RelevantLanes | None,
    gt_traj: Tensor,
    gt_mask: Tensor | None,
    agents: AgentForecast | None,
    start: EgoStart,
    class_weights: Tensor | None,
    cfg: _PGSConfig,
) -> PGSLossOutput:
    """:func:`pgs_loss` on unpacked, checked settings."""
    _check_pgs_inputs(lane_logits, ego_traj, lanes, gt_traj, gt_mask, agents, cfg)
    w_mtps, w_stps, w_ntps, w_imitation = cfg.weights
    if _diagnostics.due():
        _diagnostics.check_once(
            lanes=lanes, gt_traj=gt_traj, gt_mask=gt_mask, agents=agents, ego_start=start
        )
    dtype = compute_dtype(ego_traj, gt_traj)
    batch, steps = gt_traj.shape[:2]
    dev = ego_traj.device
    zero = torch.zeros((), dtype=dtype, device=dev)
    target_lane, target = _pgs_targets(lanes, gt_traj, gt_mask, cfg)
    plan = _supervised_plan(ego_traj, target_lane)
    mtps = zero
    if w_mtps > 0 and lane_logits is not None and lanes is not None:
        mtps = mtps_loss(
            lane_logits, target_lane, lanes.valid, class_weights=class_weights,
            normalize=cfg.mtps_normalize,
        )  # fmt: skip
    stps = stps_loss(plan, target.points, gt_mask) if w_stps > 0 else zero
    imitation = stps_loss(plan, gt_traj, gt_mask) if w_imitation > 0 else zero
    num_agents = 0 if agents is None else agents.size.shape[1]
    ntps = zero
    collisions = torch.zeros(batch, num_agents, steps, dtype=torch.bool, device=dev)
    num_collisions = torch.zeros((), dtype=torch.long, device=dev)
    if w_ntps > 0 and agents is not None:
        terms = _ntps_terms(plan, agents, start, cfg.ntps)
        ntps = reduce_loss(terms.per_sample, torch.ones_like(terms.per_sample), "mean")
        collisions, num_collisions = terms.collisions, terms.num_pairs
    total = zero
    for weight, term in ((w_mtps, mtps), (w_stps, stps), (w_ntps, ntps), (w_imitation, imitation)):
        if weight > 0:
            total = total + weight * term
    ignored = (target_lane < 0) | (target_lane >= NUM_SLOTS)
    return PGSLossOutput(
        total, mtps, stps, ntps, imitation, target_lane, target.points, target.snapped, plan,
        collisions, num_collisions, ignored.sum(),
    )  # fmt: skip


class PGSLoss(nn.Module):
    """The combined PGS objective; Module form of :func:`pgs_loss`.

    It only stores the settings (checked by the function's checker) and delegates.

    Args:
        w_mtps: weight of MTPS (paper 1.0).
        w_stps: weight of STPS (paper 0.3).
        w_ntps: weight of NTPS (paper 1.0).
        w_imitation: weight of the imitation L1 (default 0: PGS terms only; set 1.0 to
            add the usual imitation loss here rather than in your planner).
        class_weights: (3,) MTPS class weights, a registered buffer; must be finite and
            non-negative with a positive sum (checked here, once).
        label_horizon: expert steps used for the target-lane label (paper: 2 s).
        label_terminal: last kept points averaged for the label.
        stps_radius: STPS snapping radius in metres (default half a 3.5 m lane).
        stps_mode: ``"point"`` (paper) or ``"segment"``.
        ntps_margin: NTPS hinge margin (``None``: per-pair sum of circumradii).
        ego_size: ego (length, width) in metres; ``None`` (default): the ``PGSInputs``'
            when the forward gets one, else Bench2Drive's.
        agent_modes: ``"top1" | "all" | "weighted"``.
        detach_agents: stop NTPS gradients into agent predictions.
        mtps_normalize: ``"local"`` or ``"global"`` (under DDP, see :func:`mtps_loss`).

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
        ego_size: tuple[float, float] | None = None,
        agent_modes: str = "top1",
        detach_agents: bool = True,
        mtps_normalize: str = "local",
    ) -> None:
        super().__init__()
        ntps = _ntps_config(ntps_margin, ego_size, agent_modes, detach_agents, "ntps_margin")
        _pgs_config(
            w_mtps, w_stps, w_ntps, w_imitation, label_horizon, label_terminal, stps_radius,
            stps_mode, ntps, mtps_normalize,
        )  # fmt: skip
        self.mtps_normalize = mtps_normalize
        self.w_mtps, self.w_stps = w_mtps, w_stps
        self.w_ntps, self.w_imitation = w_ntps, w_imitation
        self.register_buffer("class_weights", _class_weight_buffer(class_weights))
        self.label_horizon, self.label_terminal = label_horizon, label_terminal
        self.stps_radius, self.stps_mode = stps_radius, stps_mode
        self.ntps_margin, self.ego_size = ntps_margin, ego_size
        self.agent_modes, self.detach_agents = agent_modes, detach_agents

    def forward(
        self,
        lane_logits: Tensor | None,
        ego_traj: Tensor | PGSInputs,
        lanes: RelevantLanes | None,
        gt_traj: Tensor | None = None,
        *,
        gt_mask: Tensor | None = None,
        agent_traj: Tensor | AgentForecast | None = None,
        agent_size: Tensor | None = None,
        agent_mask: Tensor | None = None,
        agent_scores: Tensor | None = None,
        agent_score_type: str = "logits",
        ego_start: EgoStart | None = None,
        ego_start_xy: Tensor | None = None,
        ego_start_heading: Tensor | None = None,
        agent_start_xy: Tensor | None = None,
        agent_start_heading: Tensor | None = None,
    ) -> PGSLossOutput:
        """See :func:`pgs_loss` (the settings are the Module's)."""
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
            agent_score_type=agent_score_type,
            ego_start=ego_start,
            ego_start_xy=ego_start_xy,
            ego_start_heading=ego_start_heading,
            agent_start_xy=agent_start_xy,
            agent_start_heading=agent_start_heading,
            w_mtps=self.w_mtps,
            w_stps=self.w_stps,
            w_ntps=self.w_ntps,
            w_imitation=self.w_imitation,
            class_weights=self.class_weights,
            label_horizon=self.label_horizon,
            label_terminal=self.label_terminal,
            stps_radius=self.stps_radius,
            stps_mode=self.stps_mode,
            ntps_margin=self.ntps_margin,
            ego_size=self.ego_size,
            agent_modes=self.agent_modes,
            detach_agents=self.detach_agents,
            mtps_normalize=self.mtps_normalize,
        )

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        # Checkpoints of 0.1.0 held the weights in a ``mtps`` sub-module.
        old = prefix + "mtps.class_weights"
        if old in state_dict:
            state_dict[prefix + "class_weights"] = state_dict.pop(old)
        super()._load_from_state_dict(state_dict, prefix, *args)

    def extra_repr(self) -> str:
        """Hyper-parameters shown in ``repr``."""
        cw = self.class_weights
        w = None if cw is None else [round(v, 3) for v in cw.tolist()]
        return (
            f"w_mtps={self.w_mtps}, w_stps={self.w_stps}, w_ntps={self.w_ntps}, "
            f"w_imitation={self.w_imitation}, class_weights={w}, "
            f"label_horizon={self.label_horizon}, label_terminal={self.label_terminal}, "
            f"stps_radius={self.stps_radius}, stps_mode={self.stps_mode!r}, "
            f"ntps_margin={self.ntps_margin}, ego_size={self.ego_size}, "
            f"agent_modes={self.agent_modes!r}, detach_agents={self.detach_agents}, "
            f"mtps_normalize={self.mtps_normalize!r}"
        )


# pdoc resolves the generated ``__new__``'s string annotations in the module it names;
# namedtuple names a synthetic one, where ``Tensor`` is undefined.
for _cls in (PGSLossOutput,):
    _cls.__new__.__module__ = __name__
