"""Training throughput of the VAD-like planner: the study's settings against the old ones.

::

    python -m examples.vad_like.bench_train --data outputs/study/data/<cache>.pt ... --steps 20

Trains ``--steps`` optimizer steps (after 2 warm-up steps) of ``base`` and ``all`` on real
samples in each setting, one torch thread, the settings interleaved round by round so
that a shared machine's load hits them alike, and prints samples/s per setting:

* ``old``: 6 agent modes, every batch padded to 16 agents / 16 lanes (the previous study);
* ``new``: 3 agent modes and :func:`~examples.vad_like.train.trim_padding` per batch.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import torch

from .model import PlannerConfig, VADLikePlanner, model_inputs
from .train import VARIANTS, TrainConfig, build_loss, compute_losses, load_data, make_loader

SETTINGS = {"old": {"num_modes": 6, "trim": False}, "new": {"num_modes": 3, "trim": True}}


def _rate(data: dict, variant: str, setting: dict, steps: int, batch: int) -> float:
    spec = VARIANTS[variant]
    torch.manual_seed(0)
    model = VADLikePlanner(PlannerConfig(head=spec.head, num_modes=setting["num_modes"]))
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
    p.add_argument(
        "--data", required=True, nargs="+", help="dataset dicts saved with torch.save (joined)"
    )
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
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
