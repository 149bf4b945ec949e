"""Paired A/B/... of installs of pgs-supervision: the same timings, alternated, one run.

Each round runs one short child process per interpreter (``--python A --python B
[--python C ...]``, the order rotated and reversed from round to round), so all see the
same machine state; a child times the public calls only (``sat.box_overlap``,
``sat.box_separation`` forward + backward and, optionally, ``PGSLoss`` at VAD scale), so
any version of the package can be measured. ``--reference`` adds the last interpreter once
more with ``PGS_KERNELS=reference`` (every op on the eager reference), at the sizes up to
``--reference-max``. Per method the report gives each install's median over rounds of its
per-round median (pairs/s or ms) and the median of the per-round ratios X / A. Shapely 2.x
(vectorised ``intersects`` of polygons built from the same box parameters) is timed in the
first install's children at 1e6 pairs for the "x shapely" column (of the last install).

    python benchmarks/compare_installs.py --python /old/venv/bin/python
        --python .venv/bin/python --sizes 1e6,1e7 --rounds 5   (one command line)
    ... --python OLD --python BASELINE --python AVX2 --label old --label baseline
        --label x86-64-v3 --reference --loss
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, math, sys, time
import torch
torch.set_num_threads(1)
from pgs_supervision import sat
sizes, loss, shapely_n = json.loads(sys.argv[1])

def pairs(n):
    g = torch.Generator().manual_seed(0)
    a = torch.empty(n, 5, dtype=torch.float64)
    a[:, :2] = torch.rand(n, 2, generator=g, dtype=torch.float64) * 1000
    a[:, 2] = 3.0 + 2.0 * torch.rand(n, generator=g, dtype=torch.float64)
    a[:, 3] = 1.5 + torch.rand(n, generator=g, dtype=torch.float64)
    a[:, 4] = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    b = a[torch.randperm(n, generator=g)].clone()
    b[:, :2] = a[:, :2] + (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 11.0
    return a.float(), b.float()

def median_time(fn, reps):
    fn(); fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter(); fn(); ts.append(time.perf_counter() - t)
    return sorted(ts)[len(ts) // 2]

out = {}
for n in sizes:
    a, b = pairs(n)
    reps = max(5, int(2e7 // n))
    out[f"box_overlap {n:.0e}"] = n / median_time(lambda: sat.box_overlap(a, b), reps)
    out[f"box_separation fwd {n:.0e}"] = n / median_time(lambda: sat.box_separation(a, b), reps)
    ag, bg = a.clone().requires_grad_(), b.clone().requires_grad_()
    def fwd_bwd():
        sat.box_separation(ag, bg).sum().backward()
        ag.grad = bg.grad = None
    out[f"box_separation fwd+bwd {n:.0e}"] = n / median_time(fwd_bwd, max(3, reps // 4))
if shapely_n:
    import shapely
    a, b = pairs(shapely_n)
    an, bn = a.double(), b.double()
    def shp():
        pa, pb = sat.box_corners(an).numpy(), sat.box_corners(bn).numpy()
        return shapely.intersects(shapely.polygons(pa), shapely.polygons(pb))
    out[f"shapely from params {shapely_n:.0e}"] = shapely_n / median_time(shp, 3)
if loss:
    sys.path.insert(0, loss)
    from loss_overhead import vad_scale_inputs, loss_step
    import pgs_supervision as pgs
    x = vad_scale_inputs(32)
    crit = pgs.PGSLoss(w_imitation=1.0, label_horizon=4)
    out["PGSLoss fwd+bwd B=32 (ms)"] = 1e3 * median_time(lambda: loss_step(crit, x), 30)
print(json.dumps(out))
"""


