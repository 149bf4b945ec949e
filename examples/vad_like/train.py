r"""Train the VAD-like planner with one of the PGS ablation variants (paper Table 3).

Examples::

    python -m examples.vad_like.train --variant all --train-seeds 24 --val-seeds 6 \
        --epochs 10 --out outputs/runs
    torchrun --nproc_per_node=2 -m examples.vad_like.train --variant base --train-seeds 24
    python -m examples.vad_like.train --variant stps --synthetic 256 --epochs 1   # smoke

Variants (all also train the agent motion head, winner-takes-all L1 + mode CE):

=============  =========  ======  ======  ======  =========  ==========================
variant        ego head   w_MTPS  w_STPS  w_NTPS  w_imitation  note
=============  =========  ======  ======  ======  =========  ==========================
base           single     0       0       0       1
stps           single     0       0.3     0       1
stps_mtps      topology   1       0.3     0       1
all            topology   1       0.3     1       1
ntps           single     0       0       1       1
self           topology   1       0.3     1       0
stps_mtps_unw  topology   1       0.3     0       1          control: MTPS unweighted CE
topo_imit      topology   0       0       0       1          control: slot by WTA
base_w         single     0       0       0       1          control: sample weights
=============  =========  ======  ======  ======  =========  ==========================

Controls (they tell perception-guided supervision from class rebalancing):

* ``stps_mtps_unw``: ``stps_mtps`` with plain (unweighted) cross-entropy for MTPS;
* ``topo_imit``: the topology head trained by imitation alone, no perception-guided
  label: winner-takes-all over the slots (the slot whose trajectory is nearest the expert
  future, L1, is imitated and is the class of an unweighted cross-entropy on the slot
  scores, MultiPath-style);
* ``base_w``: ``base`` with every sample's imitation loss weighted by the inverse
  frequency of its target-lane class (the MTPS class weights, used as sample weights).
  With the class-balanced sampler (``balance``, the study's common rule) the classes are
  already balanced in the epoch, so this control then tests the *extra* weighting that
  MTPS's weighted cross-entropy carries on top of the sampler, without a PGS term.

Training runs for at most ``epochs`` epochs and stops early when the validation loss
(the variant's own training loss on the validation set) has not improved for
``patience`` epochs (an improvement is a drop by more than ``min_delta`` times the best
loss so far); the best epoch's weights are kept (one rule for every variant).
``label`` names the expert future every loss and the validation loss train on:
``ego_future`` (the logged, noisy expert, the default), ``ego_future_clean`` (the logged
future with the commanded noise offset subtracted) or ``ego_future_expert`` (the clean
expert's own future from each state, a branch rollout of the simulator: DART, clean labels
on states that hold the noisy expert's deviations; data generated with ``relabel=True``);
the target-lane labels of the sampler and of MTPS come from the same trajectory.
``oversample`` repeats the decision frames (``sample["decision"]``: a lane change or a
lane-id change within the horizon) that many times per epoch. ``balance`` (``> 0``) makes
the epoch a class-balanced draw instead (:func:`balanced_indices`): as many samples as the
epoch above, drawn with replacement, each with probability ``(1 - balance) / n +
balance / (3 n_c)`` where ``n_c`` is the number of training samples of its target-lane
class (CURRENT / LEFT / RIGHT, the MTPS label; samples without a label count as CURRENT),
redrawn every epoch. It is a data rule, the same for every variant: it does not change
any loss, and the MTPS class weights are still the inverse frequencies of the training
set's labels.

STPS and MTPS use the model's perceived centerlines (the relevant lanes of its forward
pass); NTPS the model's own agent predictions, detached by the loss. Class weights of
MTPS are the inverse frequencies of the target-lane labels of the training set
(:class:`pgs_supervision.LaneClassCounter`, summed over ranks under DDP).

Under ``torchrun`` the script runs DDP with the gloo backend (CPU) and a
``DistributedSampler``; rank 0 writes the checkpoint and the JSONL log.
"""

from __future__ import annotations

import argparse
import copy
import gc
import json
import math
import os
import random
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Subset
from tqdm.auto import tqdm

from pgs_supervision import LaneClassCounter, PGSLoss, label_target_lane, stps_loss

