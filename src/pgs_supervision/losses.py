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

import torch
from torch import Tensor, nn

from ._validation import (
    Dims,
    check_bool,
    check_floating,
    check_index,
    check_reduction,
    check_same_device,
    compute_dtype,
    reduce_loss,
)
from .targets import IGNORE_INDEX, NUM_SLOTS

__all__ = [
    "MTPSLoss",
    "STPSLoss",
    "mtps_loss",
    "stps_loss",
]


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
    dims.check("logits", logits, "B C")
    check_floating("logits", logits)
    dims.check("target", target, "B")
    check_index("target", target)
    if valid is not None:
        dims.check("valid", valid, "B C")
        check_bool("valid", valid)
    _check_class_weights(class_weights, logits.shape[1])
    check_same_device(
        "logits", logits, target=target, valid=valid, class_weights=class_weights
    )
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
        w = None if self.class_weights is None else [round(v, 3) for v in self.class_weights.tolist()]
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
    if mask is not None:
        dims.check("mask", mask, "B T")
        check_bool("mask", mask)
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
        return f"reduction={self.reduction!r}"
