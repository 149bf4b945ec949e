"""Tables, the generated discussion and ``RESULTS.md``, every number from the bundle.

Nothing in the report is typed by hand: the tables and the discussion are functions of
the committed bundle (``results/study.json``), of the diagnosis (``results/
diagnosis.json``) and of the configuration, and each sentence that states a direction is
chosen by the contrast's verdict, so the text cannot claim more than its intervals.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from . import diagnosis, figures
from .analysis import analyse, collect
from .config import NAMES, OUTCOMES, PERCENT_METRICS, PRIMARY, StudyConfig, outcomes_of
from .runner import jobs, log, missing, write_json

__all__ = [
    "bundle_of",
    "discussion",
    "fmt",
    "group_names",
    "missing_pairs",
    "readme_paragraph",
    "replication",
    "report",
    "results_md",
    "tables",
    "timing_table",
    "total_pairs",
    "update_readme",
]

COMMAND = "python -m examples.vad_like.study"
RERUN = "rerun_tier1.json"
"""The 2 x 2 (tier 1) re-run from an empty directory, its own bundle beside ``study.json``."""
BUDGET_S = 3 * 3600.0
"""The study's wall-time budget on 2 cores (issue 23)."""


def _scale(metric: str) -> float:
    return 1.0 if metric in PERCENT_METRICS else 100.0  # the 0/1 outcomes are x 100


def group_names(bundle: dict[str, Any]) -> tuple[str, str]:
    """The pooled group's title and short label: Merging+Overtaking (M+O) in highway-env."""
    ability = bundle["config"].get("ability")
    if not ability or list(ability) == ["merge", "overtake"]:
        return "Merging+Overtaking", "M+O"
    return f"the {len(ability)} abilities ({', '.join(ability)})", "pooled"