from .data import simulate_split
from .evaluate import EvalResult, predicted_lane
from .model import (
    PlannerConfig,
    PlannerOutput,
    VADLikePlanner,
    agent_motion_loss,
    load_checkpoint,
    model_inputs,
    relevant_lanes,
    synthetic_batch,
)
from .samples import load_data
from .worlds import WORLDS

__all__ = [
    "LABELS",
    "VARIANTS",
    "TrainConfig",
    "Variant",
    "balanced_indices",
    "build_loss",
    "compute_losses",
    "count_lane_classes",
    "load_checkpoint",
    "load_data",
    "main",
    "make_loader",
    "sample_lane_labels",
    "simulate_split",
    "train",
    "with_label",
]

#: Steps of the first 2 s of the expert trajectory at 2 Hz: the paper's label horizon.
LABEL_HORIZON = 4


@dataclass(frozen=True)
class Variant:
    """One row of the paper's ablation (Table 3): ego head and PGS loss weights."""

    head: str
    w_mtps: float
    w_stps: float
    w_ntps: float
    w_imitation: float
    description: str
    class_weights: bool = True
    sample_weights: bool = False
    slot_rule: str = "target"


VARIANTS: dict[str, Variant] = {
    "base": Variant("single", 0.0, 0.0, 0.0, 1.0, "PGS_Base: imitation only"),
    "stps": Variant("single", 0.0, 0.3, 0.0, 1.0, "Base + STPS"),
    "stps_mtps": Variant("topology", 1.0, 0.3, 0.0, 1.0, "Base + STPS + MTPS (topology head)"),
    "all": Variant("topology", 1.0, 0.3, 1.0, 1.0, "PGS_All: + NTPS"),
    "ntps": Variant("single", 0.0, 0.0, 1.0, 1.0, "PGS_NTPS: imitation + NTPS"),
    "self": Variant("topology", 1.0, 0.3, 1.0, 0.0, "PGS_self: PGS without imitation"),
    "stps_mtps_unw": Variant(
        "topology", 1.0, 0.3, 0.0, 1.0, "control: +STPS+MTPS, unweighted CE", class_weights=False
    ),
    "all_unw": Variant(
        "topology", 1.0, 0.3, 1.0, 1.0, "control: PGS_All, unweighted CE", class_weights=False
    ),
    "topo_imit": Variant(
        "topology", 0.0, 0.0, 0.0, 1.0, "control: topology head, imitation only", slot_rule="wta"
    ),
    "base_w": Variant(
        "single",
        0.0,
        0.0,
        0.0,
        1.0,
        "control: Base, inverse-frequency weights",
        sample_weights=True,
    ),
}


@dataclass
class TrainConfig:
    """Everything a training run depends on (saved in the checkpoint)."""

    variant: str = "all"
    epochs: int = 8
    batch_size: int = 64
    lr: float = 4e-4
    weight_decay: float = 0.01
    grad_clip: float = 5.0
    seed: int = 0
    w_agent: float = 1.0
    stps_radius: float = 1.75
    ntps_margin: float | None = None
    max_steps: int | None = None
    patience: int | None = None
    oversample: int = 1
    balance: float = 0.0
    min_delta: float = 0.0
    label: str = "ego_future"
    out: str = "outputs/runs"
    run_name: str | None = None
    progress: bool = True
    model: dict[str, Any] = field(default_factory=dict)

    def variant_spec(self) -> Variant:
        """The :class:`Variant` of this run."""
        if self.variant not in VARIANTS:
            raise ValueError(f"`variant` must be one of {tuple(VARIANTS)}, got {self.variant!r}")
        return VARIANTS[self.variant]

    def planner_config(self) -> PlannerConfig:
        """The model configuration: the variant's head plus overrides in ``model``."""
        return PlannerConfig.from_dict({**self.model, "head": self.variant_spec().head})


# --------------------------------------------------------------------------- data

#: The expert futures a run can train on (:attr:`TrainConfig.label`).
LABELS = ("ego_future", "ego_future_clean", "ego_future_expert")


