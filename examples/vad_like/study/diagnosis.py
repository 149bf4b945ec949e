"""Why PGS_All collides more: evidence per PGS component, from the study's checkpoints.

* **MTPS**: the predicted lane slot against the target-lane label on ``val`` (a confusion
  matrix per model, summed over seeds), with and without the inverse-frequency class
  weights (``all`` against ``all_unw``), and the slot each model follows in closed loop
  (the per-episode slot counts of the test episodes), in episodes that end in a collision
  and in those that do not.
* **STPS**: how far the snapped target moves the expert trajectory, near the end of the
  merge ramp (a static obstacle ahead in the ego's lane within :data:`RAMP_END`) and
  elsewhere.
* **NTPS**: the loss's gradient on the supervised plan (the descent direction, in the ego
  frame: x forward, y left) on the same two groups of frames: how often NTPS is active,
  and whether it pushes the plan back (braking) or sideways.

:func:`diagnose` returns a JSON-friendly dict (committed as ``results/diagnosis.json``, so
the report re-derives without the checkpoints); :func:`summary_lines` and :func:`tables`
turn it into text, every number from the dict.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pgs_supervision import IGNORE_INDEX, stps_targets

from ..model import model_inputs, relevant_lanes
from ..train import VARIANTS, TrainConfig, build_loss, load_checkpoint, sample_lane_labels
from ..worlds import get_world
from .config import NAMES, StudyConfig
from .runner import episodes_of, eval_path, load_data, run_dir

__all__ = ["RAMP_END", "SLOTS", "diagnose", "summary_lines", "tables"]

SLOTS = ("CURRENT", "LEFT", "RIGHT")
RAMP_END = 60.0
"""Metres ahead within which a static obstacle in the ego's lane marks a frame as "at
the merge ramp's end"."""
_BATCH = 256


def _topology_runs(cfg: StudyConfig) -> list[Any]:
    return [r for r in cfg.runs if VARIANTS[r.variant].head == "topology"]


def _ramp_end(val: dict[str, torch.Tensor]) -> torch.Tensor:
    """(N,) frames with a static agent (speed < 0.5 m/s) ahead in the ego's lane."""
    a = val["agent_states"]
    speed = a[..., 5:7].norm(dim=-1)
    ahead = (a[..., 0] > 0) & (a[..., 0] < RAMP_END) & (a[..., 1].abs() < 2.0)
    return (val["agent_mask"] & ahead & (speed < 0.5)).any(dim=1)


def _groups(val: dict[str, torch.Tensor], names: tuple[str, ...]) -> dict[str, torch.Tensor]:
    sc = val["scenario"]

    def index(name: str) -> int:  # -1 (no frame) where the world has no such scenario
        return names.index(name) if name in names else -1

    merge = sc == index("merge")
    end = _ramp_end(val)
    return {
        "merge_ramp_end": merge & end,
        "merge_other": merge & ~end,
        "overtake": sc == index("overtake"),
        "highway": sc == index("highway"),
    }


def _batches(data: dict[str, torch.Tensor]) -> Any:
    n = len(data["frame"])
    for start in range(0, n, _BATCH):
        yield {k: v[start : start + _BATCH] for k, v in data.items()}


def _confusion(model: Any, val: dict[str, torch.Tensor], labels: torch.Tensor) -> np.ndarray:
    """(4, 3) counts: rows the label (CURRENT, LEFT, RIGHT, IGNORE), columns the choice."""
    preds = []
    with torch.no_grad():
        for batch in _batches(val):
            out = model(**model_inputs(batch))
            logits = out.lane_logits.masked_fill(~out.lanes.valid, float("-inf"))
            preds.append(torch.where(out.lanes.valid.any(1), logits.argmax(1), -1))
    pred = torch.cat(preds)
    conf = np.zeros((4, 3), dtype=np.int64)
    for row, lab in enumerate((0, 1, 2, IGNORE_INDEX)):
        for col in range(3):
            conf[row, col] = int(((labels == lab) & (pred == col)).sum())
    return conf