def fmt(x: float | None, metric: str = "b2d_success", sign: bool = False) -> str:
    """A value of ``metric`` in report units (percent or points), one decimal."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if not math.isfinite(x):
        return "inf" if x > 0 else "-inf"
    v = x * _scale(metric)
    return f"{v:+.1f}" if sign else f"{v:.1f}"


def _iv(d: dict[str, Any] | None, metric: str = "b2d_success") -> str:
    if not d:
        return "-"
    return f"[{fmt(d['low'], metric)}, {fmt(d['high'], metric)}]"


def _cell(o: dict[str, Any] | None, metric: str, boot: bool = False) -> str:
    if not o:
        return "-"
    return f"{fmt(o['mean'], metric)} {_iv(o['boot' if boot else 't'], metric)}"


def _name(policy: str) -> str:
    return NAMES.get(policy, policy)


def _policies(bundle: dict[str, Any]) -> list[str]:
    order = ["expert", "lane_keep_pure_pursuit"] + [r["name"] for r in bundle["config"]["runs"]]
    return [p for p in order if p in bundle["episodes"]]


def _half_width(c: dict[str, Any], key: str) -> float:
    return 0.5 * (c[key]["high"] - c[key]["low"])


# ----------------------------------------------------------------------------- tables
def tables(bundle: dict[str, Any], res: dict[str, Any]) -> str:
    """The Markdown tables of an analysed bundle."""
    out = res["outcomes"]
    scenarios = [s for s, _ in bundle["config"]["test_episodes"]]
    policies = _policies(bundle)
    title, short = group_names(bundle)
    metrics = outcomes_of(bundle["config"].get("world", "highway"))
    lines = [
        f"### Success (Bench2Drive-style) per scenario and on {title}",
        "",
        "Mean over training seeds with the 95 % t-interval over the per-seed means; for the "
        f"{short} mean also the crossed bootstrap (seeds and the shared episodes resampled) "
        "and the per-seed values. The references (one policy, no training seeds) show the "
        "episode bootstrap.",
        "",
        "| policy | seeds | " + " | ".join(scenarios) + f" | **{short}** t-interval | {short} "
        f"bootstrap | {short} per seed |",
        "|---|---|" + "---|" * len(scenarios) + "---|---|---|",
    ]
    for p in policies:
        o = out[p]
        ref = p in ("expert", "lane_keep_pure_pursuit")
        ab = o.get("ability", {}).get("b2d_success")
        cells = [_cell(o[sc]["b2d_success"], "b2d_success", boot=ref) for sc in scenarios]
        per_seed = " / ".join(f"{100 * v:.0f}" for v in ab["per_seed"]) if ab and not ref else "-"
        lines.append(
            f"| {_name(p)} | {ab['seeds'] if ab and not ref else '-'} | "
            + " | ".join(cells)
            + f" | **{_cell(ab, 'b2d_success', boot=ref)}** | {_cell(ab, 'b2d_success', True)} "
            f"| {per_seed} |"
        )
    for group, gtitle in (("ability", title), ("highway", "highway")):
        if not any(group in out[p] for p in policies):
            continue
        lines += [
            "",
            f"### The outcome set on {gtitle} (t-interval over seeds; references: episode "
            "bootstrap)",
            "",
            "| policy | " + " | ".join(metrics[m].split(" (")[0] for m in metrics) + " |",
            "|---|" + "---|" * len(metrics),
        ]
        for p in policies:
            ref = p in ("expert", "lane_keep_pure_pursuit")
            o = out[p].get(group, {})
            lines.append(
                f"| {_name(p)} | "
                + " | ".join(_cell(o.get(m), m, boot=ref) for m in metrics)
                + " |"
            )
    lines += [
        "",
        "### Contrasts (same episodes for every model)",
        "",
        "Points of the outcome (percentage points; route completion in % of the expert's "
        "distance). Welch-Satterthwaite interval over the seed means of each arm; crossed "
        "bootstrap (each arm's seeds resampled independently, one episode resample "
        "shared). A direction is claimed only when both intervals exclude 0. Role: "
        "`primary` and `secondary` were declared in `study/config.py` before the runs; "
        "`post-hoc` ones were added after results were seen.",
        "",
        "| role | contrast | outcome | episodes | seeds | value | Welch 95 % | bootstrap 95 % "
        "| seed wins/losses (p) | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in res["contrasts"].values():
        m = c["metric"]
        wl = f"{c['seed_wins']}/{c['seed_losses']} ({c['sign_p']:.3f})" if "seed_wins" in c else "-"
        lines.append(
            f"| {c['role']} | {c['label']} | {m} | {'+'.join(c['scenarios'])} | "
            f"{' / '.join(str(s) for s in c['seeds'])} | {fmt(c['value'], m, sign=True)} "
            f"| {_iv(c['welch'], m)} | {_iv(c['boot'], m)} | {wl} | {c['verdict']} |"
        )
    lines += [
        "",
        "### Training runs (mean over seeds)",
        "",
        "'stopped' counts the runs that early stopping ended before the epoch cap.",
        "",
        "| model | seeds | epochs run | best epoch | stopped | train s | samples/s | val L2 2 s "
        "| lane-slot accuracy (val) | closed-loop s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    cap = int(bundle["config"]["epochs"])
    for p in policies:
        runs = bundle["runs"].get(p, {})
        seeds = [v for v in runs.values() if isinstance(v, dict) and v.get("epochs_run")]
        if not seeds:
            continue

        def mean(key: str, sub: str | None = None, rows: list[dict[str, Any]] = seeds) -> str:
            vals = [(r[key] if sub is None else r[key].get(sub)) for r in rows]
            vals = [v for v in vals if v is not None]
            return f"{np.mean(vals):.3g}" if vals else "-"

        stopped = sum(1 for r in seeds if r["epochs_run"] < cap)
        lines.append(
            f"| {_name(p)} | {len(seeds)} | {mean('epochs_run')} | {mean('best_epoch')} "
            f"| {stopped}/{len(seeds)} | {mean('train_s')} | {mean('samples_per_s')} "
            f"| {mean('val', 'l2_avg_2s')} | {mean('val', 'lane_acc')} | {mean('eval_s')} |"
        )
    stage_rows = []
    n_eps = sum(n for _, n in bundle["config"]["test_episodes"])
    for p in policies:
        runs = [v for v in bundle["runs"].get(p, {}).values() if isinstance(v, dict)]
        staged = [r for r in runs if r.get("stage_s") and r.get("eval_s")]
        if not staged:
            continue
        st = {
            k: np.mean([r["stage_s"].get(k, 0.0) for r in staged])
            for k in ("observe", "forward", "simulate")
        }
        total = float(np.mean([r["eval_s"] for r in staged]))
        stage_rows.append(
            f"| {_name(p)} | {len(staged)} | {total:.0f} | {1000 * total / n_eps:.0f} | "
            + " | ".join(f"{v:.0f} ({100 * v / total:.0f} %)" for v in st.values())
            + " |"
        )
    if stage_rows:
        lines += [
            "",
            f"### Closed-loop stages per model (seconds of one process for the {n_eps} test "
            "episodes, mean over seeds; measured by the runner)",
            "",
            "| model | seeds | closed loop s | ms per episode | perceive + batch | planner forward "
            "| control + simulation + scoring |",
            "|---|---|---|---|---|---|---|",
            *stage_rows,
        ]
    return "\n".join(lines)


def timing_table(bundle: dict[str, Any]) -> str:
    t = bundle.get("timings", {})
    if not t:
        return "No timings recorded."
    rows = [f"| {k} | {v:.0f} |" for k, v in t.items()]
    return "\n".join(["| stage | seconds |", "|---|---|", *rows])


# ----------------------------------------------------------------------------- text
def _c(res: dict[str, Any], name: str) -> dict[str, Any] | None:
    return res["contrasts"].get(name)


def _says(c: dict[str, Any]) -> str:
    """``+4.8 points (Welch [-1.3, 10.8], bootstrap [-7.0, 16.5])``."""
    m = c["metric"]
    unit = " points" if m != "route_completion" else " % points"
    return (
        f"{fmt(c['value'], m, sign=True)}{unit} (Welch 95 % {_iv(c['welch'], m)}, "
        f"bootstrap {_iv(c['boot'], m)})"
    )


def _direction(c: dict[str, Any], up: str, down: str, none: str) -> str:
    v = c["verdict"]
    if v.startswith("positive"):
        return up
    if v.startswith("negative"):
        return down
    return none


def discussion(bundle: dict[str, Any], res: dict[str, Any], diag: dict[str, Any] | None) -> str:
    """The discussion, generated.

    Every number comes from ``res`` / ``diag``, every directional claim from a verdict.
    """
    out: list[str] = []
    o = res["outcomes"]
    p = _c(res, PRIMARY.name)
    status = missing_pairs(bundle)
    n_pairs = total_pairs(bundle)
    out.append(
        f"**How to read this.** Every number below is computed from `results/study.json` "
        f"by `{COMMAND} --report-only` (the text too: `study/report.py`). The study is "
        + (
            f"**complete**: {n_pairs} (run, seed) pairs."
            if not status
            else f"**incomplete**: {n_pairs - len(status)} of {n_pairs} (run, seed) pairs "
            "finished; every interval below covers only the finished seeds."
        )
    )
    out.append("")
    out.append("### Does PGS stop the planner from copying?")
    out.append("")
    if p is None:
        out.append("The primary contrast is not measured yet.")
    else:
        cb, ca = _c(res, "copycat_base"), _c(res, "copycat_all")
        hw_w, hw_b = _half_width(p, "welch"), _half_width(p, "boot")
        answer = _direction(
            p,
            "**Yes, in part or in full: PGS_All loses less to the copycat shortcut than "
            "PGS_Base.**",
            "**No: PGS_All loses more to the copycat shortcut than PGS_Base.**",
            "**Not detectably: this study finds no difference in how much PGS_All and "
            "PGS_Base lose to the copycat shortcut.**",
        )
        out.append(
            f"{answer} The primary contrast, declared before the runs, is the interaction "
            f"(All - Base | ego dynamics unmasked) - (All - Base | masked) on the "
            f"Merging+Overtaking mean success: {_says(p)}, "
            f"{' / '.join(str(s) for s in p['seeds'])} seeds per arm, {p['episodes']} "
            f"shared episodes; verdict: {p['verdict']}."
        )
        out.append("")
        out.append(
            f"- Interval width: half-widths {hw_w * 100:.1f} (Welch) and {hw_b * 100:.1f} "
            f"(bootstrap) points, against the aim of 6.0 "
            + ("(reached by both)." if max(hw_w, hw_b) <= 0.06 else "(not reached by both).")
        )
        if cb is not None:
            out.append(
                f"- Copycat loss of PGS_Base (unmasked - masked): {_says(cb)}; {cb['verdict']}."
            )
        if ca is not None:
            out.append(f"- Copycat loss of PGS_All: {_says(ca)}; {ca['verdict']}.")
        if cb is not None and ca is not None and cb["value"] < 0:
            share = p["value"] / -cb["value"] if cb["value"] != 0 else math.nan
            out.append(
                f"- As a share of Base's copycat loss, the interaction is {100 * share:.0f} % "
                "(a ratio of two estimates; read it with both intervals above)."
            )
        for name, what in (("all_base", "masked"), ("all_base_ego", "unmasked")):
            c = _c(res, name)
            if c is not None:
                out.append(
                    f"- All - Base with the ego dynamics {what}: {_says(c)}; {c['verdict']}."
                )
    out.append("")
    out.append("### The declared secondaries")
    out.append("")
    secondaries = [c for c in res["contrasts"].values() if c["role"] == "secondary"]
    out.append(
        f"{len(secondaries)} secondary contrasts were declared with the primary, each at "
        "95 % and none corrected for multiplicity: if none had an effect, about "
        f"{0.05 * len(secondaries):.1f} of them would exclude 0 by chance. Read a detected "
        "secondary as a lead for a follow-up, not as a finding."
    )
    out.append("")
    for c in secondaries:
        out.append(
            f"- {c['label']} ({c['metric']}, {'+'.join(c['scenarios'])}): {_says(c)}; "
            f"{c['verdict']}."
        )
    posthoc = [c for c in res["contrasts"].values() if c["role"] == "post-hoc"]
    if posthoc:
        out.append("")
        out.append("Added after the results were seen (post-hoc):")
        out.append("")
        for c in posthoc:
            out.append(f"- {c['label']} ({c['metric']}): {_says(c)}; {c['verdict']}.")
    out.append("")
    out.append("### Outcomes beside success")
    out.append("")
    for pol in ("base", "all", "base_ego", "all_ego"):
        if pol not in o or "ability" not in o[pol]:
            continue
        a = o[pol]["ability"]
        parts = [
            f"{OUTCOMES[m].split(' (')[0]} {_cell(a[m], m)}"
            for m in OUTCOMES
            if a.get(m) is not None
        ]
        out.append(f"- {_name(pol)}, Merging+Overtaking: " + "; ".join(parts) + ".")
    if diag:
        out.append("")
        out.append("### Why PGS_All collides more")
        out.append("")
        out.extend(_control_lines(res))
        out.extend(diagnosis.summary_lines(diag, res))
    return "\n".join(out)


#: The controls of the collision question: (contrast, what it measures, words for a
#: positive / negative / undetected verdict).
_CONTROLS = (
    ("class_weights_all_collision", "the class weights in All, collision rate on M+O",
     "the weights add collisions", "the weights remove collisions", "no detectable change"),
    ("class_weights_all_highway", "the class weights in All, highway success",
     "the weights help on highway", "the weights cost success on highway",
     "no detectable change"),
    ("class_weights_all", "the class weights in All, M+O success",
     "the weights help", "the weights cost success", "no detectable change"),
    ("ntps_weighted_collision", "NTPS on top of weighted +STPS+MTPS, collision rate on M+O",
     "NTPS adds collisions", "NTPS removes collisions", "no detectable change"),
    ("ntps_weighted", "NTPS on top of weighted +STPS+MTPS, M+O success",
     "NTPS helps", "NTPS costs success", "no detectable change"),
)  # fmt: skip


def _control_lines(res: dict[str, Any]) -> list[str]:
    """The declared controls of the collision question, each worded by its verdict."""
    found = [(k, *words) for k, *words in _CONTROLS if k in res["contrasts"]]
    if not found:
        return []
    lines = [
        "**What the declared controls say** (secondaries, uncorrected: leads, not findings):",
        "",
    ]
    for key, what, up, down, none in found:
        c = res["contrasts"][key]
        if c["verdict"].startswith("inconclusive"):
            none = "inconclusive (the two intervals disagree)"
        seeds = " / ".join(str(s) for s in c["seeds"])
        lines.append(f"- {what}: {_direction(c, up, down, none)}, {_says(c)}, {seeds} seeds.")
    lines.append("")
    return lines


def missing_pairs(bundle: dict[str, Any]) -> list[str]:
    """(run, seed) pairs of the configuration without results in the bundle."""
    cfg = bundle["config"]
    cap = cfg.get("seeds")
    out = []
    for r in cfg["runs"]:
        n = min(r["seeds"], cap or r["seeds"])
        for k in range(n):
            if str(k) not in bundle["runs"].get(r["name"], {}):
                out.append(f"{r['name']}/s{k}")
    return out


def total_pairs(bundle: dict[str, Any]) -> int:
    """(run, seed) pairs the configuration asks for."""
    cfg = bundle["config"]
    cap = cfg.get("seeds")
    return sum(min(r["seeds"], cap or r["seeds"]) for r in cfg["runs"])


def _seeds(cfg: dict[str, Any], run: dict[str, Any]) -> int:
    return int(min(run["seeds"], cfg.get("seeds") or run["seeds"]))


def _setup(bundle: dict[str, Any]) -> str:
    cfg = bundle["config"]
    train = ", ".join(f"{s} {n}" for s, n in cfg["train_episodes"])
    test = ", ".join(f"{s} {n}" for s, n in cfg["test_episodes"])
    runs = "; ".join(
        f"`{r['name']}` ({_name(r['name'])}, {_seeds(cfg, r)} seeds)" for r in cfg["runs"]
    )
    return "\n".join(
        [
            f"- Data: `train` episodes {train}; `val` {cfg['val_episodes']} per scenario; the "
            f"IDM/MOBIL expert *executes* `{cfg['noise']}` noise (a lateral oscillation and "
            "a drift outwards in turns), with seeded start perturbations. The same data for "
            "every model.",
            f"- Training, the same rule for every model: at most {cfg['epochs']} epochs, early "
            f"stopping on the validation loss (patience {cfg['patience']}, an improvement "
            f"is a drop of more than {100 * cfg['min_delta']:.1f} %), the class-balanced "
            f"sampler ({100 * cfg['balance']:.0f} % of each epoch's draw split equally over "
            f"the target-lane classes), batch {cfg['batch_size']}, lr {cfg['lr']}, d_model "
            f"{cfg['d_model']}, {cfg['num_modes']} agent modes. The ego's executed yaw "
            "rate and acceleration are masked from the inputs except in the `*_ego` runs.",
            f"- Models: {runs}.",
            f"- Closed loop: one fixed held-out test set shared by every model, `test` seeds, "
            f"{test} episodes of {cfg['duration']:.0f} s, replanning at 2 Hz, "
            f"`{cfg['controller']}` follower at 10 Hz; each model drives its episodes in "
            f"lockstep groups of {cfg['lockstep']} (one batched planner pass per frame).",
            "- Outcomes, declared before running: **primary** "
            + OUTCOMES["b2d_success"]
            + "; secondaries: "
            + "; ".join(OUTCOMES[m] for m in OUTCOMES if m != "b2d_success")
            + ".",
            "- Statistics: t-intervals over per-seed means; Welch-Satterthwaite intervals for "
            "contrasts (any linear combination of arms); a crossed bootstrap (each arm's seeds "
            "and the shared episodes resampled independently, one episode resample for all "
            f"arms), {cfg['bootstrap']} replicates. **Primary contrast, declared before "
            f"running:** {PRIMARY.label}, on the Merging+Overtaking mean success.",
        ]
    )


def _identical_rows(a: dict[str, Any], b: dict[str, Any], policy: str) -> tuple[int, int]:
    """How many of ``policy``'s episode rows two bundles share exactly, and of how many."""
    ra, rb = a["episodes"].get(policy, []), b["episodes"].get(policy, [])
    key = {(r[0], r[1], r[2]): r for r in rb}
    return sum(1 for r in ra if key.get((r[0], r[1], r[2])) == r), len(ra)