def with_label(data: Mapping[str, Tensor], label: str) -> Mapping[str, Tensor]:
    """``data`` with ``label``'s trajectories as ``ego_future`` (what the losses read).

    Args:
        data: stacked samples (:mod:`examples.vad_like.samples` keys).
        label: one of :data:`LABELS`.

    Returns:
        ``data`` itself for ``"ego_future"``, else a shallow copy whose ``ego_future`` is
        ``data[label]`` (the tensors are shared, nothing is copied).

    Raises:
        ValueError: ``label`` is not one of :data:`LABELS`, or ``data`` lacks it.
    """
    if label not in LABELS:
        raise ValueError(f"`label` must be one of {LABELS}, got {label!r}")
    if label == "ego_future":
        return data
    if label not in data:
        raise ValueError(f"`label` is {label!r} but the data has no such key: {sorted(data)}")
    if data[label].shape != data["ego_future"].shape:
        raise ValueError(
            f"`label` {label!r} has shape {tuple(data[label].shape)}, `ego_future` "
            f"{tuple(data['ego_future'].shape)}"
        )
    return {**data, "ego_future": data[label]}


class _IndexDataset(Dataset[int]):
    """Indices into a dict of stacked tensors; batches are gathered in one go.

    ``size`` is the number of samples, or a sequence of sample indices (repeats allowed:
    oversampling).
    """

    def __init__(self, size: int | Sequence[int]) -> None:
        self.indices = list(range(size)) if isinstance(size, int) else [int(i) for i in size]
        self.size = len(self.indices)

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index: int) -> int:
        return self.indices[index]


_AGENT_KEYS = ("agent_states", "agent_mask", "agent_future", "agent_future_mask")
_LANE_KEYS = ("centerlines", "lane_mask", "point_mask")


def trim_padding(batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """Drops agent and lane slots that are padding in every sample of the batch.

    Slots are filled nearest first, but the cut is at the last slot valid in any sample,
    so no valid slot is lost whatever the order; the planner masks padding, so its
    outputs on the valid slots do not change (``tests/examples`` checks this).
    """
    out = dict(batch)
    for keys, mask_key in ((_AGENT_KEYS, "agent_mask"), (_LANE_KEYS, "lane_mask")):
        mask = batch.get(mask_key)
        if mask is None or mask.dim() != 2:
            continue
        used = torch.nonzero(mask.any(0))
        keep = int(used[-1]) + 1 if len(used) else 1
        if keep < mask.shape[1]:
            for k in keys:
                if k in out:
                    out[k] = out[k][:, :keep]
    return out


class _Gather:
    """Collate a list of indices into a batch dict (picklable for worker processes)."""

    def __init__(self, data: Mapping[str, Tensor], trim: bool = False) -> None:
        self.data = data
        self.trim = trim

    def __call__(self, indices: Sequence[int]) -> dict[str, Tensor]:
        idx = torch.as_tensor(list(indices), dtype=torch.long)
        batch = {k: v[idx] for k, v in self.data.items()}
        return trim_padding(batch) if self.trim else batch


def dataset_size(data: Mapping[str, Tensor]) -> int:
    """Number of samples of a dict of stacked tensors."""
    return int(data["centerlines"].shape[0])


def make_loader(
    data: Mapping[str, Tensor],
    batch_size: int,
    *,
    shuffle: bool,
    seed: int = 0,
    distributed: bool = False,
    drop_last: bool = False,
    indices: Sequence[int] | None = None,
    trim: bool = True,
) -> DataLoader[int]:
    """A DataLoader over a dict of stacked tensors (a DistributedSampler under DDP).

    ``indices``: the samples of an epoch (repeats oversample; default: each once);
    ``trim``: drop all-padding agent/lane slots per batch (:func:`trim_padding`).
    """
    ds = _IndexDataset(dataset_size(data) if indices is None else indices)
    sampler: DistributedSampler[int] | None = None
    if distributed:
        sampler = DistributedSampler(ds, shuffle=shuffle, seed=seed, drop_last=drop_last)
    generator = torch.Generator().manual_seed(seed)
    return DataLoader(
        ds,
        batch_size=batch_size,
        shuffle=shuffle and sampler is None,
        sampler=sampler,
        collate_fn=_Gather(data, trim=trim),
        drop_last=drop_last,
        generator=generator,
    )


def oversampled_indices(data: Mapping[str, Tensor], factor: int) -> list[int]:
    """Every sample once, the decision frames (``data["decision"]``) ``factor`` times."""
    n = dataset_size(data)
    if factor <= 1 or "decision" not in data:
        return list(range(n))
    decision = torch.nonzero(data["decision"].bool()).flatten().tolist()
    return list(range(n)) + decision * (factor - 1)


def balanced_indices(
    base: Sequence[int], labels: Tensor, balance: float, generator: torch.Generator
) -> list[int]:
    """One epoch of a class-balanced draw (with replacement) over ``base``'s samples.

    Args:
        base: the epoch's sample indices (repeats allowed, e.g. :func:`oversampled_indices`);
            as many are drawn.
        labels: (N,) target-lane label of every sample (0 CURRENT, 1 LEFT, 2 RIGHT,
            negative: no label, counted as CURRENT).
        balance: mix of the balanced part, in [0, 1] (0: each entry of ``base`` alike, 1:
            every present class a third of the epoch).
        generator: the draw's random generator (seed it per run and epoch).

    Returns:
        ``len(base)`` sample indices in random order.
    """
    if not 0.0 <= balance <= 1.0:
        raise ValueError(f"`balance` must be in [0, 1], got {balance}")
    idx = torch.as_tensor(list(base), dtype=torch.long)
    if len(idx) == 0:
        return []
    cls = labels.long()[idx].clamp(min=0)
    counts = torch.bincount(cls, minlength=3).to(torch.float64)
    present = int((counts > 0).sum())
    p = (1.0 - balance) / len(idx) + balance / (present * counts[cls])
    draw = torch.multinomial(p, len(idx), replacement=True, generator=generator)
    return idx[draw].tolist()


@torch.no_grad()
def sample_lane_labels(
    data: Mapping[str, Tensor], *, default_lane_width: float = 3.5, batch_size: int = 512
) -> Tensor:
    """(N,) target-lane label of every sample, as the loss computes it (IGNORE: -100)."""
    out = []
    n = dataset_size(data)
    for start in range(0, n, batch_size):
        batch = {k: v[start : start + batch_size] for k, v in data.items()}
        out.append(_batch_lane_labels(batch, default_lane_width))
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.long)


