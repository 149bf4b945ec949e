r"""The causal-confusion study in closed loop: does PGS stop a planner from copying?

::

    python -m examples.vad_like.study --quick         # smoke run, a few minutes on 2 cores
    python -m examples.vad_like.study                 # the full study (resumable)
    python -m examples.vad_like.study --report-only   # tables, figures, RESULTS.md
    python -m examples.vad_like.study --restore examples/vad_like/results/study.json
                                                      # resume from the committed bundle
    python -m examples.vad_like.study --tiers 1       # the 2 x 2 alone (the budgeted unit)
    python -m examples.vad_like.study --world carla   # the CARLA-town study (Town06)

The design (:mod:`.config`) is a 2 x 2: {PGS_Base, PGS_All} x {the ego's executed yaw
rate and acceleration masked, unmasked}, 10 training seeds per arm, every model driving
one fixed held-out test set (highway 100, merge 300, overtake 300 episodes). Giving an
imitation planner the expert's own executed dynamics lets it copy them (the copycat
shortcut); if perception-guided supervision keeps the planner on the causes it can see
(lanes, agents), All loses less than Base when the shortcut is open. **The primary
contrast, declared before running** (:data:`.config.PRIMARY`), is that interaction on
the Merging+Overtaking mean success: (All - Base | unmasked) - (All - Base | masked).

Modules, one concern each:

* :mod:`.config` -- the runs, the data and evaluation, the declared contrasts;
* :mod:`.runner` -- data, the reference policies, training and closed loop in one pool;
* :mod:`.analysis` -- the compact bundle and every number from it;
* :mod:`.diagnosis` -- why PGS_All collides (lane-slot confusion, STPS targets, NTPS);
* :mod:`.figures` -- the pictures;
* :mod:`.report` -- tables, the generated discussion, RESULTS.md;
* :mod:`.carla_report` -- the CARLA-town study's RESULTS.md and figures.

``--world carla`` runs the CARLA-town study instead (:data:`.config.CARLA_FULL`): PGS_Base,
PGS_All and the best control of the highway studies, 5 training seeds each, on the CARLA
world's Town06 (:mod:`examples.vad_like.worlds.carla`), every model driving one shared
held-out test set per Bench2Drive ability; its primary contrast, declared before it ran,
is All - Base on the mean success over the five abilities
(:data:`.config.CARLA_PRIMARY`). Its report goes to ``examples/vad_like/carla_study/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from . import carla_report
from .config import (
    CARLA_FULL,
    CARLA_QUICK,
    CONTRASTS,
    FULL,
    PRIMARY,
    QUICK,
    RUNS,
    Contrast,
    RunSpec,
    StudyConfig,
)
from .report import report
from .runner import jobs, log, restore, run_study

__all__ = [
    "CARLA_FULL",
    "CARLA_QUICK",
    "CONTRASTS",
    "FULL",
    "PRIMARY",
    "QUICK",
    "RUNS",
    "Contrast",
    "RunSpec",
    "StudyConfig",
    "jobs",
    "main",
    "run_study",
    "with_tiers",
]


def with_tiers(cfg: StudyConfig, tiers: str) -> StudyConfig:
    """``cfg`` with only the runs whose tier is in the comma-separated list ``tiers``.

    Raises:
        ValueError: ``tiers`` names no tier of ``cfg``'s runs, or is not a list of integers.
    """
    try:
        wanted = {int(t) for t in tiers.split(",") if t.strip()}
    except ValueError:
        raise ValueError(f"`--tiers` must be comma-separated integers, got {tiers!r}") from None
    have = sorted({r.tier for r in cfg.runs})
    if not wanted or not wanted <= set(have):
        raise ValueError(f"`--tiers` {tiers!r} must name tiers of this study's runs: {have}")
    return dataclasses.replace(cfg, runs=tuple(r for r in cfg.runs if r.tier in wanted))


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (see the module docstring)."""
    p = argparse.ArgumentParser(description="The causal-confusion study (closed loop)")
    p.add_argument("--quick", action="store_true", help="smoke-sized study (a few minutes)")
    p.add_argument(
        "--world",
        choices=("highway", "carla"),
        default="highway",
        help="highway: the causal-confusion study; carla: the CARLA-town study (Town06)",
    )
    p.add_argument("--out", default=None, help="output dir (outputs/study[_carla][_quick])")
    p.add_argument("--workers", type=int, default=2, help="processes for runs and episodes")
    p.add_argument("--report-only", action="store_true", help="report what is finished")
    p.add_argument(
        "--results",
        default=None,
        help="directory of RESULTS.md, results/ and figures/ to write (default: "
        "examples/vad_like, or examples/vad_like/carla_study with --world carla, for the "
        "full study; none for --quick)",
    )
    p.add_argument(
        "--restore",
        default=None,
        metavar="BUNDLE",
        help="first write a committed results/study.json (and the diagnosis.json beside "
        "it) back into --out (an empty directory), so that only the (run, seed) pairs it "
        "lacks train and drive",
    )
    p.add_argument(
        "--tiers",
        default=None,
        metavar="N[,N...]",
        help="train and drive only the runs of these tiers (e.g. 1: the causal-confusion "
        "2 x 2; the others stay pending for a later call without --tiers)",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    carla = args.world == "carla"
    configs = {(False, False): FULL, (False, True): QUICK}
    configs |= {(True, False): CARLA_FULL, (True, True): CARLA_QUICK}
    cfg = configs[(carla, args.quick)]
    if args.tiers is not None:
        cfg = with_tiers(cfg, args.tiers)
    name = "outputs/study" + ("_carla" if carla else "") + ("_quick" if args.quick else "")
    out = Path(args.out or name)
    here = Path(__file__).resolve().parents[1]
    default_results = here / "carla_study" if carla else here
    results = Path(args.results) if args.results else (None if args.quick else default_results)
    t0 = time.perf_counter()
    if args.restore:
        bundle_path = Path(args.restore)
        diag_path = bundle_path.with_name("diagnosis.json")
        diag = json.loads(diag_path.read_text()) if diag_path.exists() else None
        done = restore(json.loads(bundle_path.read_text()), out, diag)
        log(f"restored {len(done)} (run, seed) pairs from {args.restore} into {out}")
    if not args.report_only:
        run_study(cfg, out, workers=args.workers)
    write = carla_report.report if carla else report
    res = write(cfg, out, results=results, workers=args.workers)
    log(f"report written ({time.perf_counter() - t0:.0f} s this call)")
    print(res["summary"])
    return res