def replication(rerun: dict[str, Any], bundle: dict[str, Any], res: dict[str, Any]) -> str:
    """The re-run of the 2 x 2 from an empty directory: its wall time and its results.

    ``rerun`` is the bundle of ``--tiers 1`` run into an empty ``--out``; ``bundle`` and
    ``res`` the committed study. Every number comes from the two bundles.
    """
    rres = analyse(rerun)
    t = rerun.get("timings", {})
    arms = [r["name"] for r in rerun["config"]["runs"]]
    models = sum(len(rerun["runs"].get(a, {})) for a in arms)
    declared = sum(_seeds(rerun["config"], r) for r in rerun["config"]["runs"])
    wall = float(t.get("study_wall_s", float("nan")))
    machines = "; ".join(
        f"{m['cpu']}, {m['logical_cpus']} logical CPUs, widest vector ISA {m['isa']}, "
        f"torch {m['torch']}"
        for m in rerun.get("machines", [])
    )
    fresh = all(t.get(k, 0.0) > 0 for k in ("data_s", "references_s", "runs_wall_s"))
    within = "within" if wall <= BUDGET_S else "over"
    per_model = [
        (float(v["train_s"]), float(v["eval_s"]))
        for a in arms
        for v in rerun["runs"].get(a, {}).values()
        if v.get("train_s") is not None and v.get("eval_s") is not None
    ]
    lines = [
        f"The causal-confusion 2 x 2 alone (`{COMMAND} --tiers 1`) was run again into an "
        f"empty directory; its bundle is [`results/{RERUN}`](results/{RERUN}). "
        f"{models} of {declared} models"
        + (
            ", with the data and both reference policies computed in the same wall time"
            if fresh
            else ""
        )
        + (f", on {machines}" if machines else "")
        + f". **Study wall {wall:.0f} s = {wall / 3600:.2f} h** (the study code's "
        f"`timings.json`: data {t.get('data_s', 0):.0f} s, references "
        f"{t.get('references_s', 0):.0f} s, training and closed loop "
        f"{t.get('runs_wall_s', 0):.0f} s; the report after it not included): {within} the "
        f"{BUDGET_S / 3600:.0f} h budget on 2 cores.",
    ]
    if per_model:
        tr = np.median([a for a, _ in per_model])
        ev = np.median([b for _, b in per_model])
        lines[-1] += (
            f" Per model, two side by side: training {tr:.0f} s, closed loop {ev:.0f} s (medians)."
        )
    same, n_expert = _identical_rows(rerun, bundle, "expert")
    counts = [_identical_rows(rerun, bundle, a) for a in arms]
    same_m, n_m = sum(k for k, _ in counts), sum(n for _, n in counts)
    o_new = rres["outcomes"].get("expert", {}).get("ability", {}).get("b2d_success")
    o_old = res["outcomes"].get("expert", {}).get("ability", {}).get("b2d_success")
    v_new = rerun["runs"].get("base", {}).get("0", {}).get("val", {}).get("l2_avg_2s")
    v_old = bundle["runs"].get("base", {}).get("0", {}).get("val", {}).get("l2_avg_2s")
    if n_m and same_m == n_m:
        models_line = (
            f"The same data, training seeds and test set as the committed models, and the "
            f"same models: all {n_m} of their episode rows are bit-identical to the "
            "committed ones. The re-run checks the budget and the determinism, not the "
            "training noise."
        )
    else:
        l2 = ""
        if v_new is not None and v_old is not None:
            l2 = (
                f"; PGS_Base seed 0 ends at validation L2 {v_new:.3f} m here, {v_old:.3f} m "
                "in the committed run"
            )
        models_line = (
            "The same data, training seeds and test set as the committed models, but not "
            f"the same models: {same_m} of their {n_m} episode rows are bit-identical to "
            f"the committed ones{l2}. So the re-run re-draws the training noise at fixed "
            "seeds: a replication, not more seeds, and it is not pooled with the "
            "committed runs."
        )
    if n_expert and o_new and o_old:
        models_line += (
            f" The clean expert (no training): {same} of {n_expert} episode rows "
            f"bit-identical, Merging+Overtaking success {fmt(o_new['mean'])} % against "
            f"{fmt(o_old['mean'])} % committed."
        )
    lines += ["", models_line]
    p_new, p_old = rres["contrasts"].get(PRIMARY.name), res["contrasts"].get(PRIMARY.name)
    if p_new is not None and p_old is not None:
        agree = (
            "the same verdict"
            if p_new["verdict"] == p_old["verdict"]
            else f"a different verdict from the committed one ({p_old['verdict']})"
        )
        lines += [
            "",
            f"The primary contrast on the re-run: {_says(p_new)}, "
            f"{' / '.join(str(k) for k in p_new['seeds'])} seeds per arm; verdict: "
            f"{p_new['verdict']}, {agree}. Committed: {_says(p_old)}.",
            "",
            "| arm | committed: M+O success, mean [t 95 %] | re-run |",
            "|---|---|---|",
        ]
        for a in arms:
            cells = [
                _cell(r["outcomes"].get(a, {}).get("ability", {}).get("b2d_success"), "b2d_success")
                for r in (res, rres)
            ]
            lines.append(f"| {_name(a)} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def results_md(
    bundle: dict[str, Any],
    res: dict[str, Any],
    diag: dict[str, Any] | None,
    rerun: dict[str, Any] | None = None,
) -> str:
    """The whole ``RESULTS.md`` (with the re-run's section where ``rerun`` is given)."""
    status = "complete" if not missing_pairs(bundle) else "incomplete"
    parts = [
        "# Does PGS stop a planner from copying? A causal-confusion test in closed loop "
        "(highway-env, reference VAD-like planner)",
        "",
        f"Generated by `{COMMAND} --report-only` from [`results/study.json`](results/study.json) "
        "(per-episode results of every model) and [`results/diagnosis.json`](results/"
        f"diagnosis.json). Status: **{status}**. The earlier Table 3 study is archived in "
        "[`results/archive/`](results/archive/README.md).",
        "",
        "## Setup",
        "",
        _setup(bundle),
        "",
        "## Discussion",
        "",
        discussion(bundle, res, diag),
        "",
        "## Figures",
        "",
        "![contrasts](figures/contrasts.png)",
        "",
        "![per-seed success](figures/per_seed.png)",
        "",
        "![a merge episode](figures/merge_episode.png)",
        "",
        "## Results",
        "",
        tables(bundle, res),
    ]
    if diag:
        parts += ["", "## Diagnosis tables", "", diagnosis.tables(diag)]
    if rerun is not None:
        parts += [
            "",
            "## The 2 x 2 re-run from an empty directory: budget and replication",
            "",
            replication(rerun, bundle, res),
        ]
    parts += [
        "",
        "## Wall time (written by the study code, `timings.json`)",
        "",
        "`*_process_s` sum each run's process seconds (two processes side by side); "
        "`runs_wall_s`, `data_s`, `references_s` and `study_wall_s` are wall time, summed "
        "over resumed calls.",
        "",
        timing_table(bundle),
        "",
    ]
    return "\n".join(parts)


