r"""The PGS ablation study (paper Table 3) in closed loop, with controls, in one command.

::

    python -m examples.vad_like.study --quick         # smoke run, a few minutes on 2 cores
    python -m examples.vad_like.study                 # the full study (resumable)
    python -m examples.vad_like.study --report-only   # tables + RESULTS.md from what is done
    python -m examples.vad_like.study --checks        # + the convergence checks (CHECKS)

Stages (every result is a file under ``--out``; a rerun skips what is there, so an
interrupted study resumes where it stopped; ``timings.json`` sums each stage's wall time):

1. data: highway-env episodes per scenario on the ``train`` and ``val`` seed splits, once
   per expert-noise level the runs need (the noise is *executed* by the expert, see
   :mod:`examples.vad_like.scenarios`), with seeded start perturbations (recovery data,
   :class:`~examples.vad_like.sim.StartPerturbation`), and the moderate level once more
   with the clean expert's branch labels for ``base_dart`` (DART,
   :func:`examples.vad_like.dataset.generate`'s ``relabel``); cached under ``<out>/data``;
2. references: the clean expert and the lane-keeping baseline (pure pursuit) on every
   test episode;
3. runs, in the priority order of :data:`RUNS` (the primary contrast's models first, then
   the controls, then the rest), two at a time: train (the same rule for all: the
   class-balanced sampler of :func:`examples.vad_like.train.balanced_indices`, early
   stopping on the validation loss), open-loop metrics on ``val``, then the closed loop on
   the held-out ``test`` episodes (``runs/<noise>/<name>_seed<k>/``, ``eval/<noise>/...``);
4. report: per-seed values, t-intervals over seed means, crossed bootstrap intervals (the
   same episodes across seeds and variants), contrasts to Base, the controls, the noise
   sweep; ``results.json``, ``tables.md`` and, for the full study,
   ``examples/vad_like/results/study.json`` (compact per-episode / per-seed results,
   committed) and ``examples/vad_like/RESULTS.md``. ``--report-only`` re-derives both from
   ``--out`` when it holds the runs, else from the committed ``study.json``.

Primary contrast (declared before the study runs, :data:`PRIMARY`): PGS_All minus
PGS_Base in closed-loop success on the mean of Merging and Overtaking, on the ``moderate``
noise, with its crossed-bootstrap and Welch intervals.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .scenarios import DEFAULT_NOISE, ExpertNoise, split_seeds

__all__ = [
    "CHECKS",
    "FULL",
    "NOISE_LEVELS",
    "PRIMARY",
    "QUICK",
    "RUNS",
    "RunSpec",
    "StudyConfig",
    "jobs",
    "main",
    "report",
    "run_study",
]

NOISE_LEVELS: dict[str, ExpertNoise] = {
    "clean": ExpertNoise(),
    "moderate": DEFAULT_NOISE,
    "strong": ExpertNoise(amplitude=1.0, period=4.0, turn_drift=2.5),
}
"""Executed expert noise of the sweep; ``moderate`` is the main ablation's level."""

PRIMARY = ("all", "base", ("merge", "overtake"), "moderate")
"""The primary contrast: (variant, reference, scenarios averaged, noise)."""


TRAIN_OVERRIDES = ("balance", "dagger", "epochs", "label", "oversample")
"""The training-rule fields a :class:`RunSpec` may override (``RunSpec.train``)."""


@dataclass(frozen=True)
class RunSpec:
    """One model of the study.

    Attributes:
        name: name in results (``base``, ``all``, ``base_ego``, ...).
        variant: the :data:`examples.vad_like.train.VARIANTS` key it trains.
        model: model overrides (e.g. ``{"mask_ego_dynamics": False}``).
        noise: the :data:`NOISE_LEVELS` key of its training data.
        tier: priority (lower runs first).
        seeds: how many training seeds (0 .. seeds-1).
        sweep: also evaluated on the noise sweep's extra scenarios.
        train: training-rule overrides, keys of :data:`TRAIN_OVERRIDES`
            (``{"balance": 0.0, "oversample": 3}``: the previous study's sampler, for the
            ``base_unbal`` control; ``{"label": "ego_future_expert"}``: the clean expert's
            labels on the noisy expert's states (DART), ``base_dart``; ``{"epochs": 32}``:
            twice the budget, the convergence checks; ``{"dagger": "base_dart"}``: add the
            states that run's seeds drive to on the training episodes, labelled by the
            clean expert, ``base_dagger``).

    Raises:
        ValueError: ``train`` has a key outside :data:`TRAIN_OVERRIDES`.
    """

    name: str
    variant: str
    model: dict[str, Any] = field(default_factory=dict)
    noise: str = "moderate"
    tier: int = 1
    seeds: int = 5
    sweep: bool = False
    train: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.train) - set(TRAIN_OVERRIDES))
        if unknown:
            raise ValueError(
                f"`train` of run {self.name!r} has unknown keys {unknown}; "
                f"allowed: {TRAIN_OVERRIDES}"
            )

    @property
    def key(self) -> str:
        """``name@noise``."""
        return f"{self.name}@{self.noise}"


RUNS: tuple[RunSpec, ...] = (
    # tier 1: the primary contrast
    RunSpec("base", "base", tier=1, seeds=5, sweep=True),
    RunSpec("all", "all", tier=1, seeds=5, sweep=True),
    # tier 2: the competence checks (Base on clean labels: of the clean expert's data, and
    # of the moderate data's states, DART), the topology variant, the reweighting control
    # (Base + inverse-frequency sample weights, on the common sampler) and the sampler
    # control (Base with the previous study's sampler: every sample once, decision frames
    # x3, no class balance)
    RunSpec("base", "base", noise="clean", tier=2, seeds=3, sweep=True),
    RunSpec("base_dart", "base", tier=2, seeds=5, train={"label": "ego_future_expert"}),
    RunSpec("stps_mtps", "stps_mtps", tier=2, seeds=5),
    RunSpec("base_w", "base_w", tier=2, seeds=5),
    RunSpec("base_unbal", "base", tier=2, seeds=3, train={"balance": 0.0, "oversample": 3}),
    # tier 3: the two MTPS controls and the ego-state shortcut ablation (Base with the yaw
    # rate and acceleration inputs)
    RunSpec("stps_mtps_unw", "stps_mtps_unw", tier=3, seeds=5),
    RunSpec("topo_imit", "topo_imit", tier=3, seeds=5),
    RunSpec("base_ego", "base", {"mask_ego_dynamics": False}, tier=3, seeds=3),
    # tier 4: the other Table 3 rows
    RunSpec("stps", "stps", tier=4, seeds=3),
    RunSpec("ntps", "ntps", tier=4, seeds=3),
    RunSpec("self", "self", tier=4, seeds=3),
    # tier 5: the noise sweep (moderate is shared with tier 1)
    RunSpec("all", "all", noise="clean", tier=5, seeds=3, sweep=True),
    RunSpec("base", "base", noise="strong", tier=5, seeds=3, sweep=True),
    RunSpec("all", "all", noise="strong", tier=5, seeds=3, sweep=True),
)
"""Every model of the full study, in priority order."""

