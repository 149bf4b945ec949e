"""The closed-loop study of the VAD-like example: statistics, perception, controls, runs."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from examples.vad_like import stats

# ------------------------------------------------------------------------------ stats


def test_t_quantile_matches_tables() -> None:
    # Student-t 97.5 % points (any statistics table)
    for df, value in ((1, 12.7062), (2, 4.3027), (4, 2.7764), (9, 2.2622), (30, 2.0423)):
        assert stats.t_quantile(0.975, df) == pytest.approx(value, abs=1e-4)
    assert stats.t_quantile(0.025, 4) == pytest.approx(-2.7764, abs=1e-4)
    assert stats.t_cdf(0.0, 3) == 0.5
    assert stats.t_cdf(2.7764451, 4) == pytest.approx(0.975, abs=1e-6)


def test_t_interval_hand_computed() -> None:
    # mean 3, sd sqrt(2.5), n 5: half width 2.776445 * 1.581139 / 2.236068 = 1.963243
    iv = stats.t_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    assert iv.mean == pytest.approx(3.0)
    assert iv.low == pytest.approx(3.0 - 1.963243, abs=1e-5)
    assert iv.high == pytest.approx(3.0 + 1.963243, abs=1e-5)
    assert iv.n == 5
    one = stats.t_interval([0.4])
    assert one.mean == 0.4 and math.isinf(one.low) and math.isinf(one.high)


def test_welch_interval_hand_computed() -> None:
    # a = (1, 2, 3): var 1; b = (0, 0, 1): var 1/3; se^2 = 1/3 + 1/9 = 4/9
    # df = (4/9)^2 / ((1/3)^2 / 2 + (1/9)^2 / 2) = 3.2
    iv = stats.welch_interval([1.0, 2.0, 3.0], [0.0, 0.0, 1.0])
    half = stats.t_quantile(0.975, 3.2) * (2.0 / 3.0)
    assert iv.mean == pytest.approx(5.0 / 3.0)
    assert iv.low == pytest.approx(5.0 / 3.0 - half, abs=1e-9)
    assert iv.high == pytest.approx(5.0 / 3.0 + half, abs=1e-9)


def test_crossed_bootstrap_hand_computed() -> None:
    """The crossed bootstrap of y = [[1, 0], [0, 1]], enumerated by hand.

    The 16 equally likely (seed, episode) resamples give the mean 0 twice, 1 twice and 0.5
    twelve times (any resample with both seeds, or with both episodes, averages to 0.5). So
    the central 50 % interval is exactly [0.5, 0.5]; a nested bootstrap (episodes redrawn
    per seed) spreads further and would not give it.
    """
    y = [[1.0, 0.0], [0.0, 1.0]]
    iv = stats.crossed_bootstrap(y, n=20000, level=0.5, seed=1)
    assert iv.mean == 0.5
    assert (iv.low, iv.high) == (0.5, 0.5)
    wide = stats.crossed_bootstrap(y, n=20000, level=0.95, seed=1)
    assert (wide.low, wide.high) == (0.0, 1.0)  # P(0) = P(1) = 1/8 > 2.5 %
    assert wide.n == 2


def test_crossed_bootstrap_diff_shares_the_episodes() -> None:
    """The difference shares the episodes.

    a - b is 1 on every episode: one shared episode resample gives exactly 1; resampling the
    two sides' episodes independently would not.
    """
    a = [[1.0, 1.0, 0.0]]
    b = [[0.0, 0.0, -1.0]]
    iv = stats.crossed_bootstrap_diff(a, b, n=2000, seed=0)
    assert (iv.mean, iv.low, iv.high) == (1.0, 1.0, 1.0)
    # different seeds of a: the seed resampling still shows up
    a2 = [[1.0, 1.0, 0.0], [0.0, 0.0, -1.0]]
    iv2 = stats.crossed_bootstrap_diff(a2, b, n=4000, seed=0)
    assert iv2.mean == pytest.approx(0.5)
    assert iv2.low == pytest.approx(0.0) and iv2.high == pytest.approx(1.0)
    with pytest.raises(ValueError, match="share"):
        stats.crossed_bootstrap_diff([[1.0, 0.0]], [[1.0]])


def test_sign_test() -> None:
    assert stats.sign_test(3, 0) == pytest.approx(0.25)
    assert stats.sign_test(5, 0) == pytest.approx(0.0625)
    assert stats.sign_test(2, 2) == 1.0
    assert stats.sign_test(0, 0) == 1.0


def test_contrast_interval_hand_computed() -> None:
    # the interaction (1, -1, -1, 1) of four groups of two: variances 0.5, 2, 0, 0.5;
    # v_k = w^2 s^2 / n = 0.25, 1, 0, 0.25 -> se^2 = 1.5; df = 1.5^2 / (0.0625 + 1 + 0.0625)
    groups = [[0.0, 1.0], [1.0, 3.0], [2.0, 2.0], [4.0, 5.0]]
    iv = stats.contrast_interval(groups, [1.0, -1.0, -1.0, 1.0])
    est = 0.5 - 2.0 - 2.0 + 4.5
    half = stats.t_quantile(0.975, 1.5**2 / 1.125) * math.sqrt(1.5)
    assert iv.mean == pytest.approx(est)
    assert (iv.low, iv.high) == (pytest.approx(est - half), pytest.approx(est + half))
    # two groups: exactly Welch's interval
    w = stats.welch_interval([1.0, 2.0, 3.0], [0.0, 0.0, 1.0])
    c = stats.contrast_interval([[1.0, 2.0, 3.0], [0.0, 0.0, 1.0]], [1.0, -1.0])
    assert (c.mean, c.low, c.high) == pytest.approx((w.mean, w.low, w.high))
    with pytest.raises(ValueError, match="equally long"):
        stats.contrast_interval([[1.0]], [1.0, -1.0])
    assert math.isinf(stats.contrast_interval([[1.0], [2.0, 3.0]], [1.0, -1.0]).high)


def test_crossed_bootstrap_contrast_shares_the_episodes() -> None:
    # (a - b) - (c - d) is 1 on every episode and every seed: a shared episode resample
    # gives exactly 1; independent episode resamples per group would spread it
    a, b = [[2.0, 1.0, 0.0]], [[1.0, 0.0, -1.0]]
    c, d = [[0.0, 5.0, 3.0]], [[0.0, 5.0, 3.0]]
    iv = stats.crossed_bootstrap_contrast([a, b, c, d], [1.0, -1.0, -1.0, 1.0], n=2000)
    assert (iv.mean, iv.low, iv.high) == pytest.approx((1.0, 1.0, 1.0), abs=1e-12)
    with pytest.raises(ValueError, match="share the episodes"):
        stats.crossed_bootstrap_contrast([[[1.0, 0.0]], [[1.0]]], [1.0, -1.0])


# ------------------------------------------------------------------------------ the study


def test_the_design_is_the_declared_two_by_two() -> None:
    from examples.vad_like.study import CONTRASTS, FULL, PRIMARY, RUNS, jobs

    by = {r.name: r for r in RUNS}
    arms = ("base", "all", "base_ego", "all_ego")
    assert all(FULL.seeds_of(by[a]) >= 10 for a in arms)
    assert by["base"].variant == by["base_ego"].variant == "base"
    assert by["all"].variant == by["all_ego"].variant == "all"
    assert by["base"].model == by["all"].model == {}  # masked: the study's default
    assert FULL.mask_ego_dynamics
    assert by["base_ego"].model == by["all_ego"].model == {"mask_ego_dynamics": False}
    tests = dict(FULL.test_episodes)
    assert tests["merge"] >= 300 and tests["overtake"] >= 300 and tests["highway"] >= 100
    assert FULL.noise == "moderate"
    # one primary, the interaction on the M+O mean success, declared in config
    assert [c.name for c in CONTRASTS if c.role == "primary"] == [PRIMARY.name]
    assert dict(PRIMARY.terms) == {"all_ego": 1.0, "base_ego": -1.0, "all": -1.0, "base": 1.0}
    assert (PRIMARY.metric, PRIMARY.scenarios) == ("b2d_success", ("merge", "overtake"))
    assert all(run in by for c in CONTRASTS for run, _ in c.terms)
    assert len({c.name for c in CONTRASTS}) == len(CONTRASTS)
    order = jobs(FULL)
    assert [(s.name, k) for s, k in order[:4]] == [(a, 0) for a in arms]
    assert [s.tier for s, _ in order] == sorted(s.tier for s, _ in order)


def test_tiers_select_the_runs_and_name_bad_input() -> None:
    from examples.vad_like.study import FULL, jobs, with_tiers

    one = with_tiers(FULL, "1")
    assert {s.name for s, _ in jobs(one)} == {"base", "all", "base_ego", "all_ego"}
    assert len(jobs(one)) == 40
    both = with_tiers(FULL, "1, 3")
    assert {s.tier for s, _ in jobs(both)} == {1, 3}
    assert len(jobs(both)) == 40 + 6
    for bad in ("4", "", "one"):
        with pytest.raises(ValueError, match="--tiers"):
            with_tiers(FULL, bad)


def test_a_contrast_refuses_an_unknown_role_or_metric() -> None:
    from examples.vad_like.study import Contrast

    with pytest.raises(ValueError, match="role"):
        Contrast("x", "x", (("base", 1.0),), role="exploratory")
    with pytest.raises(ValueError, match="metric"):
        Contrast("x", "x", (("base", 1.0),), metric="fun")
    with pytest.raises(ValueError, match="no terms"):
        Contrast("x", "x", ())


def test_a_resume_may_reschedule_and_add_runs_but_not_change_what_a_run_trains() -> None:
    import dataclasses

    from examples.vad_like.study import FULL
    from examples.vad_like.study.runner import compatible

    d = FULL.to_dict()
    same = FULL.to_dict()
    same["runs"] = list(reversed(same["runs"]))
    same["runs"][0] = {**same["runs"][0], "tier": 9, "seeds": 7}
    same["seeds"], same["lockstep"], same["bootstrap"] = 2, 4, 100
    same["contrasts"] = same["contrasts"][:1]
    assert compatible(d, same) is None
    fewer = FULL.to_dict()
    fewer["runs"] = fewer["runs"][:-1]
    assert compatible(fewer, d) is None and compatible(d, fewer) is None
    other = FULL.to_dict()
    other["runs"][0] = {**other["runs"][0], "variant": "all"}
    why = compatible(d, other)
    assert why is not None and "base" in why
    why = compatible(d, dataclasses.replace(FULL, epochs=3).to_dict())
    assert why is not None and "epochs" in why
    why = compatible(d, dataclasses.replace(FULL, test_episodes=(("merge", 3),)).to_dict())
    assert why is not None and "test_episodes" in why


ARMS = {"base": 8, "all": 8, "base_ego": 2, "all_ego": 8}
"""Episodes (of 16) each fake arm succeeds on: copycat losses 6/16 (Base) and 0 (All), so
the interaction is +6/16 = 0.375."""


def _fake_out(out, cfg) -> None:
    """A study folder: the expert and per-seed closed-loop rows of every run of ``cfg``.

    Seed k of an arm succeeds on the first ARMS[arm] + (k - 1) episodes (seeds 0, 1, 2:
    one fewer, as many, one more; the mean is ARMS[arm]) and collides on the rest.
    """
    from examples.vad_like.study.runner import ROW_KEYS, eval_path, run_dir, write_json

    eps = [(sc, 101000 + i) for sc in ("merge", "overtake") for i in range(8)]

    def rows(k: int, ts):
        out_rows = []
        for i, (sc, s) in enumerate(eps):
            ok = i < k
            row = dict.fromkeys(ROW_KEYS, 0.0)
            row.update(
                scenario=sc,
                seed=s,
                train_seed=ts,
                progress=100.0,
                b2d_success=ok,
                success=ok,
                collision=not ok,
                off_road=False,
                route_completion=100.0 if ok else 50.0,
                crash_with=None if ok else "vehicle",
                slots=[5, 1, 0, 0],
            )
            out_rows.append(row)
        return out_rows

    write_json(out / "eval" / "expert.json", {"eval_s": 1.0, "rows": rows(len(eps), None)})
    for spec in cfg.runs:
        for seed in range(cfg.seeds_of(spec)):
            k = ARMS[spec.name] + seed - 1
            write_json(eval_path(out, spec, seed), {"eval_s": 2.0, "rows": rows(k, seed)})
            val = {"l2_avg_2s": 0.5, "l2_clean_avg_2s": 0.4, "lane_acc": 0.9}
            summary = {
                "train_s": 3.0,
                "epochs_run": 2,
                "best_epoch": 1,
                "val": val,
                "class_counts": [8, 1, 1],
            }
            write_json(run_dir(out, spec, seed) / "summary.json", summary)
    write_json(out / "timings.json", {"runs_wall_s": 10.0})


def _fake_cfg():
    import dataclasses

    from examples.vad_like.study import QUICK, RunSpec

    return dataclasses.replace(
        QUICK,
        runs=tuple(RunSpec(a, "base" if a.startswith("base") else "all", seeds=3) for a in ARMS),
        test_episodes=(("merge", 8), ("overtake", 8)),
        seeds=None,
    )


def test_report_from_runs_and_from_the_committed_bundle(tmp_path) -> None:
    from examples.vad_like.study.report import report

    cfg = _fake_cfg()
    out = tmp_path / "out"
    _fake_out(out, cfg)
    results = tmp_path / "results_dir"
    res = report(cfg, out, results=results)
    c = res["results"]["contrasts"]["interaction"]
    assert c["value"] == pytest.approx(0.375)
    assert c["seeds"] == [3, 3, 3, 3] and c["episodes"] == 16
    # seed means 7/16, 8/16, 9/16 in each arm: var (1/16)^2, v = var / 3 per arm
    se = math.sqrt(4 * (1 / 16) ** 2 / 3)
    assert c["welch"]["high"] - c["welch"]["low"] == pytest.approx(
        2 * stats.t_quantile(0.975, 8.0) * se
    )
    assert c["verdict"].startswith("positive")
    col = res["results"]["contrasts"]["interaction_collision"]
    assert col["value"] == pytest.approx(-0.375)
    base = res["results"]["outcomes"]["base"]["ability"]
    assert base["b2d_success"]["per_seed"] == [7 / 16, 8 / 16, 9 / 16]
    assert base["route_completion"]["mean"] == pytest.approx(75.0)
    md = (results / "RESULTS.md").read_text()
    assert "Status: **complete**" in md
    assert "+37.5 points" in md and "**Yes, in part or in full" in md
    assert (results / "results" / "study.json").exists()
    for fig in ("contrasts.png", "per_seed.png"):
        assert (results / "figures" / fig).stat().st_size > 1000
    # --report-only without the runs: the committed bundle gives the same tables and text
    again = report(cfg, tmp_path / "empty", results=results)
    assert again["tables"] == res["tables"]
    assert (results / "RESULTS.md").read_text() == md
    # a missing seed is reported as missing, never filled in
    (out / "eval" / "all_ego_seed2.json").unlink()
    part = report(cfg, out, results=results)
    assert "Status: **incomplete**" in (results / "RESULTS.md").read_text()
    assert part["results"]["contrasts"]["interaction"]["seeds"] == [2, 3, 3, 3]
    assert "all_ego/s2" not in md and "finished" in (results / "RESULTS.md").read_text()


def test_the_discussion_claims_no_more_than_its_verdicts(tmp_path) -> None:
    from examples.vad_like.study.analysis import analyse
    from examples.vad_like.study.report import discussion

    cfg = _fake_cfg()
    out = tmp_path / "out"
    _fake_out(out, cfg)
    from examples.vad_like.study.analysis import collect

    bundle = collect(cfg, out)
    res = analyse(bundle)
    # the same contrast with a wide interval: the text must not say yes
    c = res["contrasts"]["interaction"]
    c["welch"] = {"mean": c["value"], "low": -0.1, "high": 0.6, "n": 3}
    from examples.vad_like.study.analysis import verdict

    c["verdict"] = verdict(c)
    text = discussion(bundle, res, None)
    assert "**Not detectably" in text and "**Yes" not in text
    c["welch"] = {"mean": -0.3, "low": -0.5, "high": -0.1, "n": 3}
    c["boot"] = {"mean": -0.3, "low": -0.6, "high": -0.05, "n": 3}
    c["value"] = -0.3
    c["verdict"] = verdict(c)
    assert "**No: PGS_All loses more" in discussion(bundle, res, None)


def test_the_control_sentences_follow_their_verdicts() -> None:
    """The collision question's controls are worded by their verdicts, never beyond them."""
    from examples.vad_like.study.analysis import verdict
    from examples.vad_like.study.report import _control_lines

    def contrast(low: float, high: float, blow: float, bhigh: float) -> dict:
        c = {
            "metric": "collision",
            "value": (low + high) / 2,
            "welch": {"low": low, "high": high},
            "boot": {"low": blow, "high": bhigh},
            "seeds": [10, 3],
        }
        c["verdict"] = verdict(c)
        return c

    assert _control_lines({"contrasts": {}}) == []
    res = {"contrasts": {"class_weights_all_collision": contrast(0.05, 0.27, 0.08, 0.23)}}
    text = "\n".join(_control_lines(res))
    assert "the weights add collisions, +16.0 points" in text and "10 / 3 seeds" in text
    res["contrasts"]["class_weights_all_collision"] = contrast(-0.27, -0.05, -0.2, -0.1)
    assert "the weights remove collisions" in "\n".join(_control_lines(res))
    res["contrasts"]["class_weights_all_collision"] = contrast(-0.05, 0.27, 0.08, 0.23)
    text = "\n".join(_control_lines(res))
    assert "inconclusive" in text and "add" not in text
    res["contrasts"]["class_weights_all_collision"] = contrast(-0.05, 0.27, -0.01, 0.23)
    text = "\n".join(_control_lines(res))
    assert "no detectable change" in text and "add" not in text


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_a_tiny_study_runs_resumes_and_reports(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    import dataclasses

    from examples.vad_like import study
    from examples.vad_like.study import runner
    from examples.vad_like.study.report import report

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    cfg = dataclasses.replace(
        study.QUICK,
        train_episodes=(("merge", 1),),
        val_episodes=1,
        test_episodes=(("merge", 2), ("overtake", 1)),
        duration=3.0,
        epochs=1,
        max_steps=2,
        d_model=16,
        runs=(study.RunSpec("base", "base", seeds=1), study.RunSpec("all", "all", seeds=1)),
        seeds=1,
        lockstep=2,
    )
    out = tmp_path / "out"
    study.run_study(cfg, out, workers=1)
    rows = json.loads(runner.eval_path(out, cfg.runs[1], 0).read_text())["rows"]
    assert [(r["scenario"], r["seed"]) for r in rows] == runner.episodes_of(cfg)
    assert all(len(r["slots"]) == 4 for r in rows)  # All's topology head chose slots
    timings = json.loads((out / "timings.json").read_text())
    for key in (
        "data_s",
        "references_s",
        "runs_wall_s",
        "train_process_s",
        "closed_loop_process_s",
    ):
        assert timings[key] > 0, key
    mtime = (runner.run_dir(out, cfg.runs[0], 0) / "checkpoint.pt").stat().st_mtime_ns
    study.run_study(cfg, out, workers=1)  # a resume: nothing to do
    assert (runner.run_dir(out, cfg.runs[0], 0) / "checkpoint.pt").stat().st_mtime_ns == mtime
    res = report(cfg, out, results=tmp_path / "res")
    assert res["diagnosis"] is not None and "all" in res["diagnosis"]["confusion"]
    assert set(res["bundle"]["runs"]) >= {"base", "all", "expert"}


def test_verdict_needs_both_intervals() -> None:
    from examples.vad_like.study.analysis import verdict

    def c(welch, boot):
        return {
            "welch": {"low": welch[0], "high": welch[1]},
            "boot": {"low": boot[0], "high": boot[1]},
        }

    assert verdict(c((0.1, 0.5), (0.2, 0.4))).startswith("positive")
    assert verdict(c((-0.5, -0.1), (-0.4, -0.2))).startswith("negative")
    assert verdict(c((-math.inf, math.inf), (0.2, 0.4))).startswith("inconclusive")
    assert verdict(c((-0.1, 0.5), (-0.2, 0.4))).startswith("no detectable")
    assert verdict(None) == "not measured"


# ------------------------------------------------------------------------------ controls


def test_control_variants_settings() -> None:
    from examples.vad_like.train import VARIANTS

    unw, topo, bw, ref = (
        VARIANTS["stps_mtps_unw"],
        VARIANTS["topo_imit"],
        VARIANTS["base_w"],
        VARIANTS["stps_mtps"],
    )
    assert (unw.head, unw.w_mtps, unw.w_stps, unw.w_ntps) == (ref.head, 1.0, 0.3, 0.0)
    assert ref.class_weights and not unw.class_weights
    assert (topo.head, topo.w_mtps, topo.w_stps, topo.w_ntps, topo.slot_rule) == (
        "topology",
        0.0,
        0.0,
        0.0,
        "wta",
    )
    assert (bw.head, bw.w_imitation, bw.sample_weights) == ("single", 1.0, True)
    assert not VARIANTS["base"].sample_weights


def test_wta_slot_and_weighted_imitation_hand_computed() -> None:
    from examples.vad_like.train import weighted_imitation, wta_slot

    gt = torch.zeros(2, 2, 2)
    modes = torch.stack(
        [torch.full((2, 2), 3.0), torch.full((2, 2), 1.0), torch.full((2, 2), 0.5)]
    )[None].repeat(2, 1, 1, 1)
    valid = torch.tensor([[True, True, False], [False, False, False]])
    slot = wta_slot(modes, valid, gt, torch.ones(2, 2, dtype=torch.bool))
    assert slot.tolist() == [1, 0]  # nearest valid slot; CURRENT when none is valid
    # per-sample L1 per step: sample 0 -> 2, sample 1 -> 4; weights 3 (LEFT) and 1 (ignored)
    plan = torch.stack([torch.ones(2, 2), torch.full((2, 2), 2.0)])
    w = weighted_imitation(
        plan,
        gt,
        torch.ones(2, 2, dtype=torch.bool),
        torch.tensor([1, -100]),
        torch.tensor([1.0, 3.0, 5.0]),
    )
    assert float(w) == pytest.approx((3 * 2 * 2 + 1 * 4 * 2) / (3 * 2 + 1 * 2))


def test_control_losses_differ_where_they_should() -> None:
    from examples.vad_like.model import PlannerConfig, VADLikePlanner, model_inputs, synthetic_batch
    from examples.vad_like.train import VARIANTS, TrainConfig, build_loss, compute_losses

    torch.manual_seed(0)
    batch = synthetic_batch(16, seed=3)
    weights = torch.tensor([1.0, 4.0, 9.0])
    topo = VADLikePlanner(PlannerConfig(head="topology", d_model=32))
    out = topo(**model_inputs(batch))
    parts = {}
    for name in ("stps_mtps", "stps_mtps_unw"):
        v = VARIANTS[name]
        loss_fn = build_loss(v, TrainConfig(), weights if v.class_weights else None)
        parts[name] = compute_losses(out, batch, loss_fn, variant=v, sample_weights=weights)[1]
    assert float(parts["stps_mtps"]["mtps"]) != pytest.approx(float(parts["stps_mtps_unw"]["mtps"]))
    v = VARIANTS["topo_imit"]
    p = compute_losses(out, batch, build_loss(v, TrainConfig(), None), variant=v)[1]
    assert float(p["mtps"]) == 0.0 and float(p["slot_ce"]) > 0.0
    single = VADLikePlanner(PlannerConfig(head="single", d_model=32))
    out1 = single(**model_inputs(batch))
    base = compute_losses(out1, batch, build_loss(VARIANTS["base"], TrainConfig(), None))[1]
    bw = compute_losses(
        out1,
        batch,
        build_loss(VARIANTS["base_w"], TrainConfig(), None),
        variant=VARIANTS["base_w"],
        sample_weights=weights,
    )[1]
    assert float(bw["imitation"]) != pytest.approx(float(base["imitation"]))
    assert float(bw["total"] - bw["imitation"]) == pytest.approx(
        float(base["total"] - base["imitation"]), rel=1e-5
    )


def test_trim_padding_keeps_the_outputs() -> None:
    from examples.vad_like.model import PlannerConfig, VADLikePlanner, model_inputs, synthetic_batch
    from examples.vad_like.train import trim_padding

    batch = synthetic_batch(6, seed=1)
    # pack masks as prefixes (nearest first) and leave the last slots padding everywhere
    a = batch["agent_mask"].shape[1]
    batch["agent_mask"] = torch.arange(a)[None] < torch.tensor([[2], [3], [1], [0], [3], [2]])
    batch["agent_states"][~batch["agent_mask"]] = 0.0
    trimmed = trim_padding(batch)
    assert trimmed["agent_mask"].shape[1] == 3
    torch.manual_seed(0)
    model = VADLikePlanner(PlannerConfig(head="topology", d_model=32)).eval()
    with torch.no_grad():
        full = model(**model_inputs(batch))
        cut = model(**model_inputs(trimmed))
    torch.testing.assert_close(full.ego_traj, cut.ego_traj, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(full.agent_traj[:, :3], cut.agent_traj, atol=1e-5, rtol=1e-5)


def test_mask_ego_dynamics_removes_the_shortcut() -> None:
    from examples.vad_like.model import PlannerConfig, VADLikePlanner, model_inputs, synthetic_batch

    batch = synthetic_batch(4, seed=2)
    other = {k: v.clone() for k, v in batch.items()}
    other["ego_state"][:, 1:3] += torch.tensor([0.3, 1.5])  # yaw rate, acceleration
    for masked in (True, False):
        torch.manual_seed(0)
        model = VADLikePlanner(PlannerConfig(d_model=32, mask_ego_dynamics=masked)).eval()
        with torch.no_grad():
            a = model(**model_inputs(batch)).ego_traj
            b = model(**model_inputs(other)).ego_traj
        assert torch.allclose(a, b) == masked


def test_early_stopping_stops_on_a_flat_validation_loss(tmp_path) -> None:
    from examples.vad_like.model import synthetic_batch
    from examples.vad_like.train import TrainConfig, train

    data = synthetic_batch(32, seed=0)
    val = synthetic_batch(16, seed=1)
    cfg = TrainConfig(
        variant="base",
        epochs=6,
        patience=2,
        lr=0.0,  # nothing changes: the best epoch is the first
        batch_size=16,
        out=str(tmp_path),
        progress=False,
        model={"d_model": 16},
    )
    summary = train(cfg, data, val)
    assert summary["best_epoch"] == 1
    assert len(summary["history"]) == 3  # epoch 1 + patience epochs without improvement
    cfg2 = TrainConfig(**{**cfg.__dict__, "patience": None})
    assert len(train(cfg2, data, val)["history"]) == 6


def test_the_label_option_trains_on_the_named_expert_future(tmp_path) -> None:
    from examples.vad_like.model import synthetic_batch
    from examples.vad_like.train import TrainConfig, train

    data = synthetic_batch(32, seed=0)
    val = synthetic_batch(16, seed=1)
    # Labels that differ a lot: the noisy future is shifted 2 m to the left.
    for d in (data, val):
        d["ego_future"] = d["ego_future_clean"] + torch.tensor([0.0, 2.0])
    cfg = TrainConfig(
        variant="stps_mtps",  # the lane labels, STPS and MTPS read the label too
        epochs=2,
        batch_size=16,
        balance=0.5,
        out=str(tmp_path),
        progress=False,
        model={"d_model": 16},
    )
    clean = train(TrainConfig(**{**cfg.__dict__, "label": "ego_future_clean"}), data, val)
    # The same run on data whose ego_future *is* the clean future: identical in every step.
    swapped = {d: {**x, "ego_future": x["ego_future_clean"]} for d, x in (("t", data), ("v", val))}
    ref = train(TrainConfig(**{**cfg.__dict__, "run_name": "ref"}), swapped["t"], swapped["v"])
    noisy = train(TrainConfig(**{**cfg.__dict__, "run_name": "noisy"}), data, val)
    for key in ("val_loss", "train"):
        assert [h[key] for h in clean["history"]] == [h[key] for h in ref["history"]]
    assert clean["history"][0]["val_loss"] != noisy["history"][0]["val_loss"]
    assert clean["class_counts"] == ref["class_counts"]
    assert torch.equal(data["ego_future"], data["ego_future_clean"] + torch.tensor([0.0, 2.0]))


def test_with_label_names_the_argument_on_bad_input() -> None:
    from examples.vad_like.model import synthetic_batch
    from examples.vad_like.train import with_label

    data = synthetic_batch(4, seed=0)
    assert with_label(data, "ego_future") is data
    out = with_label(data, "ego_future_clean")
    assert out["ego_future"] is data["ego_future_clean"] and out is not data
    with pytest.raises(ValueError, match="`label` must be one of"):
        with_label(data, "future")
    missing = {k: v for k, v in data.items() if k != "ego_future_clean"}
    with pytest.raises(ValueError, match="has no such key"):
        with_label(missing, "ego_future_clean")
    bad = {**data, "ego_future_clean": data["ego_future_clean"][:, :3]}
    with pytest.raises(ValueError, match=r"shape \(4, 3, 2\)"):
        with_label(bad, "ego_future_clean")


def test_oversampled_indices() -> None:
    from examples.vad_like.train import oversampled_indices

    data = {"centerlines": torch.zeros(4, 1), "decision": torch.tensor([0, 1, 0, 1]).bool()}
    assert oversampled_indices(data, 3) == [0, 1, 2, 3, 1, 3, 1, 3]
    assert oversampled_indices(data, 1) == [0, 1, 2, 3]


# ------------------------------------------------------------------------------ perception


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_balanced_indices_share_the_epoch_between_the_classes() -> None:
    from examples.vad_like.train import balanced_indices

    # 90 CURRENT (10 of them unlabelled), 8 LEFT, 2 RIGHT
    labels = torch.tensor([0] * 80 + [-100] * 10 + [1] * 8 + [2] * 2)
    base = list(range(100))
    gen = torch.Generator().manual_seed(0)
    draws = torch.tensor([balanced_indices(base, labels, 1.0, gen) for _ in range(200)])
    assert draws.shape == (200, 100)
    share = torch.bincount(labels.clamp(min=0)[draws].flatten(), minlength=3) / draws.numel()
    assert torch.allclose(share, torch.full((3,), 1 / 3), atol=0.02)
    share = torch.bincount(
        labels.clamp(min=0)[torch.tensor(balanced_indices(base, labels, 0.5, gen) * 50)],
        minlength=3,
    )
    assert share[2] > 0  # the rare class is drawn
    # balance 0: the uniform part alone, each sample alike
    draws0 = torch.tensor([balanced_indices(base, labels, 0.0, gen) for _ in range(100)])
    share0 = torch.bincount(labels.clamp(min=0)[draws0].flatten(), minlength=3) / draws0.numel()
    assert torch.allclose(share0, torch.tensor([0.9, 0.08, 0.02]), atol=0.01)
    a = balanced_indices(base, labels, 0.75, torch.Generator().manual_seed(3))
    b = balanced_indices(base, labels, 0.75, torch.Generator().manual_seed(3))
    assert a == b  # seeded
    with pytest.raises(ValueError, match="balance"):
        balanced_indices(base, labels, 1.5, gen)


def test_training_with_the_balanced_sampler(tmp_path) -> None:
    from examples.vad_like.model import synthetic_batch
    from examples.vad_like.train import TrainConfig, sample_lane_labels, train

    data = synthetic_batch(32, seed=0)
    labels = sample_lane_labels(data, batch_size=7)
    assert labels.shape == (32,)
    cfg = TrainConfig(
        variant="base",
        epochs=2,
        balance=0.75,
        min_delta=0.01,
        patience=5,
        batch_size=16,
        out=str(tmp_path),
        progress=False,
        model={"d_model": 16},
    )
    summary = train(cfg, data, synthetic_batch(8, seed=1))
    assert len(summary["history"]) == 2


def test_static_objects_are_perceived_and_sensed_in_range() -> None:
    pytest.importorskip("highway_env")
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    from examples.vad_like.worlds.highway import perception, sim
    from examples.vad_like.worlds.highway.scenarios import scenario_by_name

    env = sim.make_env(scenario_by_name("merge"), 0)
    u = env.unwrapped
    ego = u.vehicle
    assert u.road.objects, "merge-v0 closes its ramp with an obstacle"
    obstacle = u.road.objects[0]
    assert obstacle in perception.perceivable(u.road, ego)
    # the obstacle is far at the start: not perceived, and the expert does not sense it
    far = np.linalg.norm(obstacle.position - ego.position)
    assert far > sim.EXPERT_RANGE
    obs = perception.observe(env, perception.Perception.exact())
    sizes = obs["agent_states"][obs["agent_mask"]][:, 3:5]
    assert not np.any(np.all(np.isclose(sizes, [obstacle.LENGTH, obstacle.WIDTH]), axis=1))
    # moved 30 m straight ahead of the ego: an agent at (30, 0), at rest, of its size
    obstacle.position = ego.position + 30.0 * np.array(
        [math.cos(ego.heading), math.sin(ego.heading)]
    )
    obs = perception.observe(env, perception.Perception.exact())
    states = obs["agent_states"][obs["agent_mask"]]
    hit = np.flatnonzero(np.linalg.norm(states[:, :2] - [30.0, 0.0], axis=1) < 1e-3)
    assert len(hit) == 1
    st = states[hit[0]]
    np.testing.assert_allclose(st[3:5], [obstacle.LENGTH, obstacle.WIDTH])
    np.testing.assert_allclose(st[5:7], [0.0, 0.0], atol=1e-6)
    # the expert's sensing drops what is beyond its range
    front, _ = u.road.neighbour_vehicles(ego, ego.lane_index)
    assert front is not None  # at most the obstacle 30 m ahead
    gap = float(np.linalg.norm(front.position - ego.position))
    assert sim._SensingRoad(u.road, gap + 1.0).neighbour_vehicles(ego, ego.lane_index)[0] is front
    assert sim._SensingRoad(u.road, gap - 1.0).neighbour_vehicles(ego, ego.lane_index)[0] is None
    env.close()


def test_the_committed_report_and_readme_paragraph_re_derive_from_the_committed_bundle() -> None:
    """RESULTS.md and the README's study paragraph are what the committed results give.

    The text is regenerated from ``results/study.json`` and ``results/diagnosis.json``
    (what ``--report-only`` reads without the runs) and compared byte for byte, so a
    hand edit of either, or a bundle committed without its report, fails.
    """
    from examples.vad_like.study.analysis import analyse
    from examples.vad_like.study.report import (
        README_END,
        README_START,
        RERUN,
        readme_paragraph,
        results_md,
    )

    root = Path(__file__).resolve().parents[2]
    here = root / "examples" / "vad_like"
    bundle_path = here / "results" / "study.json"
    if not bundle_path.exists():
        pytest.skip("no study results committed yet")
    bundle = json.loads(bundle_path.read_text())
    res = analyse(bundle)
    diag_path = here / "results" / "diagnosis.json"
    diag = json.loads(diag_path.read_text()) if diag_path.exists() else None
    rerun_path = here / "results" / RERUN
    rerun = json.loads(rerun_path.read_text()) if rerun_path.exists() else None
    assert (here / "RESULTS.md").read_text() == results_md(bundle, res, diag, rerun)
    readme = (root / "README.md").read_text()
    inside = readme.split(README_START, 1)[1].split(README_END, 1)[0]
    assert inside == f"\n{readme_paragraph(bundle, res)}\n"


def test_the_readme_class_weight_note_quotes_only_numbers_of_results_md() -> None:
    """Every number of the README's class-weight note is found in RESULTS.md."""
    import re

    root = Path(__file__).resolve().parents[2]
    results = root / "examples" / "vad_like" / "RESULTS.md"
    if not results.exists():
        pytest.skip("no study results committed yet")
    readme = (root / "README.md").read_text()
    head = "**Class weights and a class-balanced sampler: choose one.**"
    assert head in readme
    note = readme.split(head, 1)[1].split("\n\n", 1)[0]
    text = results.read_text()
    numbers = re.findall(r"[+-]?\d+\.\d+", note)
    assert len(numbers) >= 6
    for number in numbers:
        assert number in text, number


@pytest.mark.parametrize("world", ["highway", "carla"])
def test_restore_writes_back_what_collect_reads(tmp_path, world: str) -> None:
    """``--restore``: a committed bundle written back as a study directory collects to itself.

    So a study whose directory is lost resumes from its committed bundle with every
    finished (run, seed) skipped and nothing of it changed; in both worlds.
    """
    from examples.vad_like.study.analysis import collect
    from examples.vad_like.study.config import CARLA_FULL, FULL
    from examples.vad_like.study.runner import jobs, missing, restore

    cfg = FULL if world == "highway" else CARLA_FULL
    root = Path(__file__).resolve().parents[2] / "examples" / "vad_like"
    bundle_path = (root if world == "highway" else root / "carla_study") / "results" / "study.json"
    if not bundle_path.exists():
        pytest.skip("no study results committed yet")
    bundle = json.loads(bundle_path.read_text())
    diag_path = bundle_path.with_name("diagnosis.json")
    diag = json.loads(diag_path.read_text()) if diag_path.exists() else None
    done = restore(bundle, tmp_path, diag)
    if diag is not None:
        kept = json.loads((tmp_path / "diagnosis_restored.json").read_text())
        assert kept["confusion"] == diag["confusion"]
        for name, seeds in kept["seeds"].items():
            assert seeds == sorted(int(k) for k in bundle["runs"][name])
    again = collect(cfg, tmp_path)

    # Bundles written before the pooled group was configurable have no ``ability``.
    def shared(c: dict) -> dict:
        return {k: v for k, v in c.items() if k != "ability"}

    assert shared(again["config"]) == shared(bundle["config"])
    assert again["timings"] == bundle["timings"]
    assert again["machines"] == bundle.get("machines", [])
    assert again["episodes"] == bundle["episodes"]
    assert again["runs"] == bundle["runs"]
    n_runs = sum(
        len(v) for k, v in bundle["runs"].items() if k not in ("expert", "lane_keep_pure_pursuit")
    )
    assert len(done) == n_runs
    assert len(missing(cfg, tmp_path)) == len(jobs(cfg)) - n_runs
    with pytest.raises(SystemExit, match="holds results"):
        restore(bundle, tmp_path)


def test_a_restored_diagnosis_pools_with_the_new_models() -> None:
    """Confusions add, NTPS entries concatenate, seeds unite; recomputed parts stay new."""
    from examples.vad_like.study.diagnosis import _add_restored

    prev = {
        "confusion": {"all": [[3, 1], [0, 2]], "old_only": [[1, 1], [1, 1]]},
        "ntps": {"all": [{"seed": 0}]},
        "class_counts": {"all": [5, 1], "old_only": [2, 2]},
        "seeds": {"all": [0, 1], "old_only": [0]},
        "stps": {"stale": True},
    }
    res = {
        "confusion": {"all": [[1, 0], [1, 1]]},
        "ntps": {"all": [{"seed": 2}]},
        "class_counts": {"all": [5, 1]},
        "seeds": {"all": [2]},
        "stps": {"fresh": True},
    }
    _add_restored(res, prev)
    assert res["confusion"] == {"all": [[4, 1], [1, 3]], "old_only": [[1, 1], [1, 1]]}
    assert res["ntps"] == {"all": [{"seed": 0}, {"seed": 2}]}
    assert res["class_counts"] == {"all": [5, 1], "old_only": [2, 2]}
    assert res["seeds"] == {"all": [0, 1, 2], "old_only": [0]}
    assert res["stps"] == {"fresh": True}


def test_the_replication_section_reads_both_bundles() -> None:
    """The re-run's section is a function of the two bundles.

    Its wall time against the budget, the rows it shares with the committed bundle, its
    primary contrast beside the committed one.
    """
    from examples.vad_like.study.analysis import analyse
    from examples.vad_like.study.report import replication

    path = Path(__file__).resolve().parents[2] / "examples/vad_like/results/study.json"
    if not path.exists():
        pytest.skip("no study results committed yet")
    bundle = json.loads(path.read_text())
    res = analyse(bundle)
    arms = ("base", "all", "base_ego", "all_ego")
    runs = bundle["config"]["runs"]
    rerun = {
        **bundle,
        "config": {**bundle["config"], "runs": [r for r in runs if r["tier"] == 1]},
        "episodes": {k: v for k, v in bundle["episodes"].items() if k in (*arms, "expert")},
        "runs": {k: v for k, v in bundle["runs"].items() if k in (*arms, "expert")},
        "machines": [{"cpu": "CPU X", "isa": "avx2", "logical_cpus": 2, "torch": "2.13.0"}],
        "timings": {"data_s": 50.0, "references_s": 200.0, "runs_wall_s": 7000.0,
                    "study_wall_s": 7300.0},
    }  # fmt: skip
    text = replication(rerun, bundle, res)
    assert "40 of 40 models" in text and "CPU X, 2 logical CPUs" in text
    assert "Study wall 7300 s = 2.03 h" in text and "within the 3 h budget" in text
    n = len(bundle["episodes"]["expert"])
    assert f"{n} of {n} episode rows bit-identical" in text
    assert "and the same models: all 28000 of their episode rows" in text
    assert "the same verdict" in text
    from examples.vad_like.study.config import PRIMARY

    p = res["contrasts"][PRIMARY.name]
    assert text.count(f"{p['value'] * 100:+.1f} points") == 2  # re-run and committed
    slow = replication(
        {**rerun, "timings": {**rerun["timings"], "study_wall_s": 11000.0}}, bundle, res
    )
    assert "over the 3 h budget" in slow
    # another expert row and another base model: fewer identical rows, other numbers
    other = json.loads(json.dumps(rerun))
    other["episodes"]["expert"][0][3] += 1.0
    other["episodes"]["base"] = [
        [*r[:3], r[3] + 1.0, False, *r[5:]] for r in other["episodes"]["base"]
    ]
    text = replication(other, bundle, res)
    assert f"{n - 1} of {n} episode rows bit-identical" in text
    base_rows = len(bundle["episodes"]["base"])
    assert f"but not the same models: {28000 - base_rows} of their 28000" in text
    assert text.count(f"{p['value'] * 100:+.1f} points") == 1
