r"""Open-loop evaluation of trained planners and scene pictures.

Metrics (against the logged expert trajectory ``ego_future``):

* L2 at 1 / 2 / 3 s: the displacement between plan and expert at that step (metres), and
  its mean over the steps up to 2 s (Bench2Drive's "Avg. L2" is over 2 s at 2 Hz);
* target-lane accuracy and per-class recall (paper appendix, Table 5): the label is the
  relevant-lane slot nearest to the end of the first 2 s of the expert trajectory; the
  prediction is the topology head's best slot, or, for the single-trajectory head, the
  slot its plan ends nearest to (the same labelling applied to the plan);
* collision rate: the share of samples where the plan's future ego boxes overlap the
  true future box of some agent at some step (SAT test of
  :func:`pgs_supervision.sat.box_overlap`, headings from the trajectories).

Example::

    python -m examples.vad_like.evaluate --data outputs/data/val.pt \
        outputs/runs/base/checkpoint.pt outputs/runs/all/checkpoint.pt --figures outputs
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from pgs_supervision import (
    IGNORE_INDEX,
    RelevantLanes,
    label_target_lane,
    stps_targets,
)
from pgs_supervision.sat import box_overlap, trajectory_boxes
from pgs_supervision.viz import save_scene_png

from .data import simulate_split
from .model import VADLikePlanner, load_checkpoint, model_inputs, relevant_lanes
from .samples import load_data
from .worlds import WORLDS

__all__ = [
    "EvalResult",
    "collisions_with_agents",
    "evaluate_model",
    "expert_result",
    "format_table",
    "main",
    "predicted_lane",
    "save_figures",
]

DT = 0.5
LABEL_HORIZON = 4
SLOT_NAMES = ("current", "left", "right")


@dataclass
class EvalResult:
    """Accumulated open-loop metrics of one planner on one dataset."""

    dt: float = DT
    l2_sum: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.float64))
    l2_count: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.float64))
    l2_clean_sum: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.float64))
    confusion: Tensor = field(default_factory=lambda: torch.zeros(3, 3, dtype=torch.long))
    collided: int = 0
    samples: int = 0

    def add(
        self,
        plan: Tensor,
        batch: Mapping[str, Tensor],
        lanes: RelevantLanes,
        pred_lane: Tensor,
    ) -> None:
        """Accumulate one batch of plans (B, T, 2) with their lane decisions (B,)."""
        mask = batch["ego_future_mask"].bool()
        err = torch.linalg.vector_norm(plan - batch["ego_future"], dim=-1)
        err_clean = torch.linalg.vector_norm(plan - batch["ego_future_clean"], dim=-1)
        valid = mask & torch.isfinite(err)
        w = valid.double()
        if self.l2_sum.numel() == 0:
            t = plan.shape[1]
            self.l2_sum = torch.zeros(t, dtype=torch.float64)
            self.l2_count = torch.zeros(t, dtype=torch.float64)
            self.l2_clean_sum = torch.zeros(t, dtype=torch.float64)
        self.l2_sum += (torch.nan_to_num(err).double() * w).sum(0)
        self.l2_clean_sum += (torch.nan_to_num(err_clean).double() * w).sum(0)
        self.l2_count += w.sum(0)
        label = label_target_lane(lanes, batch["ego_future"], gt_mask=mask, horizon=LABEL_HORIZON)
        keep = (label != IGNORE_INDEX) & (pred_lane >= 0) & (pred_lane < 3)
        flat = (label[keep] * 3 + pred_lane[keep]).long()
        self.confusion += torch.bincount(flat, minlength=9).reshape(3, 3)
        self.collided += int(collisions_with_agents(plan, batch).any(-1).any(-1).sum())
        self.samples += int(plan.shape[0])

    def l2_at(self, seconds: float) -> float:
        """Mean L2 (metres) at the step ``seconds`` into the future."""
        i = round(seconds / self.dt) - 1
        return float(self.l2_sum[i] / self.l2_count[i].clamp(min=1))

    def l2_mean(self, seconds: float, *, clean: bool = False) -> float:
        """Mean L2 over the steps up to ``seconds``."""
        n = round(seconds / self.dt)
        s = (self.l2_clean_sum if clean else self.l2_sum)[:n]
        return float(s.sum() / self.l2_count[:n].sum().clamp(min=1))

    def summary(self) -> dict[str, float]:
        """Every metric as a flat dict of floats."""
        conf = self.confusion.double()
        per_class = conf.sum(1)
        recall = torch.diag(conf) / per_class.clamp(min=1)
        out = {
            "l2_1s": self.l2_at(1.0),
            "l2_2s": self.l2_at(2.0),
            "l2_3s": self.l2_at(3.0),
            "l2_avg_2s": self.l2_mean(2.0),
            "l2_avg_3s": self.l2_mean(3.0),
            "l2_clean_avg_2s": self.l2_mean(2.0, clean=True),
            "lane_acc": float(torch.diag(conf).sum() / conf.sum().clamp(min=1)),
            "collision_rate": self.collided / max(self.samples, 1),
            "samples": float(self.samples),
        }
        for i, name in enumerate(SLOT_NAMES):
            out[f"recall_{name}"] = float(recall[i]) if per_class[i] > 0 else float("nan")
            out[f"support_{name}"] = float(per_class[i])
        return out


def collisions_with_agents(plan: Tensor, batch: Mapping[str, Tensor]) -> Tensor:
    """(B, A, T) bool: the ego box on ``plan`` overlaps an agent's true future box.

    Ego boxes start at the origin with heading 0 (ego frame); agent boxes at the agent's
    perceived centre and heading; headings along both trajectories from their offsets.
    """
    b = plan.shape[0]
    zeros = plan.new_zeros(b)
    ego_boxes = trajectory_boxes(plan, batch["ego_size"], plan.new_zeros(b, 2), zeros)
    states = batch["agent_states"]
    agent_boxes = trajectory_boxes(
        batch["agent_future"], states[..., 3:5], states[..., :2], states[..., 2]
    )
    hit = box_overlap(ego_boxes.unsqueeze(1), agent_boxes)  # (B, A, T)
    valid = batch["agent_mask"].bool().unsqueeze(-1) & batch["agent_future_mask"].bool()
    return hit & valid


def predicted_lane(output: Any) -> Tensor:
    """(B,) the planner's lane decision: best slot, or the slot its plan ends nearest."""
    if output.ego_modes.shape[1] > 1:
        best = output.lane_logits.argmax(-1)
        return torch.where(output.lanes.valid.any(-1), best, torch.full_like(best, IGNORE_INDEX))
    return label_target_lane(output.lanes, output.ego_traj, horizon=LABEL_HORIZON)