def _ntps(
    model: Any,
    variant: Any,
    val: dict[str, torch.Tensor],
    cfg_train: Any,
    names: tuple[str, ...],
) -> dict[str, Any]:
    """NTPS loss and its descent direction on the supervised plan, per frame group."""
    loss_fn = build_loss(variant, cfg_train, None)
    groups = _groups(val, names)
    acc = {g: {"frames": 0, "active": 0, "loss": 0.0, "dx": 0.0, "dy": 0.0} for g in groups}
    for start in range(0, len(val["frame"]), _BATCH):
        batch = {k: v[start : start + _BATCH] for k, v in val.items()}
        out = model(**model_inputs(batch))
        plan = out.ego_modes if out.ego_modes.shape[1] > 1 else out.ego_traj
        # The per-sample NTPS term: the loss's batch mean times the batch size.
        pgs = loss_fn(
            out.lane_logits,
            plan,
            out.lanes,
            batch["ego_future"],
            gt_mask=batch["ego_future_mask"],
            agent_traj=out.agent_traj,
            agent_size=batch["agent_states"][..., 3:5],
            agent_mask=batch["agent_mask"],
            agent_scores=out.agent_logits,
            agent_start_xy=batch["agent_states"][..., :2],
            agent_start_heading=batch["agent_states"][..., 2],
        )
        n = plan.shape[0]
        (grad,) = torch.autograd.grad(pgs.ntps * n, plan, allow_unused=True)
        if grad is None:
            grad = torch.zeros_like(plan)
        if grad.dim() == 4:  # per-slot plans: the target slot's (CURRENT for IGNORE)
            slot = pgs.target_lane.clamp(min=0)
            grad = grad[torch.arange(n), slot]
        step = -grad.sum(dim=1)  # (B, 2) descent direction summed over the plan's steps
        active = pgs.collisions.flatten(1).any(1)
        for g, mask in groups.items():
            m = mask[start : start + _BATCH]
            a = acc[g]
            a["frames"] += int(m.sum())
            a["active"] += int((m & active).sum())
            a["dx"] += float(step[m, 0].sum())
            a["dy"] += float(step[m, 1].sum())
    for a in acc.values():
        f = max(a["frames"], 1)
        a["active_frac"] = a["active"] / f
        a["dx_mean"] = a["dx"] / f
        a["dy_mean"] = a["dy"] / f
    return acc


def _stps(
    val: dict[str, torch.Tensor], labels: torch.Tensor, radius: float, names: tuple[str, ...]
) -> dict[str, Any]:
    """Mean displacement of the STPS target from the expert trajectory, per frame group."""
    lanes = relevant_lanes(
        val["centerlines"], val["lane_mask"], val["point_mask"], val["ego_state"]
    )
    snapped = stps_targets(lanes, labels, val["ego_future"], radius, gt_mask=val["ego_future_mask"])
    move = (snapped.points - val["ego_future"]).norm(dim=-1)  # (N, T)
    valid = val["ego_future_mask"].bool()
    res = {}
    for g, mask in _groups(val, names).items():
        m = mask[:, None] & valid
        res[g] = {
            "frames": int(mask.sum()),
            "snapped_frac": float(snapped.snapped[m].float().mean()) if bool(m.any()) else 0.0,
            "move_mean": float(move[m].mean()) if bool(m.any()) else 0.0,
            "move_max": float(move[m].max()) if bool(m.any()) else 0.0,
            "labels": [int(((labels == k) & mask).sum()) for k in (0, 1, 2, IGNORE_INDEX)],
        }
    return res


def _closed_loop_slots(cfg: StudyConfig, out: Path) -> dict[str, Any]:
    scenarios = sorted({sc for sc, _ in episodes_of(cfg)})
    res: dict[str, Any] = {}
    for spec in _topology_runs(cfg):
        per: dict[str, dict[str, list[int]]] = {
            sc: {"all": [0, 0, 0, 0], "collision": [0, 0, 0, 0], "no_collision": [0, 0, 0, 0]}
            for sc in scenarios
        }
        for seed in range(cfg.seeds_of(spec)):
            p = eval_path(out, spec, seed)
            if not p.exists():
                continue
            for row in json.loads(p.read_text())["rows"]:
                if not row.get("slots"):
                    continue
                group = "collision" if row["collision"] else "no_collision"
                for k, v in enumerate(row["slots"]):
                    per[row["scenario"]]["all"][k] += v
                    per[row["scenario"]][group][k] += v
        res[spec.name] = per
    return res