README_START = "<!-- study:start (generated by python -m examples.vad_like.study --report-only) -->"
README_END = "<!-- study:end -->"


def readme_paragraph(bundle: dict[str, Any], res: dict[str, Any]) -> str:
    """The README's study paragraph: the primary contrast and its verdict, nothing more."""
    p = res["contrasts"].get(PRIMARY.name)
    n_pairs, todo = total_pairs(bundle), missing_pairs(bundle)
    cfg = bundle["config"]
    test = ", ".join(f"{n} {s}" for s, n in cfg["test_episodes"])
    head = (
        "The closed-loop study ([examples/vad_like/RESULTS.md](examples/vad_like/RESULTS.md), "
        f"`{COMMAND}`, resumable; `--quick` a few minutes; `--report-only` re-derives every "
        "number, the text included, from the committed per-episode results) asks whether "
        "PGS stops the planner from copying the expert: a 2 x 2 of {PGS_Base, PGS_All} x "
        "{the ego's executed yaw rate and acceleration masked, unmasked}, every model "
        f"driving the same held-out test set ({test} episodes)."
    )
    if p is None:
        return head + " It has not been run yet."
    status = (
        f"complete ({n_pairs} models)"
        if not todo
        else f"incomplete ({n_pairs - len(todo)} of {n_pairs} models)"
    )
    answer = _direction(
        p,
        "PGS_All loses detectably less to the copycat shortcut than PGS_Base",
        "PGS_All loses detectably more to the copycat shortcut than PGS_Base",
        "no difference is detected in how much the two lose to the copycat shortcut",
    )
    return (
        f"{head} The study is {status}. On the primary contrast, declared before the runs "
        f"(the interaction on the Merging+Overtaking mean success), {answer}: {_says(p)}, "
        f"{' / '.join(str(s) for s in p['seeds'])} training seeds per arm."
    )


