"""Running the study: data, the reference policies, and every (run, seed) in one pool.

Every result is a file under ``out``; a rerun skips what is there, so an interrupted
study resumes where it stopped. ``timings.json`` is written by this module only: each
stage's wall time, and each run's process seconds for training and the closed loop.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..closed_loop import PolicySpec, evaluate
from ..data import generate
from ..episodes import EpisodeConfig, split_seeds
from ..evaluate import evaluate_model
from ..noise import StartPerturbation
from ..train import TrainConfig, load_checkpoint, train
from .config import METRICS, NOISE_LEVELS, RunSpec, StudyConfig

__all__ = [
    "ROW_KEYS",
    "Timer",
    "episodes_of",
    "eval_path",
    "jobs",
    "load_data",
    "log",
    "machine",
    "record_machine",
    "restore",
    "run_dir",
    "run_study",
    "write_json",
]

ROW_KEYS = ("scenario", "seed", "train_seed", "progress", *METRICS, "crash_with", "slots")
"""The columns of a compact per-episode row."""


def write_json(path: Path, data: Any, indent: int | None = 1) -> None:
    """Write ``data`` as JSON atomically (a temporary file, then a rename)."""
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


def log(msg: str) -> None:
    """One line of progress on stdout."""
    print(f"[study {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def machine() -> dict[str, Any]:
    """The machine this process runs on: CPU model and level, logical CPUs, torch.

    ``cpu`` is ``/proc/cpuinfo``'s model name with its family and model numbers (AMD Zen 3
    and Zen 4 are family 25, Zen 5 family 26), ``isa`` the widest x86 vector extension
    it reports (``avx512f``, ``avx2`` or ``sse2``); on other systems ``platform``'s words.
    """
    info: dict[str, str] = {}
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "cpu family", "model") and key not in info:
                info[key] = value.strip()
            elif key == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    name = info.get("model name") or platform.processor() or platform.machine()
    cpu = name
    if "cpu family" in info:
        cpu += f" (family {info['cpu family']} model {info.get('model', '?')})"
    isa = next((f for f in ("avx512f", "avx2", "sse2") if f in flags), platform.machine())
    return {"cpu": cpu, "isa": isa, "logical_cpus": os.cpu_count(), "torch": torch.__version__}


def record_machine(out: Path) -> list[dict[str, Any]]:
    """Add this machine to ``out/machines.json`` (each machine a study call ran on, once)."""
    path = out / "machines.json"
    seen: list[dict[str, Any]] = json.loads(path.read_text()) if path.exists() else []
    here = machine()
    if here not in seen:
        seen.append(here)
        write_json(path, seen)
    return seen


class Timer:
    """Seconds per stage in ``timings.json``, accumulated across resumes."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, float] = json.loads(path.read_text()) if path.exists() else {}

    def add(self, stage: str, seconds: float) -> None:
        """Add ``seconds`` to ``stage`` and save."""
        self.data[stage] = round(self.data.get(stage, 0.0) + seconds, 3)
        write_json(self.path, self.data)


def run_dir(out: Path, spec: RunSpec, seed: int) -> Path:
    """Where (run, seed) keeps its checkpoint and training summary."""
    return out / "runs" / f"{spec.name}_seed{seed}"


def eval_path(out: Path, spec: RunSpec, seed: int) -> Path:
    """Where (run, seed) keeps its closed-loop rows."""
    return out / "eval" / f"{spec.name}_seed{seed}.json"


def jobs(cfg: StudyConfig) -> list[tuple[RunSpec, int]]:
    """Every (run, training seed) in execution order: tier, then seed, then run."""
    out = []
    for tier in sorted({r.tier for r in cfg.runs}):
        runs = [r for r in cfg.runs if r.tier == tier]
        for seed in range(max(cfg.seeds_of(r) for r in runs)):
            out += [(r, seed) for r in runs if seed < cfg.seeds_of(r)]
    return out


def episodes_of(cfg: StudyConfig) -> list[tuple[str, int]]:
    """The held-out test episodes ``(scenario, seed)`` every model drives."""
    return [(sc, s) for sc, n in cfg.test_episodes for s in split_seeds("test", n)]


# ----------------------------------------------------------------------------- data
def _split(cfg: StudyConfig, out: Path, split: str, workers: int) -> dict[str, Any]:
    parts = []
    for name, n_train in cfg.train_episodes:
        n = n_train if split == "train" else cfg.val_episodes
        parts.append(
            generate(
                cfg.world,
                [name],
                split_seeds(split, n),
                noise=NOISE_LEVELS[cfg.noise],
                perturb=StartPerturbation() if cfg.perturb else None,
                workers=workers,
                progress=False,
                directory=out / "data",
            )
        )
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def load_data(cfg: StudyConfig, out: Path, workers: int = 1) -> tuple[dict[str, Any], ...]:
    """The training and validation data (generated once, cached under ``out/data``)."""
    return _split(cfg, out, "train", workers), _split(cfg, out, "val", workers)