def diagnose(cfg: StudyConfig, out: Path, *, workers: int = 1) -> dict[str, Any] | None:
    """The diagnosis from the checkpoints and the validation data under ``out``.

    Returns None when no topology-head model has finished.
    """
    runs = [
        (spec, seed)
        for spec in _topology_runs(cfg)
        for seed in range(cfg.seeds_of(spec))
        if (run_dir(out, spec, seed) / "checkpoint.pt").exists()
    ]
    prev_path = out / RESTORED
    restored = json.loads(prev_path.read_text()) if prev_path.exists() else None
    if not runs and restored is None:
        return None
    torch.set_num_threads(max(1, workers))
    _, val = load_data(cfg, out)
    names = get_world(cfg.world).SCENARIO_NAMES
    labels = sample_lane_labels(val)
    cfg_train = TrainConfig()
    res: dict[str, Any] = {
        "ramp_end_m": RAMP_END,
        "confusion": {},
        "ntps": {},
        "stps": _stps(val, labels, cfg_train.stps_radius, names),
        "closed_loop_slots": _closed_loop_slots(cfg, out),
        "class_counts": {},
        "seeds": {},
    }
    for spec, seed in runs:
        res["seeds"].setdefault(spec.name, []).append(seed)
        model, _ = load_checkpoint(run_dir(out, spec, seed) / "checkpoint.pt")
        conf = _confusion(model, val, labels)
        prev = res["confusion"].get(spec.name)
        res["confusion"][spec.name] = (conf if prev is None else np.asarray(prev) + conf).tolist()
        variant = VARIANTS[spec.variant]
        if variant.w_ntps > 0:
            model.train(False)
            acc = _ntps(model, variant, val, cfg_train, names)
            res["ntps"].setdefault(spec.name, []).append(acc)
        summary = run_dir(out, spec, seed) / "summary.json"
        if summary.exists() and spec.name not in res["class_counts"]:
            counts = json.loads(summary.read_text()).get("class_counts")
            if counts is not None:
                res["class_counts"][spec.name] = [int(c) for c in counts]
    if restored is not None:
        _add_restored(res, restored)
    return res


RESTORED = "diagnosis_restored.json"
"""A restored study's committed diagnosis (:func:`.runner.restore`), under the study dir."""


def _add_restored(res: dict[str, Any], prev: dict[str, Any]) -> None:
    """Pool the diagnosis of the models a study was restored with (their checkpoints gone).

    Confusion counts add, the per-model NTPS entries concatenate and the seeds unite, so
    the result is the diagnosis over every model; the STPS targets and closed-loop slots
    are recomputed from the data and every model's rows, so they are not taken from it.
    """
    for name, conf in prev["confusion"].items():
        mine = res["confusion"].get(name)
        res["confusion"][name] = (
            np.asarray(conf) + (0 if mine is None else np.asarray(mine))
        ).tolist()
    for name, entries in prev["ntps"].items():
        res["ntps"][name] = list(entries) + res["ntps"].get(name, [])
    for name, counts in prev.get("class_counts", {}).items():
        res["class_counts"].setdefault(name, counts)
    for name, seeds in prev["seeds"].items():
        res["seeds"][name] = sorted(set(seeds) | set(res["seeds"].get(name, [])))


# ----------------------------------------------------------------------------- text
def _recall(conf: list[list[int]]) -> list[float]:
    c = np.asarray(conf)[:3]
    return [float(c[k, k] / max(c[k].sum(), 1)) for k in range(3)]


def _chosen(conf: list[list[int]]) -> list[float]:
    c = np.asarray(conf)[:3].sum(0)
    return [float(v / max(c.sum(), 1)) for v in c]


def _slot_share(counts: list[int]) -> list[float]:
    total = max(sum(counts[:3]), 1)
    return [c / total for c in counts[:3]]


def _ntps_mean(entries: list[dict[str, Any]], group: str, key: str) -> float:
    return float(np.mean([e[group][key] for e in entries])) if entries else float("nan")


