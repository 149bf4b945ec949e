"""The study's pictures (matplotlib, Agg): contrasts, per-seed success, a merge episode.

* ``contrasts.png`` -- a forest plot of every contrast with both intervals (Welch thick,
  bootstrap thin), coloured by role (primary, secondary, post-hoc);
* ``per_seed.png`` -- each model's Merging+Overtaking success per training seed (dots),
  its mean and t-interval;
* ``merge_episode.png`` -- one held-out merge episode driven by PGS_Base, PGS_All and
  PGS_All with the ego dynamics (training seed 0 of each), side by side: the first test
  episode, in seed order, on which the three end differently (a selection by outcome,
  said so in the caption). Its trajectories are kept in ``results/merge_episode.json``,
  so the figure redraws without the checkpoints.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..closed_loop import ModelPolicy, run_episode
from ..episodes import EpisodeConfig
from ..model import load_checkpoint
from .config import NAMES, PERCENT_METRICS, StudyConfig
from .runner import eval_path, run_dir, write_json

__all__ = [
    "EPISODE_POLICIES",
    "draw_all",
    "draw_contrasts",
    "draw_episode",
    "draw_per_seed",
    "record_episode",
    "recorded_or_committed",
]

EPISODE_POLICIES = ("base", "all", "all_ego")
_ROLE_COLOUR = {"primary": "#c0392b", "secondary": "#2c3e50", "post-hoc": "#8e44ad"}


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_contrasts(res: dict[str, Any], path: Path) -> None:
    """Forest plot of ``res["contrasts"]`` (points, Welch and bootstrap intervals)."""
    plt = _plt()
    cs = list(res["contrasts"].values())
    if not cs:
        return
    fig, ax = plt.subplots(figsize=(9, 0.42 * len(cs) + 1.4))
    for i, c in enumerate(reversed(cs)):
        scale = 1.0 if c["metric"] in PERCENT_METRICS else 100.0
        col = _ROLE_COLOUR[c["role"]]
        ax.plot([scale * c["boot"]["low"], scale * c["boot"]["high"]], [i, i], color=col, lw=1)
        ax.plot(
            [scale * c["welch"]["low"], scale * c["welch"]["high"]],
            [i, i],
            color=col,
            lw=4,
            alpha=0.6,
        )
        ax.plot(scale * c["value"], i, "o", color=col)
    ax.axvline(0.0, color="0.5", lw=0.8, ls="--")
    ax.set_yticks(range(len(cs)))
    ax.set_yticklabels(
        [f"[{c['role']}] {c['name']} ({c['metric']})" for c in reversed(cs)], fontsize=7
    )
    ax.set_xlabel("points (Welch 95 %: thick; crossed bootstrap 95 %: thin)")
    ax.set_title("Contrasts, same test episodes for every model")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_per_seed(
    bundle: dict[str, Any],
    res: dict[str, Any],
    path: Path,
    ylabel: str = "Merging+Overtaking success, %",
) -> None:
    """Each model's pooled success per training seed, with its mean and t-interval."""
    plt = _plt()
    names = [r["name"] for r in bundle["config"]["runs"] if r["name"] in res["outcomes"]]
    names = [n for n in names if res["outcomes"][n].get("ability", {}).get("b2d_success")]
    if not names:
        return
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(names)), 4))
    for i, n in enumerate(names):
        o = res["outcomes"][n]["ability"]["b2d_success"]
        ys = 100 * np.asarray(o["per_seed"])
        xs = i + np.linspace(-0.15, 0.15, len(ys))
        ax.plot(xs, ys, "o", color="0.35", ms=4, alpha=0.8)
        ax.errorbar(
            i + 0.3,
            100 * o["mean"],
            yerr=[[100 * (o["mean"] - o["t"]["low"])], [100 * (o["t"]["high"] - o["mean"])]],
            fmt="s",
            color="#c0392b",
            capsize=3,
        )
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels([NAMES.get(n, n).replace(" + ", "\n+ ") for n in names], fontsize=7)
    ax.set_ylabel(ylabel)
    ax.set_title("Per training seed (dots), mean and 95 % t-interval (squares)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pick_episode(
    bundle: dict[str, Any],
    policies: Sequence[str] = EPISODE_POLICIES,
    scenario: str = "merge",
) -> int | None:
    """The first ``scenario`` test seed on which the policies' seed-0 models end differently."""
    cols = bundle["columns"]
    i_sc, i_seed, i_ts = cols.index("scenario"), cols.index("seed"), cols.index("train_seed")
    i_ok, i_col = cols.index("b2d_success"), cols.index("collision")
    outcome: dict[str, dict[int, tuple[bool, bool]]] = {}
    for p in policies:
        for r in bundle["episodes"].get(p, []):
            if r[i_sc] == scenario and r[i_ts] == 0:
                outcome.setdefault(p, {})[int(r[i_seed])] = (bool(r[i_ok]), bool(r[i_col]))
    if len(outcome) < len(policies):
        return None
    seeds = sorted(set.intersection(*(set(v) for v in outcome.values())))
    for s in seeds:
        if len({outcome[p][s] for p in policies}) > 1:
            return s
    return seeds[0] if seeds else None