def run_child(
    python: str, sizes: list[int], loss: bool, shapely_n: int, env: dict[str, str] | None = None
) -> dict[str, float]:
    arg = json.dumps([sizes, str(ROOT / "benchmarks") if loss else "", shapely_n])
    res = subprocess.run(
        [python, "-c", _CHILD, arg],
        capture_output=True,
        text=True,
        check=False,
        cwd="/",
        env={**os.environ, **(env or {})},
    )
    if res.returncode != 0:
        raise RuntimeError(f"{python}: {res.stderr[-2000:]}")
    result: dict[str, float] = json.loads(res.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--python", action="append", required=True, help="interpreter (A, B, ...)")
    p.add_argument("--label", action="append", default=None, help="a name per --python")
    p.add_argument("--reference", action="store_true", help="also the last with the reference")
    p.add_argument("--reference-max", type=float, default=1e6, help="largest size for it")
    p.add_argument("--sizes", default="1e6,1e7")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--loss", action="store_true", help="also PGSLoss at VAD scale")
    p.add_argument("--shapely", type=float, default=1e6, help="pairs for shapely (0: skip)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    if len(args.python) < 2:
        p.error("give --python at least twice: the baseline install, then the candidates")
    labels = args.label or [chr(ord("A") + i) for i in range(len(args.python))]
    if len(labels) != len(args.python):
        p.error("give one --label per --python")
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    installs = [(lab, py, None, sizes) for lab, py in zip(labels, args.python, strict=True)]
    if args.reference:
        ref_sizes = [n for n in sizes if n <= args.reference_max]
        installs.append(("reference", args.python[-1], {"PGS_KERNELS": "reference"}, ref_sizes))
    rounds: list[list[dict[str, float]]] = [[] for _ in installs]
    for r in range(args.rounds):
        order = list(range(len(installs)))
        order = order[r % len(order) :] + order[: r % len(order)]
        for i in order if r % 2 == 0 else order[::-1]:
            _, python, env, child_sizes = installs[i]
            shapely_n = int(args.shapely) if i == 0 and r == 0 else 0
            rounds[i].append(run_child(python, child_sizes, args.loss, shapely_n, env))
        print(f"round {r + 1}/{args.rounds} done", file=sys.stderr, flush=True)
    shapely = next((v for k, v in rounds[0][0].items() if k.startswith("shapely")), None)
    keys = [k for k in rounds[1][0] if not k.startswith("shapely")]
    names = [lab for lab, *_ in installs]
    lines = [
        "; ".join(f"{lab} = {py}" + (" (PGS_KERNELS=reference)" if env else "")
                  for lab, py, env, _ in installs),
        f"{args.rounds} rotating rounds, one thread, float32",
        "",
        "| method | " + " | ".join(names) + " | "
        + " | ".join(f"{n} / {names[0]}" for n in names[1:])
        + f" | {names[len(args.python) - 1]} x shapely from params |",
        "|---|" + "---:|" * (2 * len(names)),
    ]  # fmt: skip
    summary: dict[str, dict[str, object]] = {}
    for key in keys:
        ms = key.endswith("(ms)")
        unit = (lambda v: f"{v:.2f} ms") if ms else (lambda v: f"{v / 1e6:.1f} M/s")
        per = [[x[key] for x in rs if key in x] for rs in rounds]
        cells = [unit(statistics.median(v)) if v else "-" for v in per]
        ratios = []
        for v in per[1:]:
            pairs = list(zip(per[0], v, strict=False))
            ratios.append(f"{statistics.median(b / a for a, b in pairs):.2f}" if pairs else "-")
        last = per[len(args.python) - 1]
        vs = "-"
        if not ms and shapely is not None and last:
            vs = f"{statistics.median(last) / shapely:.0f}x"
        lines.append(f"| {key} | " + " | ".join(cells + ratios) + f" | {vs} |")
        summary[key] = {name: v for name, v in zip(names, per, strict=True)}
    if shapely is not None:
        lines.append(f"\nshapely from params at {args.shapely:.0e}: {shapely / 1e6:.3f} M/s")
    print("\n".join(lines))
    if args.json:
        out = {"installs": [[lab, py, env] for lab, py, env, _ in installs], "rounds": summary}
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