_DATA: dict[str, tuple[dict[str, Any], ...]] = {}


# ----------------------------------------------------------------------------- references
def _compact(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: r.get(k) for k in ROW_KEYS} for r in rows]


def _episode_cfg(cfg: StudyConfig, record: bool = False) -> EpisodeConfig:
    return EpisodeConfig(
        duration=cfg.duration, controller=cfg.controller, record=record, world=cfg.world
    )


def _references(
    cfg: StudyConfig, out: Path, workers: int, timer: Timer
) -> dict[tuple[str, int], float]:
    """The clean expert (the reference distance) and the lane keeper on every test episode."""
    episodes = episodes_of(cfg)
    path = out / "eval" / "expert.json"
    if not path.exists():
        t0 = time.perf_counter()
        res = evaluate(
            PolicySpec("expert", name="expert"), episodes, _episode_cfg(cfg), workers=workers
        )
        rows = _compact([r.as_dict() for r in res])
        write_json(path, {"eval_s": round(time.perf_counter() - t0, 3), "rows": rows})
        timer.add("references_s", time.perf_counter() - t0)
        log(
            f"expert: {len(rows)} episodes, success {np.mean([r['b2d_success'] for r in rows]):.3f}"
        )
    refs = {
        (r["scenario"], int(r["seed"])): max(float(r["progress"]), 1.0)
        for r in json.loads(path.read_text())["rows"]
    }
    path = out / "eval" / "lane_keep_pure_pursuit.json"
    if not path.exists():
        t0 = time.perf_counter()
        res = evaluate(
            PolicySpec("lane_keep", name="lane_keep_pure_pursuit"),
            episodes,
            _episode_cfg(cfg),
            references=refs,
            workers=workers,
        )
        rows = _compact([r.as_dict() for r in res])
        write_json(path, {"eval_s": round(time.perf_counter() - t0, 3), "rows": rows})
        timer.add("references_s", time.perf_counter() - t0)
    return refs


# ----------------------------------------------------------------------------- one run
def _train_one(cfg: StudyConfig, out: Path, spec: RunSpec, seed: int) -> dict[str, Any]:
    train_data, val_data = _DATA["data"]
    directory = run_dir(out, spec, seed)
    model_cfg = {
        "d_model": cfg.d_model,
        "num_modes": cfg.num_modes,
        "mask_ego_dynamics": cfg.mask_ego_dynamics,
        **spec.model,
    }
    tcfg = TrainConfig(
        variant=spec.variant,
        epochs=cfg.epochs,
        patience=cfg.patience,
        min_delta=cfg.min_delta,
        balance=cfg.balance,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        seed=seed,
        max_steps=cfg.max_steps,
        out=str(directory.parent),
        run_name=directory.name,
        progress=False,
        model=model_cfg,
    )
    t0, c0 = time.perf_counter(), time.process_time()
    summary = train(tcfg, train_data, val_data)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    model, _ = load_checkpoint(directory / "checkpoint.pt")
    val = evaluate_model(model, val_data).summary()
    dec = val_data["decision"].bool()
    val_dec = (
        evaluate_model(model, {k: v[dec] for k, v in val_data.items()}).summary()
        if bool(dec.any())
        else {}
    )
    hist = summary["history"]
    n = len(train_data["frame"])
    if cfg.max_steps is not None:
        n = min(n, cfg.max_steps * cfg.batch_size)
    return {
        "name": spec.name,
        "variant": spec.variant,
        "seed": seed,
        "model": model_cfg,
        "train_s": round(wall, 3),
        "train_cpu_s": round(cpu, 1),
        "epochs_run": len(hist),
        "best_epoch": summary["best_epoch"],
        "best_val_loss": summary["best_val_loss"],
        "val_loss_curve": [h.get("val_loss") for h in hist],
        "samples_per_s": round(n * len(hist) / max(float(hist[-1]["time_s"]), 1e-9), 1)
        if hist
        else 0.0,
        "class_counts": summary["class_counts"],
        "val": val,
        "val_decision": val_dec,
    }