def record_episode(
    cfg: StudyConfig,
    out: Path,
    bundle: dict[str, Any],
    policies: Sequence[str] = EPISODE_POLICIES,
    scenario: str = "merge",
) -> dict[str, Any] | None:
    """Drive the picked ``scenario`` episode with each policy's seed-0 model, recorded.

    Returns ``{"scenario", "seed", "lanes", "drives"}`` (``lanes``: the world's lane
    polylines, in its own frame; ``drives[policy]``: the ego's and the others' (x, y,
    heading) every 0.5 s and how the episode ended), or None when a model is missing.
    """
    seed = _pick_episode(bundle, policies, scenario)
    specs = {r.name: r for r in cfg.runs}
    if seed is None or any(p not in specs for p in policies):
        return None
    ref = next(
        (
            r
            for r in json.loads((out / "eval" / "expert.json").read_text())["rows"]
            if r["scenario"] == scenario and int(r["seed"]) == seed
        ),
        None,
    )
    if ref is None:
        return None
    episode_cfg = EpisodeConfig(
        duration=cfg.duration, controller=cfg.controller, record=True, world=cfg.world
    )
    drives = {}
    for p in policies:
        ckpt = run_dir(out, specs[p], 0) / "checkpoint.pt"
        if not ckpt.exists() or not eval_path(out, specs[p], 0).exists():
            return None
        model, _ = load_checkpoint(ckpt)
        r = run_episode(
            ModelPolicy(model, p),
            scenario,
            seed,
            episode_cfg,
            reference_distance=max(ref["progress"], 1.0),
        )
        drives[p] = {
            "ego": [s["ego"][:3].tolist() for s in r.snapshots],
            "others": [s["others"][:, :3].tolist() for s in r.snapshots],
            "collision": bool(r.metrics.collision),
            "b2d_success": bool(r.b2d_success),
            "crash_with": r.crash_with,
        }
        lanes = [ln.tolist() for ln in r.lanes]
    return {"scenario": scenario, "seed": seed, "lanes": lanes, "drives": drives}


def draw_episode(ep: dict[str, Any], path: Path) -> None:
    """The recorded merge episode, one panel per policy (highway-env's y flipped: left up)."""
    plt = _plt()
    drives = ep["drives"]
    fig, axes = plt.subplots(len(drives), 1, figsize=(10, 2.2 * len(drives)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, (p, d) in zip(axes, drives.items(), strict=True):
        for ln in ep["lanes"]:
            ln = np.asarray(ln)
            ax.plot(ln[:, 0], -ln[:, 1], color="0.85", lw=6, solid_capstyle="butt", zorder=0)
        ego = np.asarray(d["ego"])
        for t, others in enumerate(d["others"]):
            o = np.asarray(others).reshape(-1, 3)
            if t % 4 == 0 and len(o):
                ax.plot(
                    o[:, 0],
                    -o[:, 1],
                    "s",
                    color="0.45",
                    ms=3,
                    alpha=0.25 + 0.5 * t / len(d["others"]),
                )
        ax.plot(ego[:, 0], -ego[:, 1], "-", color="#c0392b", lw=2)
        ax.plot(ego[-1, 0], -ego[-1, 1], "X" if d["collision"] else "o", color="#c0392b", ms=9)
        outcome = (
            "success"
            if d["b2d_success"]
            else (f"collision with a {d['crash_with']}" if d["collision"] else "no success")
        )
        ax.set_title(f"{NAMES.get(p, p)} (training seed 0): {outcome}", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_yticks([])
    axes[-1].set_xlabel("x, m (other vehicles every 2 s, darker = later)")
    fig.suptitle(
        f"Held-out merge episode {ep['seed']}: the first test episode, in seed order, on which "
        "the three models end differently",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_all(
    bundle: dict[str, Any],
    res: dict[str, Any],
    cfg: StudyConfig,
    out: Path,
    figures: Path,
    results: Path,
) -> None:
    """Every figure into ``figures``.

    The merge episode is re-recorded when the checkpoints are under ``out``, else drawn
    from ``results/merge_episode.json``.
    """
    draw_contrasts(res, figures / "contrasts.png")
    draw_per_seed(bundle, res, figures / "per_seed.png")
    ep = recorded_or_committed(
        out, results / "merge_episode.json", lambda: record_episode(cfg, out, bundle)
    )
    if ep is not None:
        draw_episode(ep, figures / "merge_episode.png")


def recorded_or_committed(
    out: Path, path: Path, record: Callable[[], dict[str, Any] | None]
) -> dict[str, Any] | None:
    """An episode figure's data, re-recorded when the study's runs are there.

    ``record()`` (and written to ``path``) when ``out`` holds the study's runs, else the
    committed ``path``, else None.
    """
    ep = None
    if (out / "eval" / "expert.json").exists():
        ep = record()
        if ep is not None:
            write_json(path, ep, indent=None)
    if ep is None and path.exists():
        ep = json.loads(path.read_text())
    return ep