def update_readme(
    readme: Path, paragraph: str, start: str = README_START, end: str = README_END
) -> None:
    """Replace what lies between the ``start`` and ``end`` markers of ``readme``.

    A README without both markers is left as it is.
    """
    text = readme.read_text()
    if start not in text or end not in text:
        return
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    readme.write_text(f"{head}{start}\n{paragraph}\n{end}{tail}")


def bundle_of(cfg: StudyConfig, out: Path, results: Path | None) -> tuple[dict[str, Any], bool]:
    """The study's bundle and whether ``out`` holds finished runs.

    Collected from ``out`` when it holds runs (and then written to
    ``results/results/study.json`` when ``results`` is given), else the committed bundle.
    """
    bundle_path = results / "results" / "study.json" if results else None
    has_runs = (out / "eval").exists() and any((out / "eval").glob("*_seed*.json"))
    if has_runs or bundle_path is None or not bundle_path.exists():
        bundle = collect(cfg, out)
        if bundle_path is not None and has_runs:
            write_json(bundle_path, bundle, indent=None)
        return bundle, has_runs
    return json.loads(bundle_path.read_text()), has_runs


def report(
    cfg: StudyConfig, out: Path, *, results: Path | None = None, workers: int = 1
) -> dict[str, Any]:
    """Collect, analyse, diagnose and write the report.

    With a study directory holding runs, the bundle is collected from it (and written to
    ``results/study.json`` when ``results`` is given); otherwise the committed bundle is
    read. The diagnosis needs the checkpoints and the data: it is recomputed when they
    are there, else read from ``results/diagnosis.json``.
    """
    diag_path = results / "results" / "diagnosis.json" if results else None
    bundle, has_runs = bundle_of(cfg, out, results)
    res = analyse(bundle)
    diag = None
    if has_runs:
        diag = diagnosis.diagnose(cfg, out, workers=workers)
        if diag is not None and diag_path is not None:
            write_json(diag_path, diag, indent=1)
    elif diag_path is not None and diag_path.exists():
        diag = json.loads(diag_path.read_text())
    text = tables(bundle, res)
    (out / "tables.md").parent.mkdir(parents=True, exist_ok=True)
    (out / "tables.md").write_text(text + "\n")
    write_json(out / "results.json", res)
    if results is not None:
        figures.draw_all(bundle, res, cfg, out, results / "figures", results / "results")
        rerun_path = results / "results" / RERUN
        rerun = json.loads(rerun_path.read_text()) if rerun_path.exists() else None
        (results / "RESULTS.md").write_text(results_md(bundle, res, diag, rerun))
        log(f"wrote {results / 'RESULTS.md'}")
        readme = results.parents[1] / "README.md"
        if readme.exists() and results.name == "vad_like":
            update_readme(readme, readme_paragraph(bundle, res))
    p = res["contrasts"].get(PRIMARY.name)
    todo = missing(cfg, out) if has_runs else missing_pairs(bundle)
    summary = (
        f"primary ({PRIMARY.name}): {_says(p)}; {p['verdict']}" if p else "primary: not measured"
    ) + f"; {len(jobs(cfg)) - len(todo)} of {len(jobs(cfg))} (run, seed) pairs done"
    return {"bundle": bundle, "results": res, "diagnosis": diag, "tables": text, "summary": summary}