def _batch_lane_labels(batch: Mapping[str, Tensor], default_lane_width: float) -> Tensor:
    """(B,) target-lane labels of a batch, computed as the loss computes them.

    Relevant lanes of the perceived centerlines; the slot nearest the end of the first
    2 s of the expert trajectory.
    """
    lanes = relevant_lanes(
        batch["centerlines"],
        batch["lane_mask"],
        batch["point_mask"],
        batch["ego_state"],
        default_lane_width=default_lane_width,
    )
    return label_target_lane(
        lanes, batch["ego_future"], gt_mask=batch["ego_future_mask"], horizon=LABEL_HORIZON
    )


# --------------------------------------------------------------------------- losses


def build_loss(
    variant: Variant,
    cfg: TrainConfig,
    class_weights: Tensor | None,
    ego_size: tuple[float, float] = (5.0, 2.0),
) -> PGSLoss:
    """The :class:`pgs_supervision.PGSLoss` of a variant.

    Args:
        variant: the ablation row (loss weights).
        cfg: the run's configuration (STPS radius, NTPS margin).
        class_weights: (3,) MTPS class weights, or ``None``.
        ego_size: ego (length, width) in metres for the NTPS boxes.
    """
    return PGSLoss(
        w_mtps=variant.w_mtps,
        w_stps=variant.w_stps,
        w_ntps=variant.w_ntps,
        w_imitation=variant.w_imitation,
        class_weights=class_weights,
        label_horizon=LABEL_HORIZON,
        stps_radius=cfg.stps_radius,
        ntps_margin=cfg.ntps_margin,
        ego_size=ego_size,
    )


