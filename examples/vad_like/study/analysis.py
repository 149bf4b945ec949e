"""From finished runs to numbers: the compact bundle, per-model outcomes, the contrasts.

:func:`collect` gathers everything finished under a study directory into one JSON-friendly
bundle (committed as ``results/study.json``); :func:`analyse` is a pure function of a
bundle, so ``--report-only`` re-derives every number from the committed file.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..stats import (
    contrast_interval,
    crossed_bootstrap,
    crossed_bootstrap_contrast,
    sign_test,
    t_interval,
)
from .config import ABILITY, StudyConfig, outcomes_of
from .runner import ROW_KEYS, eval_path, run_dir

__all__ = ["analyse", "collect", "contrast", "matrix", "outcome", "verdict"]

REFERENCES = ("expert", "lane_keep_pure_pursuit")
_SUMMARY_KEYS = (
    "train_s",
    "train_cpu_s",
    "epochs_run",
    "best_epoch",
    "best_val_loss",
    "samples_per_s",
    "class_counts",
    "val_loss_curve",
)


def collect(cfg: StudyConfig, out: Path) -> dict[str, Any]:
    """Everything finished under ``out`` as one compact bundle.

    ``episodes[policy]`` holds one row per closed-loop episode (the values of
    ``columns``); ``runs[name][seed]`` each model's training summary and closed-loop
    seconds; ``timings`` the study's own ``timings.json``; ``machines`` the machines its
    calls ran on (``machines.json``), where recorded.
    """
    timings = out / "timings.json"
    machines = out / "machines.json"
    bundle: dict[str, Any] = {
        "config": cfg.to_dict(),
        "timings": json.loads(timings.read_text()) if timings.exists() else {},
        "machines": json.loads(machines.read_text()) if machines.exists() else [],
        "columns": list(ROW_KEYS),
        "episodes": {},
        "runs": {},
    }
    for name in REFERENCES:
        p = out / "eval" / f"{name}.json"
        if p.exists():
            data = json.loads(p.read_text())
            bundle["episodes"][name] = [[r.get(k) for k in ROW_KEYS] for r in data["rows"]]
            bundle["runs"][name] = {"eval_s": data.get("eval_s")}
    for spec in cfg.runs:
        for seed in range(cfg.seeds_of(spec)):
            s = run_dir(out, spec, seed) / "summary.json"
            p = eval_path(out, spec, seed)
            if not (s.exists() and p.exists()):
                continue
            info = json.loads(s.read_text())
            keep = {k: info.get(k) for k in _SUMMARY_KEYS}
            keep["val"] = {
                k: info["val"].get(k) for k in ("l2_avg_2s", "l2_clean_avg_2s", "lane_acc")
            }
            data = json.loads(p.read_text())
            keep["eval_s"] = data.get("eval_s")
            keep["eval_cpu_s"] = data.get("eval_cpu_s")
            keep["stage_s"] = data.get("stage_s")
            bundle["runs"].setdefault(spec.name, {})[str(seed)] = keep
            bundle["episodes"].setdefault(spec.name, []).extend(
                [[r.get(k) for k in ROW_KEYS] for r in data["rows"]]
            )
    return bundle


def matrix(
    bundle: dict[str, Any], policy: str, scenarios: Sequence[str], metric: str
) -> tuple[np.ndarray, list[Any], list[tuple[str, int]]]:
    """(seeds, episodes) matrix of ``metric`` of ``policy`` on ``scenarios``.

    Only seeds that drove every episode are kept; a reference policy has one row (seed
    None). ``route_completion`` is a percentage; the 0/1 outcomes are fractions.
    """
    cols = bundle["columns"]
    i_sc, i_seed, i_ts, i_m = (cols.index(c) for c in ("scenario", "seed", "train_seed", metric))
    rows = [r for r in bundle["episodes"].get(policy, []) if r[i_sc] in scenarios]
    episodes = sorted({(r[i_sc], int(r[i_seed])) for r in rows})
    table: dict[Any, dict[tuple[str, int], float]] = {}
    for r in rows:
        table.setdefault(r[i_ts], {})[(r[i_sc], int(r[i_seed]))] = float(r[i_m])
    seeds = sorted(
        (s for s in table if len(table[s]) == len(episodes)), key=lambda s: (s is None, s)
    )
    if not seeds or not episodes:
        return np.zeros((0, 0)), [], []
    return np.array([[table[s][e] for e in episodes] for s in seeds]), seeds, episodes


def outcome(
    bundle: dict[str, Any], policy: str, scenarios: Sequence[str], metric: str
) -> dict[str, Any] | None:
    """Mean of ``metric``, its t-interval over the seed means and the crossed bootstrap."""
    m, seeds, episodes = matrix(bundle, policy, scenarios, metric)
    if m.size == 0:
        return None
    per_seed = m.mean(axis=1)
    n_boot = int(bundle["config"]["bootstrap"])
    return {
        "mean": float(m.mean()),
        "per_seed": [float(v) for v in per_seed],
        "seeds": len(seeds),
        "episodes": len(episodes),
        "t": t_interval(per_seed).as_dict(),
        "boot": crossed_bootstrap(m, n=n_boot, seed=0).as_dict(),
    }


def contrast(bundle: dict[str, Any], spec: dict[str, Any]) -> dict[str, Any] | None:
    """A declared contrast (a :class:`~examples.vad_like.study.config.Contrast` as a dict)."""
    mats = []
    for run, _ in spec["terms"]:
        m, seeds, episodes = matrix(bundle, run, spec["scenarios"], spec["metric"])
        if m.size == 0:
            return None
        mats.append((m, seeds, episodes))
    if any(e != mats[0][2] for _, _, e in mats):
        return None
    weights = [float(w) for _, w in spec["terms"]]
    groups = [m.mean(axis=1) for m, _, _ in mats]
    n_boot = int(bundle["config"]["bootstrap"])
    welch = contrast_interval(groups, weights)
    boot = crossed_bootstrap_contrast([m for m, _, _ in mats], weights, n=n_boot, seed=0)
    res: dict[str, Any] = {
        **spec,
        "value": welch.mean,
        "welch": welch.as_dict(),
        "boot": boot.as_dict(),
        "seeds": [len(s) for _, s, _ in mats],
        "episodes": len(mats[0][2]),
    }
    if len(mats) == 2:  # seed-by-seed wins of the first over the second (sign test)
        (ma, sa, _), (mb, sb, _) = mats
        pa, pb = dict(zip(sa, ma.mean(1), strict=True)), dict(zip(sb, mb.mean(1), strict=True))
        common = [s for s in sa if s in pb]
        sign = 1.0 if weights[0] > 0 else -1.0
        wins = sum(1 for s in common if sign * (pa[s] - pb[s]) > 0)
        losses = sum(1 for s in common if sign * (pa[s] - pb[s]) < 0)
        res.update(seed_wins=wins, seed_losses=losses, sign_p=sign_test(wins, losses))
    res["verdict"] = verdict(res)
    return res


def verdict(c: dict[str, Any] | None) -> str:
    """Plain words for a contrast: a direction only when both intervals exclude 0."""
    if c is None:
        return "not measured"
    lo = min(c["welch"]["low"], c["boot"]["low"])
    hi = max(c["welch"]["high"], c["boot"]["high"])
    if lo > 0:
        return "positive (both intervals above 0)"
    if hi < 0:
        return "negative (both intervals below 0)"
    if c["boot"]["low"] > 0 or c["welch"]["low"] > 0:
        return "inconclusive (one interval above 0, the other includes 0)"
    if c["boot"]["high"] < 0 or c["welch"]["high"] < 0:
        return "inconclusive (one interval below 0, the other includes 0)"
    return "no detectable difference (both intervals include 0)"


def analyse(bundle: dict[str, Any]) -> dict[str, Any]:
    """Per-policy outcomes and every declared contrast; a pure function of the bundle.

    Outcomes: every metric of the world's outcome set (:func:`.config.outcomes_of`) per
    scenario and on the pooled group ``ability`` (the configuration's ``ability``:
    Merging+Overtaking in highway-env; bundles written before it existed are highway's).
    """
    cfg = bundle["config"]
    scenarios = [s for s, _ in cfg["test_episodes"]]
    groups = {sc: [sc] for sc in scenarios}
    ability = list(cfg.get("ability") or ABILITY)
    if all(s in scenarios for s in ability):
        groups["ability"] = ability
    metrics = outcomes_of(cfg.get("world", "highway"))
    outcomes: dict[str, Any] = {}
    for policy in bundle["episodes"]:
        outcomes[policy] = {
            g: {m: outcome(bundle, policy, scs, m) for m in metrics} for g, scs in groups.items()
        }
    contrasts = {}
    for spec in cfg["contrasts"]:
        c = contrast(bundle, spec)
        if c is not None:
            contrasts[spec["name"]] = c
    return {"outcomes": outcomes, "contrasts": contrasts, "groups": groups}