@torch.no_grad()
def evaluate_model(
    model: VADLikePlanner, data: Mapping[str, Tensor], *, batch_size: int = 256
) -> EvalResult:
    """Open-loop metrics of ``model`` on a dataset dict (model left in its mode)."""
    was_training = model.training
    model.eval()
    result = EvalResult()
    n = int(data["centerlines"].shape[0])
    with torch.no_grad():
        for start in range(0, n, batch_size):
            batch = {k: v[start : start + batch_size] for k, v in data.items()}
            out = model(**model_inputs(batch))
            result.add(out.ego_traj, batch, out.lanes, predicted_lane(out))
    model.train(was_training)
    return result


def expert_result(data: Mapping[str, Tensor], *, batch_size: int = 256) -> EvalResult:
    """Metrics of the clean expert trajectory itself (collision reference row)."""
    result = EvalResult()
    n = int(data["centerlines"].shape[0])
    with torch.no_grad():
        for start in range(0, n, batch_size):
            batch = {k: v[start : start + batch_size] for k, v in data.items()}
            lanes = relevant_lanes(
                batch["centerlines"], batch["lane_mask"], batch["point_mask"], batch["ego_state"]
            )
            plan = batch["ego_future_clean"]
            pred = label_target_lane(lanes, plan, horizon=LABEL_HORIZON)
            result.add(plan, batch, lanes, pred)
    return result


def _fmt(x: float, digits: int = 2) -> str:
    return "-" if x != x else f"{x:.{digits}f}"