def wta_slot(ego_modes: Tensor, valid: Tensor, gt: Tensor, gt_mask: Tensor) -> Tensor:
    """Winner-takes-all slot: the valid slot whose trajectory is nearest the expert (L1).

    Args:
        ego_modes: (B, 3, T, 2) per-slot trajectories.
        valid: (B, 3) bool valid slots (CURRENT where none is valid).
        gt: (B, T, 2) expert future.
        gt_mask: (B, T) bool valid steps.

    Returns:
        (B,) long slot index.
    """
    err = ((ego_modes - gt[:, None]).abs().sum(-1) * gt_mask[:, None].to(ego_modes.dtype)).sum(-1)
    err = err.detach().masked_fill(~valid, float("inf"))
    best = err.argmin(dim=1)
    return torch.where(valid.any(1), best, torch.zeros_like(best))


def weighted_imitation(
    plan: Tensor, gt: Tensor, gt_mask: Tensor, target_lane: Tensor, class_weights: Tensor
) -> Tensor:
    """Imitation L1 with per-sample weights ``class_weights[target_lane]`` (1 if ignored).

    ``sum_b w_b sum_t ||plan_bt - gt_bt||_1 / sum_b w_b n_b`` with ``n_b`` the valid steps:
    the :func:`pgs_supervision.stps_loss` mean with every sample counted ``w_b`` times.
    """
    per_step = stps_loss(plan, gt, gt_mask, reduction="none")
    ok = (target_lane >= 0) & (target_lane < class_weights.numel())
    w = torch.where(
        ok,
        class_weights.to(plan.dtype)[target_lane.clamp(0, class_weights.numel() - 1)],
        torch.ones_like(target_lane, dtype=plan.dtype),
    )
    steps = gt_mask.to(plan.dtype)
    return (per_step * w[:, None]).sum() / (steps * w[:, None]).sum().clamp(min=1e-9)


