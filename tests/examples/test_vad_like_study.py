"""The closed-loop study of the VAD-like example: statistics, perception, controls, runs."""

from __future__ import annotations

import json
import math
import warnings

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


# ------------------------------------------------------------------------------ study runs


def test_jobs_run_the_primary_contrast_first() -> None:
    from examples.vad_like.study import FULL, jobs

    order = jobs(FULL)
    first = [(s.key, k) for s, k in order[:10]]
    assert first[:4] == [
        ("base@moderate", 0),
        ("all@moderate", 0),
        ("base@moderate", 1),
        ("all@moderate", 1),
    ]
    assert {k for _, k in first} == set(range(5))
    seeds = {}
    for s, k in order:
        seeds.setdefault(s.key, set()).add(k)
    for key in ("base@moderate", "all@moderate", "stps_mtps@moderate"):
        assert len(seeds[key]) >= 5
    for key in ("stps_mtps_unw@moderate", "topo_imit@moderate", "base_w@moderate"):
        assert len(seeds[key]) >= 5  # the controls
    assert all(len(v) >= 3 for v in seeds.values())
    assert dict(FULL.test_episodes)["merge"] >= 40 and dict(FULL.test_episodes)["overtake"] >= 40
    tiers = [s.tier for s, _ in order]
    assert tiers == sorted(tiers)


def test_a_resume_may_reschedule_and_add_runs_but_not_change_what_a_run_trains() -> None:
    import dataclasses

    from examples.vad_like.study import FULL, _compatible

    d = FULL.to_dict()
    same = FULL.to_dict()
    same["runs"] = list(reversed(same["runs"]))
    same["runs"][0] = {**same["runs"][0], "tier": 9, "seeds": 7}
    same["seeds"] = 2
    assert _compatible(d, same) is None
    # Adding a run, or leaving one out, keeps every finished result valid.
    fewer = FULL.to_dict()
    fewer["runs"] = fewer["runs"][:-1]
    assert _compatible(fewer, d) is None
    assert _compatible(d, fewer) is None
    # Redefining a run key (same name@noise, another variant) or the shared rule is refused.
    other = FULL.to_dict()
    other["runs"][0] = {**other["runs"][0], "variant": "all"}
    why = _compatible(d, other)
    assert why is not None and "base@moderate" in why
    why = _compatible(d, dataclasses.replace(FULL, epochs=3).to_dict())
    assert why is not None and "epochs" in why
    retrained = FULL.to_dict()
    retrained["runs"][0] = {**retrained["runs"][0], "train": {"label": "ego_future_clean"}}
    assert _compatible(d, retrained) is not None


def test_run_spec_refuses_unknown_training_overrides() -> None:
    from examples.vad_like.study import TRAIN_OVERRIDES, RunSpec

    assert RunSpec("x", "base", train={k: 1 for k in ("epochs", "oversample")}).train
    with pytest.raises(ValueError, match=r"unknown keys \['lr'\]"):
        RunSpec("x", "base", train={"lr": 1e-3})
    assert "label" in TRAIN_OVERRIDES


def test_the_competence_and_convergence_checks_are_in_the_full_study() -> None:
    from examples.vad_like.study import CHECKS, FULL, RUNS

    by_key = {r.key: r for r in (*RUNS, *CHECKS)}
    dart = by_key["base_dart@moderate"]
    assert dart.variant == "base" and dart.train == {"label": "ego_future_expert"}
    assert dart.seeds >= 5
    e32 = by_key["base_e32@moderate"]
    assert e32.variant == "base" and e32.train == {"epochs": 32} and e32.seeds >= 3
    assert by_key["all_e32@moderate"].train == {"epochs": 32}
    assert by_key["base_dart_e32@moderate"].train == {**dart.train, "epochs": 32}
    assert by_key["base_dagger@moderate"].train == {**dart.train, "dagger": "base_dart"}
    assert min(c.tier for c in CHECKS) > max(r.tier for r in RUNS)  # the last to run
    assert not {c.key for c in CHECKS} & {r.key for r in FULL.runs}  # outside its budget


