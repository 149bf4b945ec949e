r"""The PGS ablation study (paper Table 3) in closed loop, end to end, in one command.

::

    python -m examples.vad_like.study --quick     # smoke run, a few minutes on 2 cores
    python -m examples.vad_like.study             # the full study (hours on 2 cores)
    python -m examples.vad_like.study --report-only   # tables/plots from what is finished

Steps (every result is a file under ``--out``; a rerun skips what is there, so an
interrupted study resumes where it stopped):

1. data: highway-env episodes of every scenario on the ``train`` and ``val`` seed splits,
   once per expert-noise level (``clean``, ``moderate`` = the data default, ``strong``);
   cached by :func:`examples.vad_like.dataset.generate`;
2. training: every variant of Table 3 (base, stps, stps_mtps, all, ntps, self) on the
   ``moderate`` data, every training seed, the same epochs / batch / model size; for the
   noise sweep ``base`` and ``all`` also on the ``clean`` and ``strong`` data
   (``runs/<noise>/<variant>_seed<k>/checkpoint.pt``); open-loop L2 on ``val`` per run;
3. closed loop: the clean IDM expert (reference row and reference distance), the
   lane-keeping baseline and every checkpoint on the same held-out ``test`` episodes
   (:mod:`examples.vad_like.closed_loop`; ``eval/...json``, one file per policy);
4. report: mean and 95 % CI (hierarchical bootstrap: training seeds, then episodes) per
   variant and scenario, paired differences to ``base``, ``results.json``,
   ``tables.md``, PNG plots, and ``examples/vad_like/RESULTS.md`` (full study only, or
   with ``--results-md``). The discussion section of an existing RESULTS.md (between the
   ``discussion`` markers) is kept when the file is regenerated.

Processes: ``--workers`` (default 2) trainings run side by side with one torch thread
each (one thread per process is several times faster than two threads on two busy
cores), and closed-loop episodes run in a pool of as many processes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .scenarios import DEFAULT_NOISE, SCENARIO_NAMES, ExpertNoise, split_seeds

__all__ = [
    "FULL",
    "NOISE_LEVELS",
    "QUICK",
    "StudyConfig",
    "main",
    "report",
    "run_study",
]

NOISE_LEVELS: dict[str, ExpertNoise] = {
    "clean": ExpertNoise(),
    "moderate": DEFAULT_NOISE,
    "strong": ExpertNoise(amplitude=1.0, period=4.0, turn_drift=2.5),
}
"""Expert-label noise of the sweep; ``moderate`` is the data default (0.4 m, 1 m/rad)."""

VARIANT_ORDER = ("base", "stps", "stps_mtps", "all", "ntps", "self")
PAPER_NAMES = {
    "base": "PGS_Base",
    "stps": "PGS_Base+STPS",
    "stps_mtps": "PGS_Base+STPS+MTPS",
    "all": "PGS_All",
    "ntps": "PGS_NTPS",
    "self": "PGS_self",
}
PAPER_TABLE3 = {  # Avg. L2, Merging, Overtaking, Mean (Bench2Drive, the paper's Table 3)
    "base": (0.87, 16.46, 13.33, 14.89),
    "stps": (0.78, 24.44, 26.25, 25.35),
    "stps_mtps": (0.75, 23.75, 44.44, 34.10),
    "all": (0.77, 35.00, 73.33, 54.17),
    "ntps": (0.90, 25.00, 6.67, 15.84),
    "self": (2.89, 31.25, 35.56, 33.40),
}
ABILITY_SCENARIOS = ("merge", "overtake")  # the paper's ablation abilities
DISCUSSION_START = "<!-- discussion:start -->"
DISCUSSION_END = "<!-- discussion:end -->"


@dataclass(frozen=True)
class StudyConfig:
    """Everything the study depends on (written to ``config.json``).

    Attributes:
        train_episodes: training episodes per scenario (``train`` split seeds 0..n-1).
        val_episodes: validation episodes per scenario (open-loop L2).
        test_episodes: held-out closed-loop episodes per scenario (``test`` split).
        duration: closed-loop episode length, s.
        epochs, batch_size, lr, max_steps, d_model: the training budget, equal for all.
        train_seeds: training seeds of every variant.
        variants: the Table 3 variants.
        scenarios: closed-loop scenarios of the main ablation.
        main_noise: the expert noise of the main ablation.
        sweep_noises: noise levels of the sweep.
        sweep_variants: variants of the sweep.
        sweep_scenarios: closed-loop scenarios of the sweep.
        controller: trajectory follower (``pid`` or ``pure_pursuit``).
        rollout_scenarios: scenarios drawn in the qualitative figure.
        bootstrap: bootstrap replicates.
    """

    train_episodes: int = 24
    val_episodes: int = 6
    test_episodes: int = 20
    duration: float = 30.0
    epochs: int = 8
    batch_size: int = 64
    lr: float = 1e-3
    max_steps: int | None = None
    d_model: int = 64
    train_seeds: tuple[int, ...] = (0, 1, 2)
    variants: tuple[str, ...] = VARIANT_ORDER
    scenarios: tuple[str, ...] = SCENARIO_NAMES
    main_noise: str = "moderate"
    sweep_noises: tuple[str, ...] = ("clean", "moderate", "strong")
    sweep_variants: tuple[str, ...] = ("base", "all")
    sweep_scenarios: tuple[str, ...] = ABILITY_SCENARIOS
    controller: str = "pid"
    rollout_scenarios: tuple[str, ...] = ("overtake", "merge")
    bootstrap: int = 2000

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly copy."""
        return dataclasses.asdict(self)


