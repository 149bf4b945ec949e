r"""The causal-confusion study in closed loop: does PGS stop a planner from copying?

::

    python -m examples.vad_like.study --quick         # smoke run, a few minutes on 2 cores
    python -m examples.vad_like.study                 # the full study (resumable)
    python -m examples.vad_like.study --report-only   # tables, figures, RESULTS.md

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
* :mod:`.report` -- tables, the generated discussion, RESULTS.md.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from .config import CONTRASTS, FULL, PRIMARY, QUICK, RUNS, Contrast, RunSpec, StudyConfig
from .report import report
from .runner import jobs, log, run_study

__all__ = [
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
]


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (see the module docstring)."""
    p = argparse.ArgumentParser(description="The causal-confusion study (closed loop)")
    p.add_argument("--quick", action="store_true", help="smoke-sized study (a few minutes)")
    p.add_argument("--out", default=None, help="output dir (outputs/study[_quick])")
    p.add_argument("--workers", type=int, default=2, help="processes for runs and episodes")
    p.add_argument("--report-only", action="store_true", help="report what is finished")
    p.add_argument(
        "--results",
        default=None,
        help="directory of RESULTS.md, results/ and figures/ to write (default: "
        "examples/vad_like for the full study, none for --quick)",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = QUICK if args.quick else FULL
    out = Path(args.out or ("outputs/study_quick" if args.quick else "outputs/study"))
    results = (
        Path(args.results)
        if args.results
        else (None if args.quick else Path(__file__).resolve().parents[1])
    )
    t0 = time.perf_counter()
    if not args.report_only:
        run_study(cfg, out, workers=args.workers)
    res = report(cfg, out, results=results, workers=args.workers)
    log(f"report written ({time.perf_counter() - t0:.0f} s this call)")
    print(res["summary"])
    return res