CHECKS: tuple[RunSpec, ...] = (
    RunSpec("base_e32", "base", tier=6, seeds=3, train={"epochs": 32}),
    RunSpec("all_e32", "all", tier=6, seeds=3, train={"epochs": 32}),
    RunSpec(
        "base_dart_e32", "base", tier=6, seeds=5, train={"label": "ego_future_expert", "epochs": 32}
    ),
    RunSpec(
        "base_dagger",
        "base",
        tier=6,
        seeds=5,
        train={"label": "ego_future_expert", "dagger": "base_dart"},
    ),
)
"""The checks outside the two-hour budget (``--checks``), run after :data:`RUNS`; the
report includes whatever of them is finished.

* Convergence: the primary contrast's two models and the DART competence check with twice
  the epoch budget under the same rule (the cosine schedule stretched to 32 epochs, the
  same early stopping).
* DAgger (``base_dagger``): one iteration. ``base_dart``'s seeds drive the training
  episodes in closed loop (seed ``i % n`` drives episode ``i`` of each scenario); every
  frame they reach is labelled by the clean expert
  (:func:`examples.vad_like.dataset.generate_policy_episode`); Base trains on the DART
  data plus these, and validates on the DART validation data.
"""

PAPER_NAMES = {
    "base": "PGS_Base",
    "stps": "PGS_Base+STPS",
    "stps_mtps": "PGS_Base+STPS+MTPS",
    "all": "PGS_All",
    "ntps": "PGS_NTPS",
    "self": "PGS_self",
    "stps_mtps_unw": "control: +STPS+MTPS, unweighted CE",
    "topo_imit": "control: topology head, imitation only",
    "base_w": "control: Base + inverse-frequency sample weights",
    "base_ego": "ablation: Base with yaw rate + acceleration inputs",
    "base_unbal": "control: Base, previous sampler (no class balance)",
    "base_dart": "competence: Base, clean labels on the moderate data's states (DART)",
    "base_e32": "convergence: Base, 32-epoch budget",
    "all_e32": "convergence: PGS_All, 32-epoch budget",
    "base_dart_e32": "convergence: Base, DART labels, 32-epoch budget",
    "base_dagger": "competence: Base, DART + one DAgger iteration",
}
PAPER_TABLE3 = {  # Avg. L2, Merging, Overtaking, Mean (Bench2Drive, the paper's Table 3)
    "base": (0.87, 16.46, 13.33, 14.89),
    "stps": (0.78, 24.44, 26.25, 25.35),
    "stps_mtps": (0.75, 23.75, 44.44, 34.10),
    "all": (0.77, 35.00, 73.33, 54.17),
    "ntps": (0.90, 25.00, 6.67, 15.84),
    "self": (2.89, 31.25, 35.56, 33.40),
}
DISCUSSION_START = "<!-- discussion:start -->"
DISCUSSION_END = "<!-- discussion:end -->"
METRICS = (
    "b2d_success",
    "success",
    "driving_score",
    "route_completion",
    "collision",
    "off_road",
    "lane_departure_time",
    "mean_speed",
)
"""Per-episode metrics kept in the compact results."""


@dataclass(frozen=True)
class StudyConfig:
    """Everything the study depends on (written to ``config.json``).

    Attributes:
        train_episodes: ``(scenario, episodes)`` of the training data (``train`` seeds).
        val_episodes: validation episodes per training scenario (early stopping, L2).
        test_episodes: ``(scenario, episodes)`` of the main closed-loop evaluation.
        sweep_episodes: ``(scenario, episodes)`` of the noise sweep (runs with ``sweep``).
        duration: closed-loop episode length, s.
        controller: trajectory follower (``pure_pursuit`` or ``pid``).
        epochs: the most epochs; patience: early-stopping patience (validation loss);
        min_delta: the relative drop of the validation loss that counts as an improvement;
        oversample: repeats of the decision frames per epoch.
        balance: the class-balanced sampler's mix (:func:`examples.vad_like.train.
            balanced_indices`), the common data rule of every run but ``base_unbal``.
        batch_size, lr, d_model, num_modes, max_steps: training budget, equal for all.
        mask_ego_dynamics: drop the yaw rate and acceleration inputs (the shortcut); the
            ``base_ego`` run overrides it.
        perturb: start perturbations of the training and validation episodes.
        runs: the models (:data:`RUNS`); seeds: cap on each run's seeds (None: its own).
        bootstrap: bootstrap replicates.
    """

    train_episodes: tuple[tuple[str, int], ...] = (
        ("highway", 20),
        ("overtake", 100),
        ("merge", 100),
        ("roundabout", 30),
    )
    val_episodes: int = 10
    test_episodes: tuple[tuple[str, int], ...] = (("highway", 20), ("merge", 40), ("overtake", 40))
    sweep_episodes: tuple[tuple[str, int], ...] = (("roundabout", 20),)
    duration: float = 20.0
    controller: str = "pure_pursuit"
    epochs: int = 16
    patience: int = 3
    min_delta: float = 0.005
    oversample: int = 1
    balance: float = 0.75
    batch_size: int = 128
    lr: float = 1e-3
    d_model: int = 64
    num_modes: int = 3
    max_steps: int | None = None
    mask_ego_dynamics: bool = True
    perturb: bool = True
    runs: tuple[RunSpec, ...] = RUNS
    seeds: int | None = None
    bootstrap: int = 4000

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly copy."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


FULL = StudyConfig()
QUICK = StudyConfig(
    train_episodes=(("highway", 2), ("overtake", 3), ("merge", 3), ("roundabout", 2)),
    val_episodes=1,
    test_episodes=(("highway", 2), ("merge", 2), ("overtake", 2)),
    sweep_episodes=(("roundabout", 2),),
    duration=15.0,
    epochs=2,
    patience=1,
    max_steps=8,
    d_model=32,
    runs=tuple(r for r in RUNS if r.tier <= 3),
    seeds=2,
    bootstrap=500,
)


# ----------------------------------------------------------------------------- helpers
def _write_json(path: Path, data: Any, indent: int | None = 1) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=indent, default=_json_default))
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


def _run_dir(out: Path, spec: RunSpec, seed: int) -> Path:
    return out / "runs" / spec.noise / f"{spec.name}_seed{seed}"


def _eval_path(out: Path, spec: RunSpec, seed: int) -> Path:
    return out / "eval" / spec.noise / f"{spec.name}_seed{seed}.json"


def jobs(cfg: StudyConfig) -> list[tuple[RunSpec, int]]:
    """Every (run, training seed) of the study in execution order: tier, seed, run."""
    out = []
    for tier in sorted({r.tier for r in cfg.runs}):
        runs = [r for r in cfg.runs if r.tier == tier]
        n = max(min(r.seeds, cfg.seeds or r.seeds) for r in runs)
        for seed in range(n):
            out += [(r, seed) for r in runs if seed < min(r.seeds, cfg.seeds or r.seeds)]
    return out


def _episodes(table: Sequence[tuple[str, int]]) -> list[tuple[str, int]]:
    return [(sc, s) for sc, n in table for s in split_seeds("test", n)]


def _eval_episodes(cfg: StudyConfig, spec: RunSpec) -> list[tuple[str, int]]:
    table = list(cfg.test_episodes) + (list(cfg.sweep_episodes) if spec.sweep else [])
    return _episodes(table)


# ----------------------------------------------------------------------------- data
def _data_key(spec: RunSpec) -> tuple[str, bool, str | None]:
    """The data a run trains on: ``(noise level, branch labels, DAgger source run)``.

    Branch labels (:func:`examples.vad_like.dataset.generate`'s ``relabel``) are needed
    by ``label="ego_future_expert"``; ``train["dagger"]`` names the run whose seeds drive
    the DAgger rollouts added to the training data.
    """
    dagger = spec.train.get("dagger")
    return spec.noise, spec.train.get("label") == "ego_future_expert", dagger


def _spec(name: str, noise: str) -> RunSpec:
    for r in (*RUNS, *CHECKS):
        if r.name == name and r.noise == noise:
            return r
    raise ValueError(f"no run {name!r} at noise {noise!r}")


_POLICIES: dict[str, Any] = {}