FULL = StudyConfig()
QUICK = StudyConfig(
    train_episodes=3,
    val_episodes=1,
    test_episodes=2,
    duration=15.0,
    epochs=1,
    max_steps=12,
    d_model=32,
    train_seeds=(0, 1),
    bootstrap=500,
)


# ----------------------------------------------------------------------------- helpers
def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, default=_json_default))
    os.replace(tmp, path)


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _log(msg: str) -> None:
    print(f"[study {time.strftime('%H:%M:%S')}] {msg}", flush=True)


class _Timer:
    """Accumulates wall time per stage in ``timings.json`` (kept across resumes)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, float] = json.loads(path.read_text()) if path.exists() else {}

    def add(self, stage: str, seconds: float) -> None:
        self.data[stage] = round(self.data.get(stage, 0.0) + seconds, 1)
        _write_json(self.path, self.data)


def _run_dir(out: Path, noise: str, variant: str, seed: int) -> Path:
    return out / "runs" / noise / f"{variant}_seed{seed}"


def _eval_path(out: Path, noise: str, variant: str, seed: int) -> Path:
    return out / "eval" / noise / f"{variant}_seed{seed}.json"


# ----------------------------------------------------------------------------- stages
def _data(cfg: StudyConfig, noise: str, split: str, workers: int) -> Any:
    from .dataset import generate
    from .scenarios import SCENARIOS

    n = cfg.train_episodes if split == "train" else cfg.val_episodes
    return generate(
        SCENARIOS,
        split_seeds(split, n),
        noise=NOISE_LEVELS[noise],
        workers=workers,
        progress=False,
    )


_TRAIN_DATA: dict[str, Any] = {}


def _train_job(args: tuple[StudyConfig, str, str, int, str]) -> dict[str, Any]:
    import torch

    from .evaluate import evaluate_model
    from .train import TrainConfig, train

    cfg, noise, variant, seed, out = args
    torch.set_num_threads(1)
    train_data, val_data = _TRAIN_DATA[noise]
    run_dir = _run_dir(Path(out), noise, variant, seed)
    tcfg = TrainConfig(
        variant=variant,
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        seed=seed,
        max_steps=cfg.max_steps,
        out=str(run_dir.parent),
        run_name=run_dir.name,
        progress=False,
        model={"d_model": cfg.d_model},
    )
    t0 = time.perf_counter()
    summary = train(tcfg, train_data, None)
    wall = time.perf_counter() - t0
    openloop = evaluate_model(summary["model"], val_data).summary()
    info = {
        "noise": noise,
        "variant": variant,
        "seed": seed,
        "wall_s": round(wall, 1),
        "class_counts": summary["class_counts"],
        "final_train": summary["history"][-1]["train"] if summary["history"] else {},
        "val": openloop,
    }
    _write_json(run_dir / "summary.json", info)
    return info


def _train_all(
    cfg: StudyConfig, out: Path, jobs: list[tuple[str, str, int]], workers: int, timer: _Timer
) -> None:
    todo = [j for j in jobs if not (_run_dir(out, *j) / "summary.json").exists()]
    if not todo:
        return
    for noise in sorted({j[0] for j in todo}):
        if noise not in _TRAIN_DATA:
            t0 = time.perf_counter()
            _TRAIN_DATA[noise] = (
                _data(cfg, noise, "train", workers),
                _data(cfg, noise, "val", workers),
            )
            timer.add("data_s", time.perf_counter() - t0)
            n = int(_TRAIN_DATA[noise][0]["centerlines"].shape[0])
            _log(f"data {noise}: {n} training samples")
    t0 = time.perf_counter()
    args = [(cfg, noise, variant, seed, str(out)) for noise, variant, seed in todo]
    _log(f"training {len(args)} runs: {[f'{a[1]}/{a[2]}/s{a[3]}' for a in args]}")
    if workers > 1 and len(args) > 1:
        with mp.get_context("fork").Pool(min(workers, len(args))) as pool:
            for info in pool.imap_unordered(_train_job, args):
                _log(
                    f"trained {info['noise']}/{info['variant']}/s{info['seed']} "
                    f"in {info['wall_s']} s, val avg L2 {info['val']['l2_avg_2s']:.3f}"
                )
    else:
        for a in args:
            info = _train_job(a)
            _log(f"trained {info['noise']}/{info['variant']}/s{info['seed']} in {info['wall_s']} s")
    timer.add("train_s", time.perf_counter() - t0)


def _episodes(cfg: StudyConfig, scenarios: Sequence[str]) -> list[tuple[str, int]]:
    seeds = split_seeds("test", cfg.test_episodes)
    return [(sc, s) for sc in scenarios for s in seeds]


def _episode_cfg(cfg: StudyConfig) -> Any:
    from .closed_loop import EpisodeConfig

    return EpisodeConfig(duration=cfg.duration, controller=cfg.controller)


def _evaluate_policy(
    cfg: StudyConfig,
    path: Path,
    spec: Any,
    episodes: list[tuple[str, int]],
    refs: dict[tuple[str, int], float] | None,
    workers: int,
    timer: _Timer,
    *,
    controller: str | None = None,
) -> list[dict[str, Any]]:
    from .closed_loop import evaluate

    if path.exists():
        return json.loads(path.read_text())
    t0 = time.perf_counter()
    ep_cfg = _episode_cfg(cfg)
    if controller is not None:
        ep_cfg = dataclasses.replace(ep_cfg, controller=controller)
    results = evaluate(spec, episodes, ep_cfg, references=refs, workers=workers)
    rows = [r.as_dict() for r in results]
    _write_json(path, rows)
    timer.add("closed_loop_s", time.perf_counter() - t0)
    ok = np.mean([r["b2d_success"] for r in rows])
    ds = np.mean([r["driving_score"] for r in rows])
    _log(f"evaluated {spec.name}: {len(rows)} episodes, success {100 * ok:.1f} %, DS {ds:.1f}")
    return rows


def run_study(cfg: StudyConfig, out: Path, *, workers: int = 2) -> None:
    """Run (or resume) every stage of the study (see the module docstring)."""
    from .closed_loop import PolicySpec

    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    if cfg_path.exists() and json.loads(cfg_path.read_text()) != json.loads(
        json.dumps(cfg.to_dict())
    ):
        raise SystemExit(f"{out} holds a study with another configuration; use another --out")
    _write_json(cfg_path, cfg.to_dict())
    timer = _Timer(out / "timings.json")
    all_scenarios = list(dict.fromkeys([*cfg.scenarios, *cfg.sweep_scenarios]))
    episodes = _episodes(cfg, all_scenarios)

    # Reference rows first: they are cheap and every policy needs the expert's distance.
    expert = _evaluate_policy(
        cfg,
        out / "eval" / "expert.json",
        PolicySpec("expert", name="expert"),
        episodes,
        None,
        workers,
        timer,
    )
    refs = {(r["scenario"], r["seed"]): max(r["progress"], 1.0) for r in expert}
    main_eps = _episodes(cfg, cfg.scenarios)
    _evaluate_policy(
        cfg,
        out / "eval" / "lane_keep.json",
        PolicySpec("lane_keep", name="lane_keep"),
        main_eps,
        refs,
        workers,
        timer,
    )
    # The same baseline with the other follower: how much of a failure is the controller's.
    other = "pure_pursuit" if cfg.controller == "pid" else "pid"
    _evaluate_policy(
        cfg,
        out / "eval" / f"lane_keep_{other}.json",
        PolicySpec("lane_keep", name=f"lane_keep ({other})"),
        main_eps,
        refs,
        workers,
        timer,
        controller=other,
    )

    # One training seed at a time, the ablation then the noise sweep (the main noise level
    # is shared with the ablation), so that partial results are complete rows.
    sweep_only = [n for n in cfg.sweep_noises if n != cfg.main_noise]
    sweep_eps = _episodes(cfg, cfg.sweep_scenarios)
    for seed in cfg.train_seeds:
        jobs = [(cfg.main_noise, v, seed) for v in cfg.variants]
        _train_all(cfg, out, jobs, workers, timer)
        for v in cfg.variants:
            ckpt = _run_dir(out, cfg.main_noise, v, seed) / "checkpoint.pt"
            spec = PolicySpec("model", str(ckpt), name=v, train_seed=seed)
            _evaluate_policy(
                cfg,
                _eval_path(out, cfg.main_noise, v, seed),
                spec,
                main_eps,
                refs,
                workers,
                timer,
            )
        jobs = [(n, v, seed) for n in sweep_only for v in cfg.sweep_variants]
        _train_all(cfg, out, jobs, workers, timer)
        for noise, v, _ in jobs:
            ckpt = _run_dir(out, noise, v, seed) / "checkpoint.pt"
            spec = PolicySpec("model", str(ckpt), name=f"{v}@{noise}", train_seed=seed)
            _evaluate_policy(
                cfg, _eval_path(out, noise, v, seed), spec, sweep_eps, refs, workers, timer
            )


# ----------------------------------------------------------------------------- report
@dataclass
class _Cell:
    mean: float
    low: float
    high: float
    n: int

    def fmt(self, scale: float = 1.0, digits: int = 1) -> str:
        if self.n == 0:
            return "-"
        return (
            f"{scale * self.mean:.{digits}f} "
            f"[{scale * self.low:.{digits}f}, {scale * self.high:.{digits}f}]"
        )

    def as_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "low": self.low, "high": self.high, "n": self.n}


def _ci(rows: list[dict[str, Any]], key: str, n_boot: int) -> _Cell:
    """Hierarchical bootstrap (training seeds, then episodes) of ``key`` over ``rows``."""
    from .metrics import hierarchical_bootstrap_ci

    groups: dict[Any, list[float]] = {}
    for r in rows:
        groups.setdefault(r.get("train_seed"), []).append(float(r[key]))
    ci = hierarchical_bootstrap_ci(list(groups.values()), n=n_boot, seed=0)
    return _Cell(ci.mean, ci.low, ci.high, ci.n_values)


def _paired_diff(
    rows: list[dict[str, Any]], base: list[dict[str, Any]], key: str, n_boot: int
) -> _Cell:
    """CI of ``variant - base`` on the same episodes, paired by training-seed index."""
    from .metrics import hierarchical_bootstrap_ci

    base_seeds = sorted({r.get("train_seed") for r in base}, key=lambda s: (s is None, s))
    seeds = sorted({r.get("train_seed") for r in rows}, key=lambda s: (s is None, s))
    groups = []
    for s, bs in zip(seeds, base_seeds, strict=False):
        b = {(r["scenario"], r["seed"]): float(r[key]) for r in base if r.get("train_seed") == bs}
        groups.append(
            [
                float(r[key]) - b[(r["scenario"], r["seed"])]
                for r in rows
                if r.get("train_seed") == s and (r["scenario"], r["seed"]) in b
            ]
        )
    ci = hierarchical_bootstrap_ci(groups, n=n_boot, seed=0)
    return _Cell(ci.mean, ci.low, ci.high, ci.n_values)


def _load_rows(out: Path, noise: str, variant: str, seeds: Sequence[int]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for s in seeds:
        p = _eval_path(out, noise, variant, s)
        if p.exists():
            rows += json.loads(p.read_text())
    return rows


def _openloop(out: Path, noise: str, variant: str, seeds: Sequence[int]) -> dict[str, Any]:
    vals = []
    for s in seeds:
        p = _run_dir(out, noise, variant, s) / "summary.json"
        if p.exists():
            vals.append(json.loads(p.read_text()))
    if not vals:
        return {}
    l2 = [v["val"]["l2_avg_2s"] for v in vals]
    l2c = [v["val"]["l2_clean_avg_2s"] for v in vals]
    acc = [v["val"]["lane_acc"] for v in vals]
    return {
        "seeds": len(vals),
        "l2_avg_2s": float(np.mean(l2)),
        "l2_avg_2s_std": float(np.std(l2)),
        "l2_clean_avg_2s": float(np.mean(l2c)),
        "lane_acc": float(np.mean(acc)),
        "train_wall_s": float(np.mean([v["wall_s"] for v in vals])),
    }


def _summarise(rows: list[dict[str, Any]], scenarios: Sequence[str], n_boot: int) -> dict:
    per: dict[str, Any] = {}
    for sc in [*scenarios, "all"]:
        sub = [r for r in rows if sc == "all" or r["scenario"] == sc]
        if sc == "all":
            sub = [r for r in sub if r["scenario"] in scenarios]
        per[sc] = {
            k: _ci(sub, k, n_boot).as_dict()
            for k in (
                "b2d_success",
                "success",
                "driving_score",
                "route_completion",
                "collision",
                "off_road",
                "lane_departure_time",
                "mean_speed",
            )
        }
    abil = [r for r in rows if r["scenario"] in ABILITY_SCENARIOS]
    per["ability_mean"] = {
        "b2d_success": _ci(abil, "b2d_success", n_boot).as_dict(),
        "driving_score": _ci(abil, "driving_score", n_boot).as_dict(),
    }
    per["train_seeds"] = sorted(
        {r.get("train_seed") for r in rows if r.get("train_seed") is not None}
    )
    per["episodes"] = len(rows)
    return per


def _c(d: dict[str, float] | None) -> _Cell:
    if not d:
        return _Cell(0.0, 0.0, 0.0, 0)
    return _Cell(d["mean"], d["low"], d["high"], int(d["n"]))


def report(cfg: StudyConfig, out: Path, *, results_md: Path | None = None) -> dict[str, Any]:
    """Aggregate whatever is finished under ``out``: JSON, Markdown tables, PNG plots."""
    n_boot = cfg.bootstrap
    res: dict[str, Any] = {"config": cfg.to_dict(), "policies": {}, "sweep": {}, "diff": {}}
    expert_p = out / "eval" / "expert.json"
    expert = json.loads(expert_p.read_text()) if expert_p.exists() else []
    lk_p = out / "eval" / "lane_keep.json"
    lane_keep = json.loads(lk_p.read_text()) if lk_p.exists() else []
    sc = list(cfg.scenarios)
    if expert:
        res["policies"]["expert"] = _summarise(
            [r for r in expert if r["scenario"] in sc], sc, n_boot
        )
    if lane_keep:
        res["policies"]["lane_keep"] = _summarise(lane_keep, sc, n_boot)
    for other in ("pure_pursuit", "pid"):
        p_other = out / "eval" / f"lane_keep_{other}.json"
        if other != cfg.controller and p_other.exists():
            res["policies"][f"lane_keep ({other})"] = _summarise(
                json.loads(p_other.read_text()), sc, n_boot
            )
    rows_by_variant: dict[str, list[dict[str, Any]]] = {}
    for v in cfg.variants:
        rows = _load_rows(out, cfg.main_noise, v, cfg.train_seeds)
        if rows:
            rows_by_variant[v] = rows
            res["policies"][v] = _summarise(rows, sc, n_boot)
            res["policies"][v]["openloop"] = _openloop(out, cfg.main_noise, v, cfg.train_seeds)
    if "base" in rows_by_variant:
        for v, rows in rows_by_variant.items():
            if v == "base":
                continue
            res["diff"][v] = {
                group: {
                    k: _paired_diff(
                        [r for r in rows if r["scenario"] in members],
                        [r for r in rows_by_variant["base"] if r["scenario"] in members],
                        k,
                        n_boot,
                    ).as_dict()
                    for k in ("b2d_success", "driving_score", "collision")
                }
                for group, members in (("all", sc), ("ability", ABILITY_SCENARIOS))
            }
    for noise in cfg.sweep_noises:
        for v in cfg.sweep_variants:
            rows = [
                r
                for r in _load_rows(out, noise, v, cfg.train_seeds)
                if r["scenario"] in cfg.sweep_scenarios
            ]
            if rows:
                summary = _summarise(rows, list(cfg.sweep_scenarios), n_boot)
                summary["openloop"] = _openloop(out, noise, v, cfg.train_seeds)
                res["sweep"][f"{v}@{noise}"] = summary
    timings_p = out / "timings.json"
    res["timings"] = json.loads(timings_p.read_text()) if timings_p.exists() else {}
    res["trained_runs"] = (
        sorted(
            str(p.parent.relative_to(out / "runs")) for p in (out / "runs").glob("*/*/summary.json")
        )
        if (out / "runs").exists()
        else []
    )
    _write_json(out / "results.json", res)
    tables = _tables(cfg, res)
    (out / "tables.md").write_text(tables)
    figures = _figures(cfg, out, res)
    if results_md is not None:
        _results_md(cfg, out, res, tables, figures, results_md)
    return res


def _other_lk(pol: dict[str, Any]) -> list[str]:
    return [n for n in pol if n.startswith("lane_keep (")]


def _tables(cfg: StudyConfig, res: dict[str, Any]) -> str:
    pol = res["policies"]
    names = [n for n in ("expert", "lane_keep", *_other_lk(pol), *cfg.variants) if n in pol]
    ab = [s for s in ABILITY_SCENARIOS if s in cfg.scenarios]
    lines = [
        "### Table 3 in closed loop: success rate % (Bench2Drive-style), mean [95 % CI]",
        "",
        "| policy | seeds | Avg. L2 2 s (val) | Merging | Overtaking | **Mean** | Give Way "
        "(intersection) | all 5 scenarios | Driving Score (all) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n in names:
        p = pol[n]
        ol = p.get("openloop") or {}
        l2 = f"{ol['l2_avg_2s']:.3f}" if ol else "-"
        seeds = str(len(p.get("train_seeds", []))) if n in cfg.variants else "-"
        cells = [
            _c(p.get(s, {}).get("b2d_success")).fmt(100) if s in p else "-"
            for s in ("merge", "overtake")
        ]
        mean = _c(p["ability_mean"]["b2d_success"]).fmt(100) if ab else "-"
        gw = _c(p["intersection"]["b2d_success"]).fmt(100) if "intersection" in p else "-"
        label = PAPER_NAMES.get(n, n)
        lines.append(
            f"| {label} | {seeds} | {l2} | {cells[0]} | {cells[1]} | **{mean}** | {gw} "
            f"| {_c(p['all']['b2d_success']).fmt(100)} | {_c(p['all']['driving_score']).fmt()} |"
        )
    lines += [
        "",
        "### Per scenario: success % / Driving Score / route completion % / collision %",
        "",
        "| policy | " + " | ".join(cfg.scenarios) + " |",
        "|---|" + "---|" * len(cfg.scenarios),
    ]
    for n in names:
        p = pol[n]
        cells = []
        for s in cfg.scenarios:
            if s not in p or p[s]["b2d_success"]["n"] == 0:
                cells.append("-")
                continue
            cells.append(
                f"{100 * p[s]['b2d_success']['mean']:.0f} / {p[s]['driving_score']['mean']:.1f}"
                f" / {p[s]['route_completion']['mean']:.0f} / {100 * p[s]['collision']['mean']:.0f}"
            )
        lines.append(f"| {PAPER_NAMES.get(n, n)} | " + " | ".join(cells) + " |")
    if res["diff"]:
        lines += [
            "",
            "### Paired difference to PGS_Base on the same episodes, mean [95 % CI]",
            "",
            "| variant | Δ success % (Merging+Overtaking) | Δ success % (all) | Δ DS (all) "
            "| Δ collision % (all) |",
            "|---|---|---|---|---|",
        ]
        for v, d in res["diff"].items():
            lines.append(
                f"| {PAPER_NAMES.get(v, v)} | {_c(d['ability']['b2d_success']).fmt(100)} "
                f"| {_c(d['all']['b2d_success']).fmt(100)} | {_c(d['all']['driving_score']).fmt()} "
                f"| {_c(d['all']['collision']).fmt(100)} |"
            )
    if res["sweep"]:
        lines += [
            "",
            "### Expert-noise sweep (" + " + ".join(cfg.sweep_scenarios) + "), mean [95 % CI]",
            "",
            "| noise | variant | seeds | Avg. L2 2 s (val, noisy label) | L2 to clean expert "
            "| success % | Driving Score | collision % |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for noise in cfg.sweep_noises:
            for v in cfg.sweep_variants:
                key = f"{v}@{noise}"
                if key not in res["sweep"]:
                    continue
                p = res["sweep"][key]
                ol = p.get("openloop") or {}
                lines.append(
                    f"| {noise} | {PAPER_NAMES.get(v, v)} | {len(p['train_seeds'])} "
                    f"| {ol.get('l2_avg_2s', float('nan')):.3f} "
                    f"| {ol.get('l2_clean_avg_2s', float('nan')):.3f} "
                    f"| {_c(p['all']['b2d_success']).fmt(100)} "
                    f"| {_c(p['all']['driving_score']).fmt()} "
                    f"| {_c(p['all']['collision']).fmt(100)} |"
                )
    lines += [
        "",
        "Paper (Bench2Drive, Table 3) for comparison: "
        + "; ".join(
            f"{PAPER_NAMES[v]} L2 {a} / Merging {m} / Overtaking {o} / Mean {mean}"
            for v, (a, m, o, mean) in PAPER_TABLE3.items()
        )
        + ".",
    ]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- figures
def _figures(cfg: StudyConfig, out: Path, res: dict[str, Any]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    pol = res["policies"]
    names = [n for n in ("expert", "lane_keep", *cfg.variants) if n in pol]
    if names:
        fig = Figure(figsize=(9, 3.4))
        for i, (metric, scale, title) in enumerate(
            (
                ("b2d_success", 100, "success rate % (all scenarios)"),
                ("driving_score", 1, "Driving Score (all scenarios)"),
            )
        ):
            ax = fig.add_subplot(1, 2, i + 1)
            cells = [_c(pol[n]["all"][metric]) for n in names]
            x = np.arange(len(names))
            mean = np.array([scale * c.mean for c in cells])
            err = np.array(
                [
                    [scale * (c.mean - c.low) for c in cells],
                    [scale * (c.high - c.mean) for c in cells],
                ]
            )
            colors = ["0.6" if n in ("expert", "lane_keep") else "tab:blue" for n in names]
            colors = [
                ("tab:orange" if n in ("all",) else c) for n, c in zip(names, colors, strict=True)
            ]
            ax.bar(x, mean, yerr=err, color=colors, capsize=3)
            ax.set_xticks(
                x,
                [PAPER_NAMES.get(n, n).replace("PGS_", "") for n in names],
                rotation=35,
                ha="right",
                fontsize=8,
            )
            ax.set_title(title, fontsize=9)
            ax.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        p = fig_dir / "ablation_bars.png"
        fig.savefig(p, dpi=90)
        paths.append(p)
    if res["sweep"]:
        fig = Figure(figsize=(5, 3.2))
        ax = fig.add_subplot(1, 1, 1)
        for j, v in enumerate(cfg.sweep_variants):
            xs, ms, lo, hi = [], [], [], []
            for i, noise in enumerate(cfg.sweep_noises):
                key = f"{v}@{noise}"
                if key in res["sweep"]:
                    c = _c(res["sweep"][key]["all"]["b2d_success"])
                    xs.append(i + 0.08 * (j - 0.5))
                    ms.append(100 * c.mean)
                    lo.append(100 * (c.mean - c.low))
                    hi.append(100 * (c.high - c.mean))
            if xs:
                ax.errorbar(
                    xs, ms, yerr=[lo, hi], marker="o", capsize=3, label=PAPER_NAMES.get(v, v)
                )
        ax.set_xticks(range(len(cfg.sweep_noises)), list(cfg.sweep_noises))
        ax.set_ylabel("success rate %")
        ax.set_title("expert-noise sweep (" + " + ".join(cfg.sweep_scenarios) + ")", fontsize=9)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = fig_dir / "noise_sweep.png"
        fig.savefig(p, dpi=90)
        paths.append(p)
    rollout = _rollout_figure(cfg, out, fig_dir)
    if rollout is not None:
        paths.append(rollout)
    return paths


def _rollout_figure(cfg: StudyConfig, out: Path, fig_dir: Path) -> Path | None:
    """Closed-loop rollouts of expert / base / all on the first test episode (recorded)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    from .closed_loop import EpisodeConfig, ModelPolicy, run_episode, run_expert
    from .train import load_checkpoint

    seed0 = cfg.train_seeds[0]
    ckpts = {v: _run_dir(out, cfg.main_noise, v, seed0) / "checkpoint.pt" for v in ("base", "all")}
    if not all(p.exists() for p in ckpts.values()):
        return None
    rows = [s for s in cfg.rollout_scenarios if s in cfg.scenarios]
    if not rows:
        return None
    ep_cfg = EpisodeConfig(duration=cfg.duration, controller=cfg.controller, record=True)
    seed = split_seeds("test", 1)[0]
    fig = Figure(figsize=(10, 2.6 * len(rows)))
    for i, sc in enumerate(rows):
        expert = run_expert(sc, seed, ep_cfg)
        runs = [("expert (IDM)", expert)]
        for v, path in ckpts.items():
            model, _ = load_checkpoint(path)
            r = run_episode(
                ModelPolicy(model, v), sc, seed, ep_cfg, reference_distance=expert.progress
            )
            runs.append((PAPER_NAMES[v], r))
        for j, (label, r) in enumerate(runs):
            ax = fig.add_subplot(len(rows), 3, 3 * i + j + 1)
            ego = np.array([s["ego"] for s in r.snapshots])
            xmin, xmax = ego[:, 0].min() - 15, ego[:, 0].max() + 25
            ymin, ymax = ego[:, 1].min() - 12, ego[:, 1].max() + 12
            for lane in r.lanes:
                inside = (lane[:, 0] > xmin) & (lane[:, 0] < xmax)
                if inside.any():
                    ax.plot(lane[:, 0], -lane[:, 1], color="0.85", lw=0.8, zorder=0)
            for k, s in enumerate(r.snapshots):
                if k % 4:
                    continue
                alpha = 0.25 + 0.75 * k / max(1, len(r.snapshots) - 1)
                for o in s["others"]:
                    if xmin < o[0] < xmax and ymin < o[1] < ymax:
                        ax.add_patch(
                            Polygon(_box(o), closed=True, color="0.4", alpha=alpha * 0.5, lw=0)
                        )
                ax.add_patch(
                    Polygon(_box(s["ego"]), closed=True, color="tab:purple", alpha=alpha, lw=0)
                )
                if len(s["plan"]):
                    ax.plot(s["plan"][:, 0], -s["plan"][:, 1], color="tab:orange", lw=0.8)
            ax.plot(ego[:, 0], -ego[:, 1], color="tab:purple", lw=1.0)
            m = r.metrics
            status = (
                "ok"
                if r.b2d_success
                else ("collision" if m.collision else ("off-road" if m.off_road else "not arrived"))
            )
            ax.set_title(f"{sc}: {label} - {status}, DS {m.driving_score:.0f}", fontsize=8)
            ax.set_xlim(xmin, xmax)
            ax.set_ylim(-ymax, -ymin)
            if xmax - xmin < 3 * (ymax - ymin):
                ax.set_aspect("equal", adjustable="datalim")
            else:
                ax.set_ylabel("lateral (stretched), m", fontsize=6)
            ax.tick_params(labelsize=6)
    fig.tight_layout()
    p = fig_dir / "rollouts.png"
    fig.savefig(p, dpi=80)
    return p