def _fake_out(tmp_path, cfg) -> None:
    """An output folder with closed-loop rows of base and all (2 seeds each).

    Base succeeds on half of the merge and overtake episodes, all on every one.
    """
    from examples.vad_like.study import _eval_path, _run_dir

    eval_dir = tmp_path / "eval"
    eval_dir.mkdir(parents=True)
    eps = [("merge", 101000), ("merge", 101001), ("overtake", 101000), ("overtake", 101001)]

    def rows(succ, ts):
        return [
            {
                "scenario": sc,
                "seed": s,
                "train_seed": ts,
                "progress": 100.0,
                **{m: 0.0 for m in ("success", "driving_score", "route_completion")},
                "b2d_success": float(ok),
                "collision": 0.0,
                "off_road": 0.0,
                "lane_departure_time": 0.0,
                "mean_speed": 20.0,
            }
            for (sc, s), ok in zip(eps, succ, strict=True)
        ]

    (eval_dir / "expert.json").write_text(json.dumps({"eval_s": 1, "rows": rows([1] * 4, None)}))
    for spec in cfg.runs:
        for seed in range(2):
            succ = [1, 1, 1, 1] if spec.name == "all" else [1, 0, 1, 0]
            p = _eval_path(tmp_path, spec, seed)
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps({"eval_s": 2.0, "rows": rows(succ, seed)}))
            r = _run_dir(tmp_path, spec, seed)
            r.mkdir(parents=True, exist_ok=True)
            val = {"l2_avg_2s": 0.5, "l2_clean_avg_2s": 0.4, "lane_acc": 0.9}
            (r / "summary.json").write_text(
                json.dumps({"train_s": 3.0, "epochs_run": 2, "best_epoch": 1, "val": val})
            )


