"""Training throughput of the VAD-like planner: the study's settings against the old ones.

::

    python -m examples.vad_like.bench_train --data outputs/study/data/<cache>.pt ... --steps 20
    python -m examples.vad_like.bench_train --study outputs/study --steps 40

(``--study``: the full study's ``moderate`` training data from that study directory's
cache, the data the study's runs train on.)

Trains ``--steps`` optimizer steps (after 2 warm-up steps) of ``base`` and ``all`` on real
samples in each setting, one torch thread, the settings interleaved round by round so
that a shared machine's load hits them alike, and prints samples/s per setting:

* ``old``: 6 agent modes, every batch padded to 16 agents / 16 lanes (the previous study);
* ``dense``: 3 agent modes and :func:`~examples.vad_like.train.trim_padding` per batch, the
  map encoder run on every lane slot (as on CUDA);
* ``new``: as ``dense``, the map encoder run on the lanes with a valid point only (the
  CPU default, :class:`~examples.vad_like.model.PolylineEncoder`).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from .model import PlannerConfig, VADLikePlanner, model_inputs
from .samples import load_data
from .study import FULL
from .study.runner import load_data as load_study_data
from .train import VARIANTS, TrainConfig, build_loss, compute_losses, make_loader

SETTINGS = {
    "old": {"num_modes": 6, "trim": False, "pack": False},
    "dense": {"num_modes": 3, "trim": True, "pack": False},
    "new": {"num_modes": 3, "trim": True, "pack": "auto"},
}


def _rate(data: dict, variant: str, setting: dict, steps: int, batch: int) -> float:
    spec = VARIANTS[variant]
    torch.manual_seed(0)
    model = VADLikePlanner(PlannerConfig(head=spec.head, num_modes=setting["num_modes"]))
    model.map_encoder.pack = setting["pack"]
    loss_fn = build_loss(spec, TrainConfig(), None)
    opt = torch.optim.AdamW(model.parameters(), 1e-3)
    loader = make_loader(data, batch, shuffle=True, seed=0, trim=setting["trim"])
    seen, t0 = 0, 0.0
    for i, b in enumerate(loader):
        if i == 2:
            seen, t0 = 0, time.perf_counter()
        out = model(**model_inputs(b))
        loss, _ = compute_losses(out, b, loss_fn, variant=spec)
        opt.zero_grad()
        loss.backward()
        opt.step()
        seen += int(b["centerlines"].shape[0])
        if i >= steps + 1:
            break
    return seen / (time.perf_counter() - t0)


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    """Command-line entry point; returns samples/s per ``variant/setting``."""
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", nargs="+", help="dataset dicts saved with torch.save (joined)")
    src.add_argument("--study", help="a study directory: its moderate training data")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.study:
        data = load_study_data(FULL, Path(args.study))[0]
    else:
        parts = [load_data(path) for path in args.data]
        data = {k: torch.cat([d[k] for d in parts]) for k in parts[0]}
    rates: dict[str, list[float]] = {}
    for _ in range(args.rounds):
        for variant in ("base", "all"):
            for name, setting in SETTINGS.items():
                r = _rate(data, variant, setting, args.steps, args.batch_size)
                rates.setdefault(f"{variant}/{name}", []).append(r)
    out = {k: sum(v) / len(v) for k, v in rates.items()}
    for k, v in out.items():
        print(f"{k}: {v:.0f} samples/s (rounds: {', '.join(f'{x:.0f}' for x in rates[k])})")
    return out


if __name__ == "__main__":
    main()