def _job(args: tuple[StudyConfig, str, RunSpec, int, dict[str, float]]) -> dict[str, Any]:
    """Train one (run, seed) if needed, then drive its closed loop; returns its summary."""
    cfg, out_s, spec, seed, refs_flat = args
    out = Path(out_s)
    torch.set_num_threads(1)
    summary_path = run_dir(out, spec, seed) / "summary.json"
    if summary_path.exists() and (run_dir(out, spec, seed) / "checkpoint.pt").exists():
        info = json.loads(summary_path.read_text())
    else:
        info = _train_one(cfg, out, spec, seed)
        write_json(summary_path, info)
        info = {**info, "trained_now": True}
    path = eval_path(out, spec, seed)
    if not path.exists():
        refs = {(k.split("|")[0], int(k.split("|")[1])): v for k, v in refs_flat.items()}
        t0, c0 = time.perf_counter(), time.process_time()
        stages: dict[str, float] = {}
        results = evaluate(
            PolicySpec("model", str(run_dir(out, spec, seed) / "checkpoint.pt"), spec.name, seed),
            episodes_of(cfg),
            _episode_cfg(cfg),
            references=refs,
            workers=1,
            batch=cfg.lockstep,
            stage_s=stages,
        )
        eval_s, eval_cpu = time.perf_counter() - t0, time.process_time() - c0
        rows = _compact([r.as_dict() for r in results])
        stage_s = {k: round(v, 1) for k, v in stages.items()}
        write_json(
            path,
            {
                "eval_s": round(eval_s, 3),
                "eval_cpu_s": round(eval_cpu, 1),
                "stage_s": stage_s,
                "rows": rows,
            },
        )
        info["eval_s"], info["eval_cpu_s"] = round(eval_s, 3), round(eval_cpu, 1)
        info["evaluated_now"] = True
    rows = json.loads(path.read_text())["rows"]
    info["success"] = float(np.mean([r["b2d_success"] for r in rows]))
    return info


def _done(info: dict[str, Any], timer: Timer) -> None:
    if info.get("trained_now"):
        timer.add("train_process_s", float(info["train_s"]))
    if info.get("evaluated_now"):
        timer.add("closed_loop_process_s", float(info["eval_s"]))
    log(
        f"{info['name']}/s{info['seed']}: train {info.get('train_s')} s "
        f"({info.get('epochs_run')} epochs, best {info.get('best_epoch')}), "
        f"val L2 {info['val']['l2_avg_2s']:.3f}, closed loop {info.get('eval_s', '-')} s, "
        f"success {100 * info['success']:.1f} %"
    )