def format_table(rows: Sequence[tuple[str, str, dict[str, float]]]) -> str:
    """A Markdown table of ``(name, head, summary)`` rows."""
    header = (
        "| variant | head | L2 1s | L2 2s | L2 3s | avg L2 (2s) | lane acc "
        "| recall cur / left / right | collision % |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    lines = [header]
    for name, head, s in rows:
        recall = " / ".join(_fmt(s[f"recall_{c}"]) for c in SLOT_NAMES)
        lines.append(
            f"| {name} | {head} | {_fmt(s['l2_1s'])} | {_fmt(s['l2_2s'])} | {_fmt(s['l2_3s'])} "
            f"| {_fmt(s['l2_avg_2s'])} | {_fmt(s['lane_acc'], 3)} | {recall} "
            f"| {_fmt(100 * s['collision_rate'], 1)} |"
        )
    return "\n".join(lines)


def _pick_samples(data: Mapping[str, Tensor], out: Any, plan_hits: Tensor, k: int) -> list[int]:
    """Up to ``k`` telling samples: a lane change, a collision of the plan, a lane follow."""
    label = label_target_lane(
        out.lanes, data["ego_future"], gt_mask=data["ego_future_mask"], horizon=LABEL_HORIZON
    )
    picks: list[int] = []
    for cond in (
        label == 1,
        label == 2,
        plan_hits,
        (label == 0) & (data["agent_mask"].sum(-1) > 2),
    ):
        idx = torch.nonzero(cond).flatten().tolist()
        for i in idx:
            if i not in picks:
                picks.append(i)
                break
    for i in range(int(label.shape[0])):
        if len(picks) >= k:
            break
        if i not in picks:
            picks.append(i)
    return picks[:k]


@torch.no_grad()
def save_figures(
    model: VADLikePlanner,
    data: Mapping[str, Tensor],
    out_dir: str | Path,
    *,
    name: str,
    num: int = 4,
    radius: float = 1.75,
    max_samples: int = 512,
    indices: Sequence[int] | None = None,
) -> list[Path]:
    """Write PNG scenes of the planner's output on a few telling samples.

    Each picture shows the perceived centerlines, the relevant and the target lane, the
    expert trajectory against its STPS target, the plan with its future ego boxes and the
    agents' true future boxes, overlaps with the plan in red.

    Args:
        model: the planner.
        data: dataset dict; the first ``max_samples`` samples are considered.
        out_dir: directory for ``scene_<name>_<index>.png``.
        name: the run's name in file names and titles.
        num: number of pictures when ``indices`` is not given.
        radius: STPS snapping radius (metres) of the drawn target.
        max_samples: samples run through the model to pick from.
        indices: draw these samples instead of picking.

    Returns:
        The written paths.
    """
    model.eval()
    n = min(int(data["centerlines"].shape[0]), max_samples)
    batch = {k: v[:n] for k, v in data.items()}
    out = model(**model_inputs(batch))
    hits = collisions_with_agents(out.ego_traj, batch)
    picks = (
        list(indices)
        if indices is not None
        else _pick_samples(batch, out, hits.any(-1).any(-1), num)
    )
    target = label_target_lane(
        out.lanes, batch["ego_future"], gt_mask=batch["ego_future_mask"], horizon=LABEL_HORIZON
    )
    snapped = stps_targets(
        out.lanes, target, batch["ego_future"], radius, gt_mask=batch["ego_future_mask"]
    )
    pred = predicted_lane(out)
    directory = Path(out_dir)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in picks:
        slot = int(pred[i])
        title = (
            f"{name}: sample {i}, target lane "
            f"{SLOT_NAMES[int(target[i])] if int(target[i]) >= 0 else 'none'}, "
            f"planned {SLOT_NAMES[slot] if 0 <= slot < 3 else 'none'}, "
            f"{int(hits[i].any(-1).sum())} agent(s) hit"
        )
        path = directory / f"scene_{name}_{i}.png"
        save_scene_png(
            path,
            centerlines=batch["centerlines"],
            lane_mask=batch["lane_mask"],
            point_mask=batch["point_mask"],
            lanes=out.lanes,
            target_lane=target,
            gt_traj=batch["ego_future"],
            stps_target=snapped.points,
            ego_traj=out.ego_traj,
            ego_size=batch["ego_size"][i],
            agent_traj=batch["agent_future"],
            agent_size=batch["agent_states"][..., 3:5],
            agent_mask=batch["agent_mask"],
            agent_start_xy=batch["agent_states"][..., :2],
            agent_start_heading=batch["agent_states"][..., 2],
            collisions=hits,
            sample=i,
            title=title,
        )
        paths.append(path)
    return paths


def main(argv: Sequence[str] | None = None) -> str:
    """Evaluate checkpoints on a dataset and print the Markdown table."""
    p = argparse.ArgumentParser(description="Open-loop evaluation of VAD-like checkpoints")
    p.add_argument("checkpoints", nargs="+", help="checkpoint.pt files written by train.py")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="evaluation set saved with torch.save")
    src.add_argument("--val-seeds", type=int, help="simulate N validation episodes per scenario")
    src.add_argument("--test-seeds", type=int, help="simulate N test episodes per scenario")
    p.add_argument("--figures", default=None, help="directory for PNG scenes")
    p.add_argument("--expert", action="store_true", help="add the expert reference row")
    p.add_argument("--world", choices=tuple(WORLDS), default="highway", help="for --*-seeds")
    args = p.parse_args(argv)
    if args.data:
        data = load_data(args.data)
    elif args.val_seeds:
        data = simulate_split("val", args.val_seeds, world=args.world)
    else:
        data = simulate_split("test", args.test_seeds, world=args.world)
    rows = []
    for path in args.checkpoints:
        model, ckpt = load_checkpoint(path)
        rows.append((ckpt["variant"], model.config.head, evaluate_model(model, data).summary()))
        if args.figures:
            save_figures(model, data, args.figures, name=ckpt["variant"])
    if args.expert:
        rows.append(("expert (clean)", "-", expert_result(data).summary()))
    table = format_table(rows)
    print(table)
    return table


if __name__ == "__main__":
    main()