def _dagger_job(args: tuple[str, str, int, int]) -> dict[str, Any]:
    import torch

    from .closed_loop import ModelPolicy
    from .dataset import generate_policy_episode
    from .scenarios import scenario_by_name
    from .train import load_checkpoint

    ckpt, scenario, seed, train_seed = args
    torch.set_num_threads(1)
    if ckpt not in _POLICIES:
        _POLICIES[ckpt] = load_checkpoint(ckpt)[0]
    policy = ModelPolicy(_POLICIES[ckpt], name=f"dagger_s{train_seed}")
    return generate_policy_episode(policy, scenario_by_name(scenario), seed)


def _dagger_data(cfg: StudyConfig, out: Path, source: RunSpec, workers: int) -> dict[str, Any]:
    """One DAgger iteration's data: ``source``'s seeds drive the training episodes.

    Cached under ``<out>/data``, keyed by the episodes and the checkpoints' bytes.
    """
    import hashlib

    import torch

    from .dataset import VERSION, concat_episodes, save_data

    n = min(source.seeds, cfg.seeds or source.seeds)
    ckpts = [str(_run_dir(out, source, k) / "checkpoint.pt") for k in range(n)]
    digest = hashlib.sha256()
    for c in ckpts:
        digest.update(Path(c).read_bytes())
    digest.update(json.dumps([VERSION, cfg.train_episodes, cfg.duration]).encode())
    path = out / "data" / f"dagger-{source.name}-{digest.hexdigest()[:20]}.pt"
    if path.exists():
        return torch.load(path, weights_only=True)
    jobs = [
        (ckpts[i % n], name, s, i % n)
        for name, count in cfg.train_episodes
        for i, s in enumerate(split_seeds("train", count))
    ]
    if workers > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            parts = pool.map(_dagger_job, jobs, chunksize=1)
    else:
        parts = [_dagger_job(j) for j in jobs]
    data = concat_episodes(parts)
    save_data(data, path)
    return data


def _data(
    cfg: StudyConfig, out: Path, noise: str, split: str, workers: int, relabel: bool = False
) -> dict[str, Any]:
    """Training or validation data of ``noise``: every scenario, concatenated."""
    import torch

    from .dataset import generate
    from .scenarios import scenario_by_name
    from .sim import StartPerturbation

    parts = []
    for name, n_train in cfg.train_episodes:
        n = n_train if split == "train" else cfg.val_episodes
        parts.append(
            generate(
                [scenario_by_name(name)],
                split_seeds(split, n),
                noise=NOISE_LEVELS[noise],
                perturb=StartPerturbation() if cfg.perturb else None,
                relabel=relabel,
                workers=workers,
                progress=False,
                directory=out / "data",
            )
        )
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


_DATA: dict[tuple[str, bool, str | None], tuple[dict[str, Any], dict[str, Any]]] = {}


def _ensure_data(
    cfg: StudyConfig,
    out: Path,
    keys: Sequence[tuple[str, bool, str | None]],
    workers: int,
    timer: _Timer,
) -> None:
    import torch

    for key in keys:
        if key in _DATA:
            continue
        noise, relabel, dagger = key
        t0 = time.perf_counter()
        train, val = (
            _data(cfg, out, noise, "train", workers, relabel),
            _data(cfg, out, noise, "val", workers, relabel),
        )
        if dagger is not None:
            extra = _dagger_data(cfg, out, _spec(dagger, noise), workers)
            train = {k: torch.cat([train[k], extra[k]]) for k in train}
        _DATA[key] = (train, val)
        dt = time.perf_counter() - t0
        timer.add("data_s", dt)
        tr = _DATA[key][0]
        _log(
            f"data {noise}{' + clean-expert branch labels' if relabel else ''}"
            f"{f' + DAgger rollouts of {dagger}' if dagger else ''}: "
            f"{len(tr['frame'])} training samples "
            f"({int(tr['decision'].sum())} decision frames), {dt:.0f} s"
        )


# ----------------------------------------------------------------------------- runs
def _episode_cfg(cfg: StudyConfig, controller: str | None = None) -> Any:
    from .closed_loop import EpisodeConfig

    return EpisodeConfig(duration=cfg.duration, controller=controller or cfg.controller)