# ----------------------------------------------------------------------------- the study
def _result_fields(cfg: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
    """What a finished (run, seed) depends on: the shared configuration, and each run's.

    Returns ``(shared, runs)``: the configuration less the schedule (runs, seed cap,
    contrasts, bootstrap, lockstep group size), and per run name what that run trains
    (less its ``tier`` and ``seeds``).
    """
    schedule = ("runs", "seeds", "contrasts", "bootstrap", "lockstep", "ability")
    shared = {k: v for k, v in cfg.items() if k not in schedule}
    # Studies written before there were worlds have no `world`: they drove highway-env.
    shared.setdefault("world", "highway")
    runs = {
        r["name"]: json.dumps(
            {k: v for k, v in r.items() if k not in ("tier", "seeds")}, sort_keys=True
        )
        for r in cfg["runs"]
    }
    return shared, runs


def compatible(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    """Why a study written with ``old`` cannot resume under ``new`` (None: it can).

    A resumed study may reorder runs, change seed counts, contrasts, the bootstrap, the
    lockstep group size or the pooled group, add runs and leave runs out, but not change
    the data, the training rule, the evaluation or what a run name trains.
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
    """Run (or resume) every stage of the study."""
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    if cfg_path.exists():
        why = compatible(json.loads(cfg_path.read_text()), cfg.to_dict())
        if why is not None:
            raise SystemExit(f"{out} holds another study ({why}); use another --out")
    write_json(cfg_path, cfg.to_dict())
    record_machine(out)
    timer = Timer(out / "timings.json")
    mark = [time.perf_counter()]

    def lap(stage: str) -> None:
        now = time.perf_counter()
        timer.add(stage, now - mark[0])
        timer.add("study_wall_s", now - mark[0])
        mark[0] = now

    pending = [(s, k) for s, k in jobs(cfg) if not eval_path(out, s, k).exists()]
    untrained = [p for p in pending if not (run_dir(out, *p) / "checkpoint.pt").exists()]
    _DATA.clear()
    if untrained:
        t0 = time.perf_counter()
        _DATA["data"] = load_data(cfg, out, workers)
        timer.add("data_s", time.perf_counter() - t0)
        n = len(_DATA["data"][0]["frame"])
        log(f"data: {n} training samples, {time.perf_counter() - t0:.0f} s")
    else:
        _DATA["data"] = ({}, {})
    lap("setup_wall_s")
    refs = _references(cfg, out, workers, timer)
    lap("setup_wall_s")
    if not pending:
        return
    refs_flat = {f"{k[0]}|{k[1]}": v for k, v in refs.items()}
    _run_pool(cfg, out, pending, refs_flat, workers, timer, lap)


def _run_pool(
    cfg: StudyConfig,
    out: Path,
    pending: list[tuple[RunSpec, int]],
    refs_flat: dict[str, float],
    workers: int,
    timer: Timer,
    lap: Callable[[str], None],
) -> None:
    """Train and evaluate ``pending`` in one pool, in order (forked: workers share the data)."""
    args = [(cfg, str(out), s, k, refs_flat) for s, k in pending]
    for tier in sorted({s.tier for s, _ in pending}):
        names = [f"{s.name}/s{k}" for s, k in pending if s.tier == tier]
        log(f"tier {tier}: {len(names)} runs: {names}")
    if workers > 1 and len(args) > 1:
        with mp.get_context("fork").Pool(min(workers, len(args)), maxtasksperchild=1) as pool:
            for info in pool.imap_unordered(_job, args):
                _done(info, timer)
                lap("runs_wall_s")
    else:
        for a in args:
            _done(_job(a), timer)
            lap("runs_wall_s")


def missing(cfg: StudyConfig, out: Path) -> list[str]:
    """The (run, seed) pairs not evaluated yet."""
    return [f"{s.name}/s{k}" for s, k in jobs(cfg) if not eval_path(out, s, k).exists()]


def restore(
    bundle: dict[str, Any], out: Path, diagnosis: dict[str, Any] | None = None
) -> list[str]:
    """Write a committed bundle's finished results back as a study directory ``out``.

    The inverse of :func:`.analysis.collect` for what a bundle keeps: every reference
    policy's and every (run, seed)'s closed-loop rows, each run's training summary, the
    configuration and the timings, so that a study whose directory is lost (checkpoints
    and data included) resumes from its committed ``results/study.json``: the finished
    pairs are skipped and only the missing ones train and drive. The checkpoints are not
    in a bundle, so the diagnosis of a resumed study covers only the models trained after
    it, unless the bundle's committed ``diagnosis`` is given: it is kept beside the rows
    (``diagnosis_restored.json``, with the seeds it covers) and pooled with the new models'
    by :func:`.diagnosis.diagnose`. Returns the (run, seed) pairs restored; refuses a
    directory that holds results.
    """
    if (out / "eval").exists() and any((out / "eval").iterdir()):
        raise SystemExit(f"{out}/eval holds results already; restore into an empty --out")
    cols = bundle["columns"]
    i_ts = cols.index("train_seed")
    write_json(out / "config.json", bundle["config"])
    write_json(out / "timings.json", bundle.get("timings", {}))
    if bundle.get("machines"):
        write_json(out / "machines.json", bundle["machines"])
    restored = []
    for name, rows in bundle["episodes"].items():
        dicts = [dict(zip(cols, r, strict=True)) for r in rows]
        info = bundle["runs"].get(name, {})
        if name in ("expert", "lane_keep_pure_pursuit"):
            write_json(out / "eval" / f"{name}.json", {"eval_s": info.get("eval_s"), "rows": dicts})
            continue
        for seed_s, keep in info.items():
            seed = int(seed_s)
            mine = [d for d, r in zip(dicts, rows, strict=True) if r[i_ts] == seed]
            summary = {
                k: v for k, v in keep.items() if k not in ("eval_s", "eval_cpu_s", "stage_s")
            }
            write_json(
                out / "runs" / f"{name}_seed{seed}" / "summary.json",
                {"name": name, "seed": seed, **summary},
            )
            data = {k: keep.get(k) for k in ("eval_s", "eval_cpu_s", "stage_s")}
            write_json(out / "eval" / f"{name}_seed{seed}.json", {**data, "rows": mine})
            restored.append(f"{name}/s{seed}")
    if diagnosis is not None:
        # The committed diagnosis was written with the bundle, from every model in it.
        seeds = {
            n: sorted(int(k) for k in bundle["runs"].get(n, {})) for n in diagnosis["confusion"]
        }
        write_json(out / "diagnosis_restored.json", {**diagnosis, "seeds": seeds})
    return restored


def done_rows(out: Path, names: Sequence[str]) -> dict[str, list[dict[str, Any]]]:
    """Closed-loop rows of the reference policies ``names`` that exist under ``out``."""
    rows = {}
    for name in names:
        p = out / "eval" / f"{name}.json"
        if p.exists():
            rows[name] = json.loads(p.read_text())["rows"]
    return rows