def test_report_from_runs_and_from_the_bundle(tmp_path) -> None:
    import dataclasses

    from examples.vad_like.study import QUICK, RunSpec, report, status

    cfg = dataclasses.replace(
        QUICK,
        runs=(RunSpec("base", "base", seeds=2), RunSpec("all", "all", seeds=2)),
        test_episodes=(("merge", 2), ("overtake", 2)),
        sweep_episodes=(),
    )
    out = tmp_path / "out"
    _fake_out(out, cfg)
    bundle_path = tmp_path / "study.json"
    md = tmp_path / "RESULTS.md"
    res = report(cfg, out, results_md=md, bundle_path=bundle_path)
    c = res["analysis"]["contrasts"]["all@moderate - base@moderate"]
    assert c["diff"] == pytest.approx(0.5)
    assert c["seed_wins"] == 2 and c["seed_losses"] == 0
    # every seed of base scores 0.5 on the same episodes: no spread from the seeds, the
    # episodes' spread (the base failures sit on the even episodes) remains
    assert c["boot"]["low"] < 0.5 < c["boot"]["high"] or c["boot"]["low"] == c["boot"]["high"]
    cell = res["analysis"]["cells"]["base@moderate"]["ability"]
    assert cell["per_seed"] == [0.5, 0.5]
    assert status(cfg, res["bundle"])["complete"]
    assert "Status: **complete**" in md.read_text()
    assert "| 1 | 4 | 12 | 8 |" in md.read_text()  # tier 1: 4 pairs, 4 x 3 s train, 4 x 2 s
    # --report-only without the runs: the committed bundle gives the same analysis
    again = report(cfg, tmp_path / "empty", bundle_path=bundle_path)
    assert again["tables"] == res["tables"]
    # a missing seed is reported as missing, never filled in
    (out / "eval" / "moderate" / "all_seed1.json").unlink()
    part = report(cfg, out, results_md=md, bundle_path=bundle_path)
    assert not status(cfg, part["bundle"])["complete"]
    assert "PARTIAL" in md.read_text() and "all@moderate/s1" in md.read_text()


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_a_tiny_study_with_branch_labels_and_a_check_runs_resumes_and_reports(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import dataclasses

    from examples.vad_like import study

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    dart = next(r for r in study.RUNS if r.name == "base_dart")
    check = dataclasses.replace(study.CHECKS[0], train={"epochs": 2})
    dagger = next(c for c in study.CHECKS if c.name == "base_dagger")
    monkeypatch.setattr(study, "CHECKS", (check, dagger))
    cfg = dataclasses.replace(
        study.QUICK,
        train_episodes=(("merge", 1),),
        val_episodes=1,
        test_episodes=(("merge", 1),),
        sweep_episodes=(),
        duration=3.0,
        epochs=1,
        max_steps=2,
        d_model=16,
        runs=(dart, check, dagger),
        seeds=1,
    )
    out = tmp_path / "out"
    study.run_study(cfg, out, workers=1)
    info = json.loads((study._run_dir(out, dart, 0) / "summary.json").read_text())
    assert info["epochs_run"] == 1 and info["val"]["samples"] > 0
    assert (
        json.loads((study._run_dir(out, check, 0) / "summary.json").read_text())["epochs_run"] == 2
    )  # the check's own epoch budget
    # The run trained on branch-labelled data: the cache holds a relabelled file.
    cached = [torch.load(p, weights_only=True) for p in (out / "data").glob("*.pt")]
    assert any("ego_future_expert" in d for d in cached)
    # DAgger: base_dart's seed-0 model drove the training episode; its states were added.
    assert len(list((out / "data").glob("dagger-base_dart-*.pt"))) == 1
    with_dagger = json.loads((study._run_dir(out, dagger, 0) / "summary.json").read_text())
    assert with_dagger["train_samples_per_epoch"] > info["train_samples_per_epoch"]
    timings = json.loads((out / "timings.json").read_text())
    assert timings["checks_wall_s"] > 0 and timings["runs_wall_s"] > 0
    # A resume finds everything done and trains nothing.
    mtime = (study._run_dir(out, dart, 0) / "checkpoint.pt").stat().st_mtime_ns
    study.run_study(cfg, out, workers=1)
    assert (study._run_dir(out, dart, 0) / "checkpoint.pt").stat().st_mtime_ns == mtime
    # Reported without --checks, the finished check is still in the bundle.
    plain = dataclasses.replace(cfg, runs=(dart,))
    res = study.report(plain, out)
    assert {"base_dart@moderate", "base_e32@moderate", "base_dagger@moderate"} <= set(
        res["bundle"]["runs"]
    )
    assert "competence: Base, clean labels" in res["tables"]
    assert study.status(plain, res["bundle"])["complete"]


def test_verdict_needs_both_intervals() -> None:
    from examples.vad_like.study import _verdict

    def c(welch, boot):
        return {
            "welch": {"low": welch[0], "high": welch[1]},
            "boot": {"low": boot[0], "high": boot[1]},
        }

    assert _verdict(c((0.1, 0.5), (0.2, 0.4))).startswith("positive")
    assert _verdict(c((-0.5, -0.1), (-0.4, -0.2))).startswith("negative")
    # one seed: the Welch interval is unbounded, the bootstrap alone claims nothing
    assert _verdict(c((-math.inf, math.inf), (0.2, 0.4))).startswith("inconclusive")
    assert _verdict(c((-0.1, 0.5), (-0.2, 0.4))).startswith("no detectable")
    assert _verdict(None) == "not measured"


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
    from examples.vad_like import sim
    from examples.vad_like.scenarios import scenario_by_name

    env = sim.make_env(scenario_by_name("merge"), 0)
    u = env.unwrapped
    ego = u.vehicle
    assert u.road.objects, "merge-v0 closes its ramp with an obstacle"
    obstacle = u.road.objects[0]
    assert obstacle in sim.perceivable(u.road, ego)
    # the obstacle is far at the start: not perceived, and the expert does not sense it
    far = np.linalg.norm(obstacle.position - ego.position)
    assert far > sim.EXPERT_RANGE
    obs = sim.observe(env, sim.Perception.exact())
    sizes = obs["agent_states"][obs["agent_mask"]][:, 3:5]
    assert not np.any(np.all(np.isclose(sizes, [obstacle.LENGTH, obstacle.WIDTH]), axis=1))
    # moved 30 m straight ahead of the ego: an agent at (30, 0), at rest, of its size
    obstacle.position = ego.position + 30.0 * np.array(
        [math.cos(ego.heading), math.sin(ego.heading)]
    )
    obs = sim.observe(env, sim.Perception.exact())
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