def _compact(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    keep = ("scenario", "seed", "train_seed", "progress", *METRICS)
    return [{k: r.get(k) for k in keep} for r in rows]


def _job(args: tuple[StudyConfig, str, RunSpec, int, dict[str, float]]) -> dict[str, Any]:
    """Train one (run, seed) if needed, then its closed loop; returns its summary."""
    import torch

    from .closed_loop import PolicySpec, evaluate
    from .evaluate import evaluate_model
    from .train import TrainConfig, load_checkpoint, oversampled_indices, train

    cfg, out_s, spec, seed, refs_flat = args
    out = Path(out_s)
    torch.set_num_threads(1)
    run_dir = _run_dir(out, spec, seed)
    summary_path = run_dir / "summary.json"
    info: dict[str, Any]
    if summary_path.exists() and (run_dir / "checkpoint.pt").exists():
        info = json.loads(summary_path.read_text())
    else:
        train_data, val_data = _DATA[_data_key(spec)]
        model_cfg = {
            "d_model": cfg.d_model,
            "num_modes": cfg.num_modes,
            "mask_ego_dynamics": cfg.mask_ego_dynamics,
            **spec.model,
        }
        tcfg = TrainConfig(
            variant=spec.variant,
            epochs=int(spec.train.get("epochs", cfg.epochs)),
            patience=cfg.patience,
            min_delta=cfg.min_delta,
            oversample=int(spec.train.get("oversample", cfg.oversample)),
            balance=float(spec.train.get("balance", cfg.balance)),
            batch_size=cfg.batch_size,
            lr=cfg.lr,
            seed=seed,
            max_steps=cfg.max_steps,
            label=str(spec.train.get("label", "ego_future")),
            out=str(run_dir.parent),
            run_name=run_dir.name,
            progress=False,
            model=model_cfg,
        )
        t0 = time.perf_counter()
        summary = train(tcfg, train_data, val_data)
        wall = time.perf_counter() - t0
        model, _ = load_checkpoint(run_dir / "checkpoint.pt")
        val = evaluate_model(model, val_data).summary()
        dec = val_data["decision"].bool()
        val_dec = (
            evaluate_model(model, {k: v[dec] for k, v in val_data.items()}).summary()
            if bool(dec.any())
            else {}
        )
        info = {
            "name": spec.name,
            "variant": spec.variant,
            "noise": spec.noise,
            "seed": seed,
            "model": model_cfg,
            "train_s": round(wall, 1),
            "epochs_run": len(summary["history"]),
            "best_epoch": summary["best_epoch"],
            "best_val_loss": summary["best_val_loss"],
            "val_loss_curve": [h.get("val_loss") for h in summary["history"]],
            "train_samples_per_epoch": len(
                oversampled_indices(train_data, int(spec.train.get("oversample", cfg.oversample)))
            ),
            "samples_per_s": round(_throughput(summary, train_data, cfg, spec), 1),
            "class_counts": summary["class_counts"],
            "val": val,
            "val_decision": val_dec,
        }
        _write_json(summary_path, info)
        info = {**info, "trained_now": True}
    eval_path = _eval_path(out, spec, seed)
    if not eval_path.exists():
        refs: dict[tuple[str, int], float] = {}
        for k, v in refs_flat.items():
            scenario, episode_seed = k.split("|", 1)
            refs[(scenario, int(episode_seed))] = v
        t0 = time.perf_counter()
        ckpt = str(run_dir / "checkpoint.pt")
        episodes = _eval_episodes(cfg, spec)
        results = evaluate(
            PolicySpec("model", ckpt, name=spec.name, train_seed=seed),
            episodes,
            _episode_cfg(cfg),
            references=refs,
            workers=1,
        )
        rows = _compact([r.as_dict() for r in results])
        _write_json(eval_path, {"eval_s": round(time.perf_counter() - t0, 1), "rows": rows})
        info["eval_s"] = round(time.perf_counter() - t0, 1)
        info["evaluated_now"] = True
    rows = json.loads(eval_path.read_text())["rows"]
    info["success"] = float(np.mean([r["b2d_success"] for r in rows]))
    return info


def _throughput(
    summary: dict[str, Any], train_data: dict[str, Any], cfg: StudyConfig, spec: RunSpec
) -> float:
    hist = summary["history"]
    if not hist:
        return 0.0
    factor = int(spec.train.get("oversample", cfg.oversample))
    n = len(train_data["frame"]) + (factor - 1) * int(train_data["decision"].sum())
    if cfg.max_steps is not None:
        n = min(n, cfg.max_steps * cfg.batch_size)
    return n * len(hist) / max(float(hist[-1]["time_s"]), 1e-9)


def _references(
    cfg: StudyConfig, out: Path, workers: int, timer: _Timer
) -> dict[tuple[str, int], float]:
    from .closed_loop import PolicySpec, evaluate

    all_eps = _episodes(list(dict.fromkeys([*cfg.test_episodes, *cfg.sweep_episodes])))
    refs: dict[tuple[str, int], float] = {}
    path = out / "eval" / "expert.json"
    if not path.exists():
        t0 = time.perf_counter()
        res = evaluate(
            PolicySpec("expert", name="expert"), all_eps, _episode_cfg(cfg), workers=workers
        )
        rows = _compact([r.as_dict() for r in res])
        _write_json(path, {"eval_s": round(time.perf_counter() - t0, 1), "rows": rows})
        timer.add("references_s", time.perf_counter() - t0)
        _log(
            f"expert: {len(rows)} episodes, success {np.mean([r['b2d_success'] for r in rows]):.3f}"
        )
    for r in json.loads(path.read_text())["rows"]:
        refs[(r["scenario"], int(r["seed"]))] = max(float(r["progress"]), 1.0)
    for controller in ("pure_pursuit",):
        p = out / "eval" / f"lane_keep_{controller}.json"
        if p.exists():
            continue
        t0 = time.perf_counter()
        res = evaluate(
            PolicySpec("lane_keep", name=f"lane_keep_{controller}"),
            all_eps,
            _episode_cfg(cfg, controller),
            references=refs,
            workers=workers,
        )
        rows = _compact([r.as_dict() for r in res])
        _write_json(p, {"eval_s": round(time.perf_counter() - t0, 1), "rows": rows})
        timer.add("references_s", time.perf_counter() - t0)
    return refs


def _result_fields(cfg: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
    """What a finished (run, seed) depends on: the shared configuration, and each run's.

    Returns ``(shared, runs)``: the configuration less the runs and the schedule, and per
    run key (``name@noise``) what that run trains (its variant, model, training overrides,
    sweep), less its ``tier`` and ``seeds``.
    """
    shared = {k: v for k, v in cfg.items() if k not in ("runs", "seeds", "bootstrap")}
    runs = {
        f"{r['name']}@{r['noise']}": json.dumps(
            {k: v for k, v in r.items() if k not in ("tier", "seeds")}, sort_keys=True
        )
        for r in cfg["runs"]
    }
    return shared, runs


def _compatible(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    """Why a study written with ``old`` cannot resume under ``new`` (None: it can).

    A resumed study may reorder the runs (``tier``), change their seed counts or the
    bootstrap, add runs and leave runs out, but not change the data, the training rule,
    the evaluation or what a run key trains: those would mix results of two studies.
    """
    (shared_a, runs_a), (shared_b, runs_b) = _result_fields(old), _result_fields(new)
    changed = sorted(
        k for k in shared_a.keys() | shared_b.keys() if shared_a.get(k) != shared_b.get(k)
    )
    if changed:
        return f"its configuration differs in {changed}"
    redefined = sorted(k for k in runs_a.keys() & runs_b.keys() if runs_a[k] != runs_b[k])
    if redefined:
        return f"runs {redefined} train something else there"
    return None


def run_study(cfg: StudyConfig, out: Path, *, workers: int = 2) -> None:
    """Run (or resume) every stage of the study (see the module docstring)."""
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    if cfg_path.exists():
        why = _compatible(json.loads(cfg_path.read_text()), cfg.to_dict())
        if why is not None:
            raise SystemExit(f"{out} holds another study ({why}); use another --out")
    _write_json(cfg_path, cfg.to_dict())
    timer = _Timer(out / "timings.json")
    mark = [time.perf_counter()]

    def lap(stage: str) -> None:
        # Wall time since the last lap to ``stage`` and to the total (kept when stopped).
        now = time.perf_counter()
        timer.add(stage, now - mark[0])
        timer.add("study_wall_s", now - mark[0])
        mark[0] = now

    refs = _references(cfg, out, workers, timer)
    lap("setup_wall_s")
    refs_flat = {f"{k[0]}|{k[1]}": v for k, v in refs.items()}
    todo = jobs(cfg)
    pending = [(s, k) for s, k in todo if not _eval_path(out, s, k).exists()]
    if not pending:
        return

    # Each phase loads its data first (forked workers share it), then runs one pool over
    # its pending runs in priority order: no core idles at a tier's end.
    def untrained(s: RunSpec, k: int) -> bool:
        return not (_run_dir(out, s, k) / "checkpoint.pt").exists()

    # Runs on DAgger data wait for the runs that drive their rollouts: a second phase.
    later = [(s, k) for s, k in pending if _data_key(s)[2] is not None and untrained(s, k)]
    _DATA.clear()  # data of this study only (another call may have held another's)
    for phase in ([p for p in pending if p not in later], later):
        if not phase:
            continue
        need = sorted({_data_key(s) for s, k in phase if untrained(s, k)}, key=str)
        _ensure_data(cfg, out, need, workers, timer)
        lap("setup_wall_s")
        _run_pool(cfg, out, phase, refs_flat, workers, timer, lap)


def _run_pool(
    cfg: StudyConfig,
    out: Path,
    pending: list[tuple[RunSpec, int]],
    refs_flat: dict[str, float],
    workers: int,
    timer: _Timer,
    lap: Any,
) -> None:
    """Train and evaluate ``pending`` in one pool, in order (forked: workers share the data)."""
    args = [(cfg, str(out), s, k, refs_flat) for s, k in pending]
    for tier in sorted({s.tier for s, _ in pending}):
        names = [f"{s.key}/s{k}" for s, k in pending if s.tier == tier]
        _log(f"tier {tier}: {len(names)} runs: {names}")
    if workers > 1 and len(args) > 1:
        with mp.get_context("fork").Pool(min(workers, len(args)), maxtasksperchild=1) as pool:
            for info in pool.imap_unordered(_job, args):
                _done(info, timer)
                lap(_wall_key(info))
    else:
        for a in args:
            info = _job(a)
            _done(info, timer)
            lap(_wall_key(info))


def _wall_key(info: dict[str, Any]) -> str:
    """The timing key a finished run's lap goes to: the checks' apart from the study's."""
    is_check = any(c.name == info["name"] and c.noise == info["noise"] for c in CHECKS)
    return "checks_wall_s" if is_check else "runs_wall_s"


def _done(info: dict[str, Any], timer: _Timer) -> None:
    if info.get("trained_now"):
        timer.add("train_cpu_s", float(info["train_s"]))
    if info.get("evaluated_now"):
        timer.add("closed_loop_cpu_s", float(info["eval_s"]))
    _log(
        f"{info['name']}@{info['noise']}/s{info['seed']}: train {info.get('train_s')} s "
        f"({info.get('epochs_run')} epochs, best {info.get('best_epoch')}), "
        f"val L2 {info['val']['l2_avg_2s']:.3f}, closed loop {info.get('eval_s', '-')} s, "
        f"success {100 * info['success']:.1f} %"
    )


# ----------------------------------------------------------------------------- bundle
BUNDLE = Path(__file__).with_name("results") / "study.json"
"""The committed compact results of the full study (``--report-only`` reads it)."""

_ROW_KEYS = ("scenario", "seed", "train_seed", "progress", *METRICS)


def collect(cfg: StudyConfig, out: Path) -> dict[str, Any]:
    """Everything finished under ``out`` as one compact, JSON-friendly bundle.

    ``episodes[policy]`` is a column table (``columns`` + ``rows`` of values) of every
    closed-loop episode; ``runs[key][seed]`` the training summary of each model.
    """
    bundle: dict[str, Any] = {
        "config": cfg.to_dict(),
        "timings": json.loads((out / "timings.json").read_text())
        if (out / "timings.json").exists()
        else {},
        "columns": list(_ROW_KEYS),
        "episodes": {},
        "runs": {},
    }
    for name in ("expert", "lane_keep_pure_pursuit", "lane_keep_pid"):
        p = out / "eval" / f"{name}.json"
        if p.exists():
            rows = json.loads(p.read_text())["rows"]
            bundle["episodes"][name] = [[r.get(k) for k in _ROW_KEYS] for r in rows]
    known = {r.key for r in cfg.runs}
    extra = [
        c for c in CHECKS if c.key not in known and (_run_dir(out, c, 0) / "summary.json").exists()
    ]
    if extra:  # checks run earlier with --checks: reported (and counted) with the rest
        bundle["config"]["runs"] += [dataclasses.asdict(c) for c in extra]
    for spec in (*cfg.runs, *extra):
        for seed in range(min(spec.seeds, cfg.seeds or spec.seeds)):
            p = _eval_path(out, spec, seed)
            s = _run_dir(out, spec, seed) / "summary.json"
            if s.exists():
                info = json.loads(s.read_text())
                keep = {
                    k: info.get(k)
                    for k in (
                        "train_s",
                        "epochs_run",
                        "best_epoch",
                        "best_val_loss",
                        "samples_per_s",
                        "train_samples_per_epoch",
                        "class_counts",
                        "val_loss_curve",
                    )
                }
                keep["val"] = {
                    k: info["val"].get(k) for k in ("l2_avg_2s", "l2_clean_avg_2s", "lane_acc")
                }
                keep["val_decision"] = {
                    k: info.get("val_decision", {}).get(k) for k in ("l2_avg_2s", "l2_clean_avg_2s")
                }
                bundle["runs"].setdefault(spec.key, {})[str(seed)] = keep
            if p.exists():
                data = json.loads(p.read_text())
                rows = [[r.get(k) for k in _ROW_KEYS] for r in data["rows"]]
                bundle["episodes"].setdefault(spec.key, []).extend(rows)
                bundle["runs"].setdefault(spec.key, {}).setdefault(str(seed), {})["eval_s"] = data[
                    "eval_s"
                ]
    return bundle


def _matrix(
    bundle: dict[str, Any], key: str, scenarios: Sequence[str], metric: str = "b2d_success"
) -> tuple[np.ndarray, list[int], list[tuple[str, int]]]:
    """(seeds, episodes) matrix of ``metric`` of a policy on ``scenarios``; complete seeds only."""
    cols = bundle["columns"]
    i_sc, i_seed, i_ts, i_m = (cols.index(c) for c in ("scenario", "seed", "train_seed", metric))
    rows = [r for r in bundle["episodes"].get(key, []) if r[i_sc] in scenarios]
    episodes = sorted({(r[i_sc], int(r[i_seed])) for r in rows})
    seeds = sorted({r[i_ts] for r in rows}, key=lambda s: (s is None, s))
    table: dict[Any, dict[tuple[str, int], float]] = {}
    for r in rows:
        table.setdefault(r[i_ts], {})[(r[i_sc], int(r[i_seed]))] = float(r[i_m])
    seeds = [s for s in seeds if len(table[s]) == len(episodes)]
    if not seeds or not episodes:
        return np.zeros((0, 0)), [], []
    m = np.array([[table[s][e] for e in episodes] for s in seeds])
    return m, seeds, episodes


def _cell(
    bundle: dict[str, Any],
    key: str,
    scenarios: Sequence[str],
    n_boot: int,
    metric: str = "b2d_success",
) -> dict[str, Any] | None:
    from .stats import crossed_bootstrap, t_interval

    m, seeds, episodes = _matrix(bundle, key, scenarios, metric)
    if m.size == 0:
        return None
    seed_means = m.mean(axis=1)
    return {
        "mean": float(m.mean()),
        "per_seed": [float(v) for v in seed_means],
        "seeds": [s for s in seeds],
        "episodes": len(episodes),
        "t": t_interval(seed_means).as_dict(),
        "boot": crossed_bootstrap(m, n=n_boot, seed=0).as_dict(),
    }


def _contrast(
    bundle: dict[str, Any], a: str, b: str, scenarios: Sequence[str], n_boot: int
) -> dict[str, Any] | None:
    from .stats import crossed_bootstrap_diff, sign_test, welch_interval

    ma, sa, ea = _matrix(bundle, a, scenarios)
    mb, sb, eb = _matrix(bundle, b, scenarios)
    if ma.size == 0 or mb.size == 0 or ea != eb:
        return None
    pa, pb = ma.mean(1), mb.mean(1)
    common = sorted(set(sa) & set(sb), key=lambda s: (s is None, s))
    wins = sum(1 for s in common if pa[sa.index(s)] > pb[sb.index(s)])
    losses = sum(1 for s in common if pa[sa.index(s)] < pb[sb.index(s)])
    return {
        "diff": float(ma.mean() - mb.mean()),
        "welch": welch_interval(pa, pb).as_dict(),
        "boot": crossed_bootstrap_diff(ma, mb, n=n_boot, seed=0).as_dict(),
        "seed_wins": wins,
        "seed_losses": losses,
        "sign_p": sign_test(wins, losses),
        "seeds": [len(sa), len(sb)],
        "episodes": len(ea),
    }


def _verdict(c: dict[str, Any] | None) -> str:
    """Plain words for a contrast: both intervals must agree for a directional claim."""
    if c is None:
        return "not measured"
    lo = min(c["welch"]["low"], c["boot"]["low"])  # > 0: both intervals above 0
    hi = max(c["welch"]["high"], c["boot"]["high"])  # < 0: both below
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
    """Cells, contrasts and verdicts of a bundle (pure function of the bundle)."""
    cfg = bundle["config"]
    n_boot = int(cfg["bootstrap"])
    main_sc = [s for s, _ in cfg["test_episodes"]]
    ability = [s for s in ("merge", "overtake") if s in main_sc]
    sweep_sc = ability + [s for s, _ in cfg["sweep_episodes"]]
    res: dict[str, Any] = {"cells": {}, "contrasts": {}, "sweep": {}}
    policies = list(bundle["episodes"])
    for key in policies:
        cells: dict[str, Any] = {}
        for sc in [*main_sc, *[s for s, _ in cfg["sweep_episodes"]]]:
            c = _cell(bundle, key, [sc], n_boot)
            if c is not None:
                cells[sc] = c
                cells[sc + ":lane_departure_time"] = _cell(
                    bundle, key, [sc], n_boot, "lane_departure_time"
                )
                cells[sc + ":collision"] = _cell(bundle, key, [sc], n_boot, "collision")
        c = _cell(bundle, key, ability, n_boot)
        if c is not None:
            cells["ability"] = c
        res["cells"][key] = cells
    pairs = [
        ("all@moderate", "base@moderate", "primary: PGS_All - PGS_Base"),
        ("stps@moderate", "base@moderate", "STPS over Base"),
        ("stps_mtps@moderate", "stps@moderate", "MTPS over Base+STPS"),
        ("stps_mtps@moderate", "base@moderate", "Base+STPS+MTPS - Base"),
        ("all@moderate", "stps_mtps@moderate", "NTPS over Base+STPS+MTPS"),
        ("ntps@moderate", "base@moderate", "NTPS alone over Base"),
        ("self@moderate", "all@moderate", "PGS_self - PGS_All"),
        ("stps_mtps@moderate", "stps_mtps_unw@moderate", "control: class weights in MTPS"),
        ("stps_mtps_unw@moderate", "base@moderate", "control: MTPS (unweighted) - Base"),
        ("stps_mtps@moderate", "topo_imit@moderate", "control: MTPS label vs WTA topology head"),
        ("topo_imit@moderate", "base@moderate", "control: topology head alone - Base"),
        (
            "stps_mtps_unw@moderate",
            "topo_imit@moderate",
            "control (added after the first results): MTPS label (unweighted) vs WTA head",
        ),
        ("base_w@moderate", "base@moderate", "control: sample weights in Base"),
        ("stps_mtps@moderate", "base_w@moderate", "control: MTPS vs reweighted Base"),
        ("base_unbal@moderate", "base@moderate", "control: previous sampler - Base"),
        ("base_ego@moderate", "base@moderate", "ablation: ego dynamics inputs"),
        ("base_dart@moderate", "base@moderate", "label noise: clean - noisy labels, same states"),
        ("base_e32@moderate", "base@moderate", "convergence: Base, 32 - 16 epoch budget"),
        ("all_e32@moderate", "all@moderate", "convergence: All, 32 - 16 epoch budget"),
        ("all_e32@moderate", "base_e32@moderate", "primary contrast at 32 epochs"),
        ("base_dart_e32@moderate", "base_dart@moderate", "convergence: DART, 32 - 16 epochs"),
        ("base_dagger@moderate", "base_dart@moderate", "DAgger: one iteration over DART"),
    ]
    for a, b, label in pairs:
        c = _contrast(bundle, a, b, ability, n_boot)
        if c is not None:
            c["label"] = label
            c["verdict"] = _verdict(c)
            res["contrasts"][f"{a} - {b}"] = c
    for a, b in (("all", "base"),):
        for noise in ("clean", "moderate", "strong"):
            for sc in sweep_sc:
                c = _contrast(bundle, f"{a}@{noise}", f"{b}@{noise}", [sc], n_boot)
                if c is not None:
                    c["verdict"] = _verdict(c)
                    res["sweep"][f"{noise}:{sc}"] = c
    return res


def status(cfg: StudyConfig, bundle: dict[str, Any]) -> dict[str, Any]:
    """Which (run, seed) are evaluated, per tier."""
    done = {k: {int(s) for s in v if "eval_s" in v[s]} for k, v in bundle["runs"].items()}
    tiers: dict[int, list[int]] = {}
    missing = []
    for spec, seed in jobs(cfg):
        ok = seed in done.get(spec.key, set())
        t = tiers.setdefault(spec.tier, [0, 0])
        t[0] += int(ok)
        t[1] += 1
        if not ok:
            missing.append(f"{spec.key}/s{seed}")
    complete = not missing
    return {"complete": complete, "tiers": tiers, "missing": missing}


# ----------------------------------------------------------------------------- tables
def _pct(d: dict[str, Any] | None, key: str = "t") -> str:
    if not d:
        return "-"
    iv = d[key]
    lo = "-inf" if not np.isfinite(iv["low"]) else f"{100 * iv['low']:.1f}"
    hi = "inf" if not np.isfinite(iv["high"]) else f"{100 * iv['high']:.1f}"
    return f"{100 * iv['mean']:.1f} [{lo}, {hi}]"


def _per_seed(d: dict[str, Any] | None) -> str:
    if not d:
        return "-"
    return " / ".join(f"{100 * v:.0f}" for v in d["per_seed"])


def _label(key: str) -> str:
    name, _, noise = key.partition("@")
    return PAPER_NAMES.get(name, name) + ("" if noise in ("", "moderate") else f" @{noise}")


def tables(bundle: dict[str, Any], res: dict[str, Any]) -> str:
    """The Markdown tables of an analysed bundle."""
    cfg = bundle["config"]
    cells = res["cells"]
    main_sc = [s for s, _ in cfg["test_episodes"]]
    order = ["expert", "lane_keep_pure_pursuit", "lane_keep_pid"] + [
        f"{r['name']}@moderate" for r in cfg["runs"] if r["noise"] == "moderate"
    ]
    lines = [
        "### Table 3 in closed loop (moderate executed noise): success % (Bench2Drive-style)",
        "",
        "Mean over seeds with the 95 % t-interval over the per-seed means, then the crossed "
        "bootstrap interval (seeds x the same episodes); per-seed values in the last column. "
        "Avg. L2 2 s = open-loop on `val` against the logged (noisy) expert, mean over seeds.",
        "",
        "| policy | seeds | Avg. L2 2 s | L2 to clean | Merging | Overtaking "
        "| **Mean (M+O)** t-interval | Mean bootstrap | highway | Mean per seed |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key in order:
        if key not in cells or not cells[key]:
            continue
        c = cells[key]
        runs = bundle["runs"].get(key, {})
        l2 = [v["val"]["l2_avg_2s"] for v in runs.values() if v.get("val")]
        l2c = [v["val"]["l2_clean_avg_2s"] for v in runs.values() if v.get("val")]
        n_seeds = len(c.get("ability", {}).get("per_seed", [])) if "@" in key else "-"
        iv = "t" if "@" in key else "boot"  # no training seeds: the episode bootstrap
        lines.append(
            f"| {_label(key)} | {n_seeds} | {f'{np.mean(l2):.3f}' if l2 else '-'} "
            f"| {f'{np.mean(l2c):.3f}' if l2c else '-'} "
            f"| {_pct(c.get('merge'), iv)} | {_pct(c.get('overtake'), iv)} "
            f"| **{_pct(c.get('ability'), iv)}** "
            f"| {_pct(c.get('ability'), 'boot')} | {_pct(c.get('highway'), iv)} "
            f"| {_per_seed(c.get('ability')) if '@' in key else '-'} |"
        )
    lines += [
        "",
        "### Competence of the imitation baseline (target: >= 50 % on highway, merge and "
        "overtake each; the clean expert: 100 %)",
        "",
        "| model | seeds | highway | merge | overtake | per-seed (highway; merge; overtake) |",
        "|---|---|---|---|---|---|",
    ]
    competence = (
        "base@clean",
        "base_dart@moderate",
        "base_dagger@moderate",
        "base@moderate",
        "base_unbal@moderate",
    )
    checks = ("base_e32@moderate", "base_dart_e32@moderate")
    for key in (*competence, "base_ego@moderate", *checks):
        c = cells.get(key)
        if not c:
            continue
        n_seeds = max(
            (len(c[sc]["per_seed"]) for sc in ("highway", "merge", "overtake") if sc in c),
            default=0,
        )
        lines.append(
            f"| {_label(key)} | {n_seeds} | {_pct(c.get('highway'))} | {_pct(c.get('merge'))} "
            f"| {_pct(c.get('overtake'))} | "
            + "; ".join(_per_seed(c.get(sc)) for sc in ("highway", "merge", "overtake"))
            + " |"
        )
    lines += [
        "",
        "### Contrasts on the Merging+Overtaking mean (success points), same episodes",
        "",
        "Welch interval over seed means; crossed bootstrap (seeds of each variant resampled "
        "independently, one episode resample shared); seed wins/losses compare per-seed "
        "means by seed index (sign test, two-sided). Verdict: a direction is claimed only "
        "when both intervals exclude 0.",
        "",
        "| contrast | seeds | diff | Welch 95 % | bootstrap 95 % | wins/losses (p) "
        "| paper (Table 3 Mean) | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for key, c in res["contrasts"].items():
        a, b = key.split(" - ")
        na, nb = a.split("@")[0], b.split("@")[0]
        paper = (
            f"{PAPER_TABLE3[na][3] - PAPER_TABLE3[nb][3]:+.1f}"
            if na in PAPER_TABLE3 and nb in PAPER_TABLE3
            else "-"
        )
        lines.append(
            f"| {c['label']} ({_label(a)} - {_label(b)}) | {c['seeds'][0]} vs {c['seeds'][1]} "
            f"| {100 * c['diff']:+.1f} | {_pct({'t': c['welch']})} | {_pct({'t': c['boot']})} "
            f"| {c['seed_wins']}/{c['seed_losses']} ({c['sign_p']:.3f}) | {paper} "
            f"| {c['verdict']} |"
        )
    sweep_sc = [s for s in ("merge", "overtake") if s in main_sc] + [
        s for s, _ in cfg["sweep_episodes"]
    ]
    lines += [
        "",
        "### Executed-noise sweep: success % (t-interval) / lane-departure s per episode / "
        "open-loop L2 to the clean expert path",
        "",
        "| noise | policy | seeds | " + " | ".join(sweep_sc) + " | L2 to clean (val) |",
        "|---|---|---|" + "---|" * len(sweep_sc) + "---|",
    ]
    for noise in ("clean", "moderate", "strong"):
        for name in ("base", "all"):
            key = f"{name}@{noise}"
            if key not in cells or not cells[key]:
                continue
            c = cells[key]
            runs = bundle["runs"].get(key, {})
            l2c = [v["val"]["l2_clean_avg_2s"] for v in runs.values() if v.get("val")]
            parts = []
            for sc in sweep_sc:
                ldt = c.get(sc + ":lane_departure_time")
                parts.append(f"{_pct(c.get(sc))} / {ldt['mean']:.2f}" if c.get(sc) and ldt else "-")
            n_seeds = max((len(c[sc]["per_seed"]) for sc in sweep_sc if sc in c), default=0)
            lines.append(
                f"| {noise} | {PAPER_NAMES[name]} | {n_seeds} | "
                + " | ".join(parts)
                + f" | {f'{np.mean(l2c):.3f}' if l2c else '-'} |"
            )
    if res["sweep"]:
        lines += [
            "",
            "PGS_All - PGS_Base per noise level and scenario (success points):",
            "",
            "| noise | scenario | diff | Welch 95 % | bootstrap 95 % | verdict |",
            "|---|---|---|---|---|---|",
        ]
        for key, c in res["sweep"].items():
            noise, sc = key.split(":")
            lines.append(
                f"| {noise} | {sc} | {100 * c['diff']:+.1f} | {_pct({'t': c['welch']})} "
                f"| {_pct({'t': c['boot']})} | {c['verdict']} |"
            )
    lines += [
        "",
        "### Training runs (mean over seeds)",
        "",
        f"Epochs run and best epoch per seed; 'stopped' counts the runs that early stopping "
        f"ended before the epoch cap ({cfg['epochs']}, or the run's own); 'last-3 drop' is "
        "the validation loss's relative drop from 3 epochs before the best to the best, per "
        "seed (%): how much the last epochs still gained.",
        "",
        "| model | seeds | epochs run (per seed) | best epoch (per seed) | stopped "
        "| last-3 drop % | train s | samples/s | val L2 2 s | val L2 decision frames "
        "| closed-loop s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    caps = {
        f"{r['name']}@{r['noise']}": int((r.get("train") or {}).get("epochs", cfg["epochs"]))
        for r in cfg["runs"]
    }
    for key, runs in bundle["runs"].items():
        vals = [v for v in runs.values() if v.get("train_s") is not None]
        if not vals:
            continue

        def m(f: Any, vals: list[dict[str, Any]] = vals) -> str:
            xs = [f(v) for v in vals]
            xs = [x for x in xs if x is not None]
            return f"{np.mean(xs):.3g}" if xs else "-"

        def each(f: Any, vals: list[dict[str, Any]] = vals) -> str:
            return " / ".join(str(f(v)) for v in vals)

        cap = caps.get(key, cfg["epochs"])
        stopped = sum(1 for v in vals if (v.get("epochs_run") or 0) < cap)
        lines.append(
            f"| {_label(key)} | {len(vals)} | {each(lambda v: v['epochs_run'])} "
            f"| {each(lambda v: v['best_epoch'])} | {stopped}/{len(vals)} "
            f"| {each(_last_drop)} "
            f"| {m(lambda v: v['train_s'])} "
            f"| {m(lambda v: v['samples_per_s'])} | {m(lambda v: v['val']['l2_avg_2s'])} "
            f"| {m(lambda v: v['val_decision'].get('l2_avg_2s'))} "
            f"| {m(lambda v: v.get('eval_s'))} |"
        )
    return "\n".join(lines) + "\n"


def _last_drop(run: dict[str, Any], back: int = 3) -> str:
    """Relative drop (%) of the validation loss over the ``back`` epochs before the best."""
    curve = run.get("val_loss_curve") or []
    best = run.get("best_epoch")
    if not curve or not best or best - 1 - back < 0 or curve[best - 1 - back] in (None, 0):
        return "-"
    a, b = curve[best - 1 - back], curve[best - 1]
    return f"{100 * (a - b) / abs(a):.1f}"


def _tier_seconds(bundle: dict[str, Any]) -> dict[int, tuple[int, float, float]]:
    """Per tier: (run, seed) pairs with a training time, their train s and closed-loop s."""
    tier_of = {f"{r['name']}@{r['noise']}": int(r["tier"]) for r in bundle["config"]["runs"]}
    out: dict[int, tuple[int, float, float]] = {}
    for key, runs in bundle["runs"].items():
        for v in runs.values():
            if v.get("train_s") is None:
                continue
            tier = tier_of.get(key, 0)
            n, tr, ev = out.get(tier, (0, 0.0, 0.0))
            out[tier] = (n + 1, tr + float(v["train_s"]), ev + float(v.get("eval_s") or 0.0))
    return out


def _results_md(bundle: dict[str, Any], res: dict[str, Any], text: str, path: Path) -> None:
    cfg_d = bundle["config"]
    cfg = _config_from_dict(cfg_d)
    st = status(cfg, bundle)
    discussion = "_(No discussion yet: write it between the markers; regeneration keeps it.)_"
    if path.exists():
        old = path.read_text()
        if DISCUSSION_START in old and DISCUSSION_END in old:
            discussion = old.split(DISCUSSION_START, 1)[1].split(DISCUSSION_END, 1)[0].strip()
    tiers = ", ".join(f"tier {t}: {d}/{n}" for t, (d, n) in sorted(st["tiers"].items()))
    state = "complete" if st["complete"] else f"PARTIAL ({tiers} (run, seed) pairs evaluated)"
    t = bundle["timings"]
    lines = [
        "# Closed-loop PGS ablation on highway-env (reference VAD-like planner)",
        "",
        "Generated by `python -m examples.vad_like.study --report-only` from "
        "[`results/study.json`](results/study.json) (the compact per-episode / per-seed "
        f"results of the study). Status: **{state}**.",
        "",
    ]
    if st["missing"]:
        lines += [
            "Not evaluated (yet): " + ", ".join(st["missing"]) + ". Rows and contrasts below use "
            "only the finished (run, seed) pairs; a missing row was not measured.",
            "",
        ]
    lines += [
        "## Setup",
        "",
        "- Data: `train` episodes "
        + ", ".join(f"{s} {n}" for s, n in cfg_d["train_episodes"])
        + f"; `val` {cfg_d['val_episodes']} per scenario. The IDM/MOBIL expert sees vehicles "
        "and static objects only within 80 m, the range in which the model perceives them "
        "(static `road.objects`, e.g. the merge ramp's closed end, are agents); the overtake "
        "obstacle starts 80-150 m ahead, so the decision falls mid-episode. The expert "
        "*executes* its noise (lateral oscillation + drift to the outside of curves), and "
        "starts from a seeded perturbation (lateral +-1 m, heading +-0.08 rad, speed "
        "x0.85-1.1) so the data holds recovery manoeuvres (a DART-style alternative to "
        "DAgger: no model in the loop, the expert's own corrections are the labels). "
        "`base_dart` trains Base on the moderate data's states with the *clean* expert's "
        "labels (DART proper): at every sample frame the simulator is copied, the copy's "
        "expert drives 3 s with its noise off, and that future is the label. `base_dagger` "
        "(a check) adds one DAgger iteration: `base_dart`'s seeds drive the training "
        "episodes in closed loop and the clean expert, put in the ego's place in a copy of "
        "the simulator, labels every frame they reach.",
        f"- Training: the same rule for every model: at most {cfg_d['epochs']} epochs, early "
        f"stopping on the validation loss with patience {cfg_d['patience']} (an improvement is "
        f"a drop by more than {100 * cfg_d.get('min_delta', 0.0):.1f} % of the best loss; best "
        "epoch kept), "
        + (
            f"a class-balanced sampler (each epoch redraws as many samples, with replacement, "
            f"{100 * cfg_d['balance']:.0f} % of the probability mass split equally over the "
            "target-lane classes CURRENT / LEFT / RIGHT of the MTPS label, the rest uniform; "
            "a data rule shared by every variant, the losses unchanged), "
            if cfg_d.get("balance", 0.0) > 0
            else ""
        )
        + f"decision frames x{cfg_d['oversample']}, batch {cfg_d['batch_size']}, lr "
        f"{cfg_d['lr']}, d_model {cfg_d['d_model']}, {cfg_d['num_modes']} agent modes; yaw "
        "rate and acceleration masked from the ego state "
        f"({cfg_d['mask_ego_dynamics']}) except in `base_ego`; `base_unbal` alone trains with "
        "the previous study's sampler (every sample once, decision frames x3, no class "
        "balance). The convergence checks (`*_e32`, `--checks`, outside the two-hour "
        "budget) train with 32 epochs under the same rule (the cosine schedule stretched).",
        "- Closed loop: `test` seeds from 101000, "
        + ", ".join(f"{s} {n}" for s, n in cfg_d["test_episodes"])
        + " (+ "
        + ", ".join(f"{s} {n}" for s, n in cfg_d["sweep_episodes"])
        + f" for the sweep models), {cfg_d['duration']:.0f} s, replanning at 2 Hz, "
        f"`{cfg_d['controller']}` follower at 10 Hz; success = no collision, never off-road, "
        "not terminated early, route completion >= 80 % of the clean expert's distance.",
        "- Statistics: every model drives the same episodes. t-intervals over per-seed means; "
        "crossed bootstrap (seeds and episodes resampled independently, the same episode "
        f"resample for all seeds and both sides of a contrast), {cfg_d['bootstrap']} "
        "replicates. **Primary contrast, declared before running:** PGS_All - PGS_Base on "
        "the Merging+Overtaking mean success, moderate noise.",
        "",
        "## Results",
        "",
        text,
        "## Wall time (this machine: 2 CPU cores)",
        "",
        "| stage | seconds |",
        "|---|---|",
    ]
    for k, v in t.items():
        lines.append(f"| {k} | {v} |")
    lines += [
        "",
        "`*_cpu_s` sum the per-process wall times of the runs' training and closed-loop "
        "stages (two processes side by side); `runs_wall_s` (the runs, all tiers in one "
        "pool), `data_s` and `references_s` are wall times; `setup_wall_s` is the wall time "
        "of references + data (with loading), `study_wall_s` the study process's total wall "
        "time (summed over resumed runs); `checks_wall_s` the part of the runs' wall time "
        "that went to the convergence checks.",
        "",
        "Per tier, from the per-run times in the bundle (seconds of one process each):",
        "",
        "| tier | (run, seed) pairs | train s | closed-loop s |",
        "|---|---|---|---|",
    ]
    for tier, (n, tr, ev) in sorted(_tier_seconds(bundle).items()):
        lines.append(f"| {tier} | {n} | {tr:.0f} | {ev:.0f} |")
    lines += [
        "",
        "## Discussion",
        "",
        DISCUSSION_START,
        discussion,
        DISCUSSION_END,
        "",
    ]
    path.write_text("\n".join(lines))


def _config_from_dict(d: dict[str, Any]) -> StudyConfig:
    fields_ = {f.name for f in dataclasses.fields(StudyConfig)}
    kw = {k: v for k, v in d.items() if k in fields_}
    for k in ("train_episodes", "test_episodes", "sweep_episodes"):
        kw[k] = tuple(tuple(x) for x in kw[k])
    kw["runs"] = tuple(RunSpec(**r) for r in kw["runs"])
    return StudyConfig(**kw)


def report(
    cfg: StudyConfig,
    out: Path,
    *,
    results_md: Path | None = None,
    bundle_path: Path | None = None,
) -> dict[str, Any]:
    """Aggregate what is finished: from ``out`` if it holds runs, else from ``bundle_path``.

    Writes ``out/results.json`` and ``out/tables.md``; with ``bundle_path`` also the
    compact bundle there (when collected from ``out``) and with ``results_md`` RESULTS.md.
    """
    if (out / "eval").exists():
        bundle = collect(cfg, out)
        if bundle_path is not None:
            _write_json(bundle_path, bundle, indent=None)
    elif bundle_path is not None and bundle_path.exists():
        bundle = json.loads(bundle_path.read_text())
    else:
        raise SystemExit(f"nothing to report: no {out / 'eval'} and no bundle")
    res = analyse(bundle)
    text = tables(bundle, res)
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "results.json", {"analysis": res, "timings": bundle["timings"]})
    (out / "tables.md").write_text(text)
    if results_md is not None:
        _results_md(bundle, res, text, results_md)
    return {"bundle": bundle, "analysis": res, "tables": text}


# ----------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--quick", action="store_true", help="smoke-sized study (a few minutes)")
    p.add_argument("--out", default=None, help="output dir (outputs/study[_quick])")
    p.add_argument("--workers", type=int, default=2, help="processes for runs and episodes")
    p.add_argument("--report-only", action="store_true", help="aggregate what is finished")
    p.add_argument(
        "--checks",
        action="store_true",
        help="also run the convergence checks (CHECKS: Base and All with 32 epochs)",
    )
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
    if args.checks:
        cfg = dataclasses.replace(cfg, runs=(*cfg.runs, *CHECKS))
    out = Path(args.out or ("outputs/study_quick" if args.quick else "outputs/study"))
    results_md = (
        Path(args.results_md)
        if args.results_md
        else (None if args.quick else Path(__file__).with_name("RESULTS.md"))
    )
    t0 = time.perf_counter()
    if not args.report_only:
        run_study(cfg, out, workers=args.workers)
    res = report(cfg, out, results_md=results_md, bundle_path=None if args.quick else BUNDLE)
    _log(f"report written to {out} ({time.perf_counter() - t0:.0f} s this call)")
    print(res["tables"])
    return res


if __name__ == "__main__":
    main()