def summary_lines(diag: dict[str, Any], res: dict[str, Any]) -> list[str]:
    """The diagnosis in sentences; every number from ``diag`` (and ``res``)."""
    lines: list[str] = []
    conf = diag["confusion"]
    labels = np.asarray(next(iter(conf.values())))[:3].sum(1) if conf else None
    if labels is not None:
        share = labels / max(labels.sum(), 1)
        lines.append(
            "- **Labels on `val`:** "
            + ", ".join(f"{s} {100 * v:.1f} %" for s, v in zip(SLOTS, share, strict=True))
            + " of the frames with a target lane."
        )
    for name in ("all", "all_unw", "unw", "stps_mtps", "all_ego"):
        if name not in conf:
            continue
        r, ch = _recall(conf[name]), _chosen(conf[name])
        lines.append(
            f"- **{NAMES.get(name, name)}, `val`:** chooses "
            + ", ".join(f"{s} {100 * v:.1f} %" for s, v in zip(SLOTS, ch, strict=True))
            + "; recall per label "
            + ", ".join(f"{s} {100 * v:.1f} %" for s, v in zip(SLOTS, r, strict=True))
            + "."
        )
    cls = diag.get("closed_loop_slots", {})
    for name in ("all", "all_unw", "unw"):
        per = cls.get(name)
        if not per:
            continue
        parts = []
        for sc, groups in per.items():
            if sum(groups["all"]) == 0:
                continue
            s_all = _slot_share(groups["all"])
            s_col = _slot_share(groups["collision"]) if sum(groups["collision"]) else None
            txt = f"{sc}: off-CURRENT {100 * (1 - s_all[0]):.1f} % of frames"
            if s_col is not None:
                txt += f" ({100 * (1 - s_col[0]):.1f} % in episodes that end in a collision)"
            parts.append(txt)
        if parts:
            lines.append(f"- **{NAMES.get(name, name)}, closed loop:** " + "; ".join(parts) + ".")
    st = diag.get("stps", {})
    if st:
        lines.append(
            "- **STPS:** the snapped target moves the expert trajectory by "
            + "; ".join(
                f"{g.replace('_', ' ')} {v['move_mean']:.2f} m on average "
                f"(max {v['move_max']:.2f} m, {100 * v['snapped_frac']:.0f} % of steps snapped)"
                for g, v in st.items()
                if v["frames"]
            )
            + "."
        )
    nt = diag.get("ntps", {})
    for name in ("all", "all_unw", "all_ego"):
        entries = nt.get(name)
        if not entries:
            continue
        parts = []
        for g in ("merge_ramp_end", "merge_other", "overtake", "highway"):
            act = _ntps_mean(entries, g, "active_frac")
            dx, dy = _ntps_mean(entries, g, "dx_mean"), _ntps_mean(entries, g, "dy_mean")
            parts.append(
                f"{g.replace('_', ' ')}: active in {100 * act:.1f} % of frames, mean descent "
                f"step ({dx:+.3f}, {dy:+.3f}) per frame (x forward, y left)"
            )
        lines.append(f"- **NTPS in {NAMES.get(name, name)} (`val`):** " + "; ".join(parts) + ".")
    counts = diag.get("class_counts", {})
    if "all" in counts:
        c = np.asarray(counts["all"], dtype=float)
        w = c.sum() / np.maximum(c, 1)
        lines.append(
            "- **Class weights of All (inverse frequency of the training labels):** "
            + " / ".join(f"{v:.2f}" for v in w)
            + " for CURRENT / LEFT / RIGHT."
        )
    return lines


def tables(diag: dict[str, Any]) -> str:
    """Confusion matrices and the per-group tables, in Markdown."""
    lines = [
        "Confusion on `val` (rows: the target-lane label; columns: the slot chosen), summed "
        "over each model's seeds:",
        "",
    ]
    for name, conf in diag["confusion"].items():
        lines += [
            f"**{NAMES.get(name, name)}**",
            "",
            "| label \\ chosen | " + " | ".join(SLOTS) + " |",
            "|---|---|---|---|",
        ]
        for lab, row in zip((*SLOTS, "none (IGNORE)"), conf, strict=True):
            lines.append(f"| {lab} | " + " | ".join(str(v) for v in row) + " |")
        lines.append("")
    st = diag.get("stps", {})
    if st:
        lines += [
            f"STPS target vs the expert trajectory per frame group ('merge ramp end': a static "
            f"obstacle within {diag['ramp_end_m']:.0f} m ahead in the ego's lane):",
            "",
            "| frames | n | labels CURRENT / LEFT / RIGHT / none | steps snapped | mean move m "
            "| max move m |",
            "|---|---|---|---|---|---|",
        ]
        for g, v in st.items():
            lines.append(
                f"| {g} | {v['frames']} | {' / '.join(str(x) for x in v['labels'])} "
                f"| {100 * v['snapped_frac']:.0f} % | {v['move_mean']:.3f} | {v['move_max']:.2f} |"
            )
        lines.append("")
    nt = diag.get("ntps", {})
    if nt:
        lines += [
            "NTPS on `val` (mean over seeds): the share of frames with an overlapping step and "
            "the mean descent step of the supervised plan (summed over its steps; ego frame):",
            "",
            "| model | frames | active | mean step x (forward) | mean step y (left) |",
            "|---|---|---|---|---|",
        ]
        for name, entries in nt.items():
            for g in entries[0]:
                lines.append(
                    f"| {NAMES.get(name, name)} | {g} | "
                    f"{100 * _ntps_mean(entries, g, 'active_frac'):.1f} % "
                    f"| {_ntps_mean(entries, g, 'dx_mean'):+.4f} "
                    f"| {_ntps_mean(entries, g, 'dy_mean'):+.4f} |"
                )
    return "\n".join(lines)