def compute_losses(
    out: PlannerOutput,
    batch: Mapping[str, Tensor],
    loss_fn: PGSLoss,
    *,
    w_agent: float = 1.0,
    variant: Variant | None = None,
    sample_weights: Tensor | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Total training loss of one batch and its named parts (detached).

    The ego part is :class:`pgs_supervision.PGSLoss` on the model's outputs (per-slot
    trajectories for the topology head, the single trajectory otherwise), the agent part
    the winner-takes-all motion loss. ``variant`` switches on the controls' rules: a
    winner-takes-all slot (``slot_rule == "wta"``: the nearest slot's trajectory goes to
    the loss as a single plan, plus an unweighted cross-entropy of the slot scores to it)
    and per-sample weights of the imitation term (``sample_weights``: the (3,) class
    weights, used when ``variant.sample_weights``).
    """
    multi = out.ego_modes.shape[1] > 1
    agent_states = batch["agent_states"]
    wta = variant is not None and variant.slot_rule == "wta" and multi
    slot_ce = out.ego_traj.new_zeros(())
    ego_in = out.ego_modes if multi else out.ego_traj
    if wta:
        slot = wta_slot(
            out.ego_modes, out.lanes.valid, batch["ego_future"], batch["ego_future_mask"]
        )
        t = out.ego_modes.shape[2]
        ego_in = out.ego_modes.gather(1, slot[:, None, None, None].expand(-1, 1, t, 2))[:, 0]
        has = out.lanes.valid.any(1)
        if bool(has.any()):
            slot_ce = nn.functional.cross_entropy(out.lane_logits[has], slot[has])
    pgs = loss_fn(
        out.lane_logits,
        ego_in,
        out.lanes,
        batch["ego_future"],
        gt_mask=batch["ego_future_mask"],
        agent_traj=out.agent_traj,
        agent_size=agent_states[..., 3:5],
        agent_mask=batch["agent_mask"],
        agent_scores=out.agent_logits,
        agent_start_xy=agent_states[..., :2],
        agent_start_heading=agent_states[..., 2],
    )
    motion = agent_motion_loss(
        out.agent_traj,
        out.agent_logits,
        batch["agent_future"],
        batch["agent_future_mask"],
        batch["agent_mask"],
    )
    ego_total = pgs.total
    imitation = pgs.imitation
    if variant is not None and variant.sample_weights and sample_weights is not None:
        imitation = weighted_imitation(
            pgs.plan, batch["ego_future"], batch["ego_future_mask"], pgs.target_lane, sample_weights
        )
        ego_total = ego_total + variant.w_imitation * (imitation - pgs.imitation)
    if wta:
        ego_total = ego_total + slot_ce
    total = ego_total + w_agent * (motion.regression + motion.classification)
    parts = {
        "total": total,
        "pgs": ego_total,
        "slot_ce": slot_ce,
        "mtps": pgs.mtps,
        "stps": pgs.stps,
        "ntps": pgs.ntps,
        "imitation": imitation,
        "agent_reg": motion.regression,
        "agent_cls": motion.classification,
    }
    return total, {k: v.detach() for k, v in parts.items()}


@torch.no_grad()
def count_lane_classes(
    loader: DataLoader[Any], *, default_lane_width: float = 3.5
) -> LaneClassCounter:
    """Target-lane class counts of the training labels (one pass, summed over ranks).

    Labels are computed like the loss computes them: relevant lanes of the perceived
    centerlines, nearest slot to the end of the first 2 s of the expert trajectory.
    """
    counter = LaneClassCounter()
    for batch in loader:
        counter.update(_batch_lane_labels(batch, default_lane_width))
    return counter.all_reduce()


# --------------------------------------------------------------------------- training


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    torch.manual_seed(seed)
    np.random.seed(seed)


def _progress(iterable: Any, enabled: bool, **kwargs: Any) -> Any:
    if not enabled:
        return iterable
    return tqdm(iterable, **kwargs)


def _dist_info() -> tuple[bool, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and dist.is_available():
        if not dist.is_initialized():
            dist.init_process_group("gloo")
        return True, dist.get_rank(), dist.get_world_size()
    return False, 0, 1


def _all_reduce_mean(values: dict[str, float], count: int, distributed: bool) -> dict[str, float]:
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys] + [float(count)], dtype=torch.float64)
    if distributed:
        dist.all_reduce(t)
    n = max(t[-1].item(), 1.0)
    return {k: t[i].item() / n for i, k in enumerate(keys)}


def _iterate(loader: DataLoader[Any], max_steps: int | None) -> Iterator[dict[str, Tensor]]:
    for step, batch in enumerate(loader):
        if max_steps is not None and step >= max_steps:
            return
        yield batch


def train(
    cfg: TrainConfig,
    train_data: Mapping[str, Tensor],
    val_data: Mapping[str, Tensor] | None = None,
) -> dict[str, Any]:
    """Train one variant; return a summary (checkpoint path, final losses, timings).

    Runs DDP when launched by ``torchrun`` (``WORLD_SIZE > 1``); only rank 0 writes.
    """
    variant = cfg.variant_spec()
    train_data = with_label(train_data, cfg.label)
    if val_data is not None:
        val_data = with_label(val_data, cfg.label)
    distributed, rank, world = _dist_info()
    _seed_everything(cfg.seed)
    planner_cfg = cfg.planner_config()
    model = VADLikePlanner(planner_cfg)
    net: nn.Module = model
    if distributed:
        net = nn.parallel.DistributedDataParallel(model)

    base_indices = oversampled_indices(train_data, cfg.oversample)
    labels: Tensor | None = None
    if cfg.balance > 0:
        if distributed:
            raise ValueError("`balance` > 0 is not supported under DDP")
        labels = sample_lane_labels(train_data, default_lane_width=planner_cfg.default_lane_width)

    def epoch_loader(epoch: int) -> DataLoader[int]:
        if labels is None:
            return make_loader(
                train_data,
                cfg.batch_size,
                shuffle=True,
                seed=cfg.seed,
                distributed=distributed,
                indices=base_indices,
            )
        gen = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
        draw = balanced_indices(base_indices, labels, cfg.balance, gen)
        return make_loader(train_data, cfg.batch_size, shuffle=False, indices=draw)

    loader = epoch_loader(0)
    # Counting pass: each rank counts a disjoint stride of the samples (no padding
    # duplicates as a DistributedSampler would add), then the counts are all-reduced.
    count_loader = DataLoader(
        Subset(
            _IndexDataset(dataset_size(train_data)), range(rank, dataset_size(train_data), world)
        ),
        batch_size=256,
        collate_fn=_Gather(train_data),
    )
    counter = count_lane_classes(count_loader, default_lane_width=planner_cfg.default_lane_width)
    size = train_data["ego_size"].float().mean(0).tolist()
    weights = counter.weights()
    loss_fn = build_loss(
        variant, cfg, weights if variant.class_weights else None, ego_size=(size[0], size[1])
    )
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = len(loader) if cfg.max_steps is None else min(len(loader), cfg.max_steps)
    total_steps = max(1, steps_per_epoch * cfg.epochs)
    warmup = min(50, total_steps // 10)

    def lr_lambda(step: int) -> float:
        # Linear warm-up then cosine decay to 5 % of the peak.
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total_steps - warmup)
        return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda)
    run_dir = Path(cfg.out) / (cfg.run_name or cfg.variant)
    log_path = run_dir / "metrics.jsonl"
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        log_path.write_text("")
    start = time.perf_counter()
    history: list[dict[str, Any]] = []
    best: tuple[float, int, dict[str, Tensor]] | None = None
    for epoch in range(cfg.epochs):
        net.train()
        if epoch > 0 and labels is not None:
            loader = epoch_loader(epoch)
        if isinstance(loader.sampler, DistributedSampler):
            loader.sampler.set_epoch(epoch)
        sums: dict[str, float] = {}
        count = 0
        bar = _progress(
            _iterate(loader, cfg.max_steps),
            cfg.progress and rank == 0,
            total=steps_per_epoch,
            desc=f"{cfg.variant} epoch {epoch + 1}/{cfg.epochs}",
            leave=False,
        )
        for batch in bar:
            out = net(**model_inputs(batch))
            loss, parts = compute_losses(
                out, batch, loss_fn, w_agent=cfg.w_agent, variant=variant, sample_weights=weights
            )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimizer.step()
            scheduler.step()
            n = int(batch["centerlines"].shape[0])
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + float(v) * n
            count += n
            if hasattr(bar, "set_postfix"):
                bar.set_postfix(loss=f"{float(parts['total']):.3f}")
        record: dict[str, Any] = {
            "epoch": epoch + 1,
            "lr": scheduler.get_last_lr()[0],
            "time_s": round(time.perf_counter() - start, 2),
            "train": _all_reduce_mean(sums, count, distributed),
        }
        if val_data is not None and rank == 0:
            metrics = EvalResult()
            record["val_loss"] = validation_loss(
                model,
                val_data,
                loss_fn,
                variant=variant,
                sample_weights=weights,
                w_agent=cfg.w_agent,
                metrics=metrics,
            )
            record["val"] = metrics.summary()
            if best is None or record["val_loss"] < best[0] - max(
                1e-6, cfg.min_delta * abs(best[0])
            ):
                best = (record["val_loss"], epoch + 1, copy.deepcopy(model.state_dict()))
        history.append(record)
        if rank == 0:
            with log_path.open("a") as fh:
                fh.write(json.dumps(record) + "\n")
        if (
            cfg.patience is not None
            and best is not None
            and epoch + 1 - best[1] >= cfg.patience
            and not distributed
        ):
            break
    if best is not None and cfg.patience is not None and not distributed:
        model.load_state_dict(best[2])
    checkpoint = run_dir / "checkpoint.pt"
    if rank == 0:
        torch.save(
            {
                "model": model.state_dict(),
                "config": planner_cfg.to_dict(),
                "train_config": asdict(cfg),
                "variant": cfg.variant,
                "class_counts": counter.counts.clone(),
                "world_size": world,
            },
            checkpoint,
        )
    if distributed:
        dist.barrier()
    return {
        "checkpoint": str(checkpoint),
        "history": history,
        "best_epoch": best[1] if best is not None else None,
        "best_val_loss": best[0] if best is not None else None,
        "class_counts": counter.counts.tolist(),
        "wall_s": time.perf_counter() - start,
        "world_size": world,
        "model": model,
    }


@torch.no_grad()
def validation_loss(
    model: VADLikePlanner,
    data: Mapping[str, Tensor],
    loss_fn: PGSLoss,
    *,
    variant: Variant | None = None,
    sample_weights: Tensor | None = None,
    w_agent: float = 1.0,
    batch_size: int = 256,
    metrics: EvalResult | None = None,
) -> float:
    """The training loss of ``model`` on ``data`` (sample-weighted mean over batches).

    ``metrics``: also add every batch's open-loop metrics to it (the outputs of the same
    forward pass; what :func:`examples.vad_like.evaluate.evaluate_model` computes).
    """
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    n = dataset_size(data)
    for start in range(0, n, batch_size):
        batch = trim_padding({k: v[start : start + batch_size] for k, v in data.items()})
        out = model(**model_inputs(batch))
        loss, _ = compute_losses(
            out, batch, loss_fn, w_agent=w_agent, variant=variant, sample_weights=sample_weights
        )
        if metrics is not None:
            metrics.add(out.ego_traj, batch, out.lanes, predicted_lane(out))
        b = int(batch["centerlines"].shape[0])
        total += float(loss) * b
        count += b
    model.train(was_training)
    return total / max(count, 1)


# --------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--variant", choices=tuple(VARIANTS), default="all")
    p.add_argument("--world", choices=tuple(WORLDS), default="highway", help="for --train-seeds")
    p.add_argument("--data", help="training set saved with torch.save (dict of tensors)")
    p.add_argument("--val-data", help="validation set for per-epoch metrics (rank 0)")
    p.add_argument(
        "--train-seeds", type=int, default=0, help="simulate N train episodes per scenario"
    )
    p.add_argument("--val-seeds", type=int, default=0, help="... and N validation episodes")
    p.add_argument("--workers", type=int, default=2, help="simulation processes")
    p.add_argument("--synthetic", type=int, default=0, help="train on N synthetic samples")
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=4e-4)
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--d-model", type=int, default=64)
    p.add_argument("--max-steps", type=int, default=None, help="cap on steps per epoch")
    p.add_argument("--label", choices=LABELS, default="ego_future", help="expert future to fit")
    p.add_argument("--out", default="outputs/runs")
    p.add_argument("--run-name", default=None)
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (see the module docstring)."""
    args = _parser().parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    train_data: dict[str, Tensor]
    val_data: dict[str, Tensor] | None
    if args.synthetic > 0:
        train_data = synthetic_batch(args.synthetic, seed=args.seed)
        val_data = synthetic_batch(max(8, args.synthetic // 4), seed=args.seed + 1)
    elif args.data:
        train_data = load_data(args.data)
        val_data = load_data(args.val_data) if args.val_data else None
    elif args.train_seeds > 0:
        # Under torchrun every rank calls generate: rank 0 simulates and writes the cache,
        # the others wait for it at the barrier and read it.
        distributed, rank, _ = _dist_info()
        if rank == 0:
            train_data = simulate_split(
                "train", args.train_seeds, world=args.world, workers=args.workers
            )
            val_data = (
                simulate_split("val", args.val_seeds, world=args.world, workers=args.workers)
                if args.val_seeds
                else None
            )
        if distributed:
            dist.barrier()
        if rank != 0:
            train_data = simulate_split("train", args.train_seeds, world=args.world, progress=False)
            val_data = (
                simulate_split("val", args.val_seeds, world=args.world, progress=False)
                if args.val_seeds
                else None
            )
    else:
        raise SystemExit("give --train-seeds N, --data PATH or --synthetic N")
    cfg = TrainConfig(
        variant=args.variant,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        seed=args.seed,
        max_steps=args.max_steps,
        label=args.label,
        out=args.out,
        run_name=args.run_name,
        progress=not args.no_progress,
        model={"d_model": args.d_model},
    )
    summary = train(cfg, train_data, val_data)
    rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else 0
    if rank == 0:
        last = summary["history"][-1] if summary["history"] else {}
        print(
            json.dumps(
                {
                    "checkpoint": summary["checkpoint"],
                    "wall_s": round(summary["wall_s"], 1),
                    "world_size": summary["world_size"],
                    "class_counts": summary["class_counts"],
                    "last_epoch": last,
                }
            )
        )
    if dist.is_available() and dist.is_initialized():
        # Free the DDP wrapper (reference cycles) and its gloo work while the group and
        # the interpreter are alive, and let every rank get here before the teardown:
        # gloo work freed during interpreter finalisation aborts the process (SIGABRT,
        # "terminate called without an active exception"; seen once in CI).
        gc.collect()
        dist.barrier()
        dist.destroy_process_group()
    return summary


if __name__ == "__main__":
    main()