def _box(state: np.ndarray) -> np.ndarray:
    """Corners of a (x, y, heading, length, width) box in plot coordinates (y flipped)."""
    x, y, h, length, width = (float(v) for v in state[:5])
    c, s = np.cos(h), np.sin(h)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    pts = np.stack(
        [x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], 1
    )
    pts[:, 1] *= -1
    return pts


# ----------------------------------------------------------------------------- RESULTS.md
def _results_md(
    cfg: StudyConfig,
    out: Path,
    res: dict[str, Any],
    tables: str,
    figures: list[Path],
    path: Path,
) -> None:
    discussion = "_(No discussion yet: write it between the markers; regeneration keeps it.)_"
    if path.exists():
        old = path.read_text()
        if DISCUSSION_START in old and DISCUSSION_END in old:
            discussion = old.split(DISCUSSION_START, 1)[1].split(DISCUSSION_END, 1)[0].strip()
    fig_dir = path.parent / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    shown = []
    for f in figures:
        if f.stat().st_size < 300_000:
            shutil.copyfile(f, fig_dir / f.name)
            shown.append(f.name)
    main_total = len(cfg.variants) * len(cfg.train_seeds)
    main_done = sum(
        1
        for v in cfg.variants
        for s in cfg.train_seeds
        if _eval_path(out, cfg.main_noise, v, s).exists()
    )
    sweep_total = (
        len([n for n in cfg.sweep_noises if n != cfg.main_noise])
        * len(cfg.sweep_variants)
        * len(cfg.train_seeds)
    )
    sweep_done = sum(
        1
        for n in cfg.sweep_noises
        if n != cfg.main_noise
        for v in cfg.sweep_variants
        for s in cfg.train_seeds
        if _eval_path(out, n, v, s).exists()
    )
    complete = main_done == main_total and sweep_done == sweep_total
    t = res["timings"]
    status = (
        "complete"
        if complete
        else f"PARTIAL: {main_done}/{main_total} ablation models and {sweep_done}/{sweep_total} "
        "noise-sweep models evaluated; the tables show only what is finished"
    )
    lines = [
        "# Closed-loop PGS ablation on highway-env (reference VAD-like planner)",
        "",
        "Generated by `python -m examples.vad_like.study` from `" + str(out) + "` "
        "(regenerate with `--report-only`). Status: **" + status + "**.",
        "",
        "## Setup",
        "",
        "Commands: `python -m examples.vad_like.study` (full study, resumable; this file), "
        "`python -m examples.vad_like.study --report-only` (tables, plots and this file from "
        "what is finished), `python -m examples.vad_like.study --quick` (smoke run, "
        "`outputs/study_quick`, does not touch this file). Run from the repository root with "
        "`PYTHONPATH=src` (or the package installed) and `OMP_NUM_THREADS=1`.",
        "",
        f"- Data: `train` seeds 0..{cfg.train_episodes - 1} and `val` seeds "
        f"100000..{100000 + cfg.val_episodes - 1}, each for all {len(SCENARIO_NAMES)} scenarios "
        "(highway, overtake, merge, roundabout, intersection), IDM/MOBIL expert, perceived "
        "(noisy) lanes and agents; expert-label noise of the ablation: "
        f"`{cfg.main_noise}` = {NOISE_LEVELS[cfg.main_noise]}.",
        f"- Training: every variant {', '.join(cfg.variants)} with seeds {list(cfg.train_seeds)}, "
        f"{cfg.epochs} epochs, batch {cfg.batch_size}, lr {cfg.lr}, d_model {cfg.d_model}, "
        f"max_steps {cfg.max_steps} (same data and budget for all).",
        f"- Closed loop: `test` seeds 101000..{101000 + cfg.test_episodes - 1} per scenario, "
        f"{cfg.duration:.0f} s episodes (routes may end earlier), replanning at 2 Hz, "
        f"`{cfg.controller}` follower at 10 Hz through `ContinuousAction`; success = no "
        "collision, never off-road, not terminated early and route completion >= 80 % of the "
        "clean IDM expert's distance on the same seed (Bench2Drive-style); Driving Score = "
        "route completion x infraction penalties (`examples/vad_like/metrics.py`).",
        "- CIs: 95 % hierarchical bootstrap (training seeds, then episodes), "
        f"{cfg.bootstrap} replicates; differences to base are paired on episodes.",
        "- Ability columns: Merging = merge, Overtaking = overtake (a stopped or slow vehicle "
        "in the ego lane), Give Way = intersection; **Mean** = Merging and Overtaking, as in "
        "the paper's Table 3. There is no braking-lead-vehicle scenario, so no Emergency "
        "Brake column; highway (lane following) and roundabout have no Bench2Drive column.",
        "",
        "## Results",
        "",
        tables,
        "## Plots",
        "",
    ]
    for name in shown:
        lines.append(f"![{name}](figures/{name})")
        lines.append("")
    lines += [
        "`rollouts.png`: the first test episode of each drawn scenario; purple = ego (boxes "
        "every 2 s, darker = later), orange = the 3 s plans at those times, grey = traffic.",
        "",
        "## Wall time",
        "",
        "| stage | seconds |",
        "|---|---|",
    ]
    for k, v in t.items():
        lines.append(f"| {k} | {v} |")
    lines += [
        "",
        "Machine: 2 shared CPU cores, no GPU.",
        "",
        "## Discussion",
        "",
        DISCUSSION_START,
        discussion,
        DISCUSSION_END,
        "",
    ]
    path.write_text("\n".join(lines))


# ----------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--quick", action="store_true", help="smoke-sized study (a few minutes)")
    p.add_argument("--out", default=None, help="output dir (outputs/study[_quick])")
    p.add_argument("--workers", type=int, default=2, help="processes for training and episodes")
    p.add_argument("--report-only", action="store_true", help="aggregate what is finished")
    p.add_argument(
        "--results-md",
        default=None,
        help="RESULTS.md to regenerate (default: examples/vad_like/RESULTS.md for the full "
        "study, none for --quick)",
    )
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    cfg = QUICK if args.quick else FULL
    out = Path(args.out or ("outputs/study_quick" if args.quick else "outputs/study"))
    results_md = (
        Path(args.results_md)
        if args.results_md
        else (None if args.quick else Path(__file__).with_name("RESULTS.md"))
    )
    t0 = time.perf_counter()
    if not args.report_only:
        run_study(cfg, out, workers=args.workers)
    res = report(cfg, out, results_md=results_md)
    _log(f"report written to {out} ({time.perf_counter() - t0:.0f} s this call)")
    print((out / "tables.md").read_text())
    return res


if __name__ == "__main__":
    main()
