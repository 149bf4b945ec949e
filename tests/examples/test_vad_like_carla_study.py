"""The CARLA-town study: its declared design, its report from runs and from the bundle."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from examples.vad_like.study.config import (
    CARLA_ABILITY,
    CARLA_CONTRASTS,
    CARLA_FULL,
    CARLA_PRIMARY,
    CARLA_QUICK,
    RunSpec,
)

ROOT = Path(__file__).resolve().parents[2]
HERE = ROOT / "examples" / "vad_like"

WINS = {"base": 4, "all": 7, "unw": 5}
"""Episodes (of 8 per scenario) each fake arm's seed 1 succeeds on; seed k: WINS + k - 1."""


def test_the_carla_design_is_declared_before_it_runs() -> None:
    from examples.vad_like.study import jobs

    assert CARLA_FULL.world == "carla"
    assert CARLA_FULL.ability == CARLA_ABILITY
    by = {r.name: r for r in CARLA_FULL.runs}
    assert {r: by[r].variant for r in by} == {
        "base": "base",
        "all": "all",
        "unw": "stps_mtps_unw",
    }
    assert all(CARLA_FULL.seeds_of(r) >= 5 for r in CARLA_FULL.runs)
    assert all(r.model == {} for r in CARLA_FULL.runs) and CARLA_FULL.mask_ego_dynamics
    # one shared test set with every ability, the same size for each
    assert [s for s, _ in CARLA_FULL.test_episodes] == list(CARLA_ABILITY)
    assert len({n for _, n in CARLA_FULL.test_episodes}) == 1
    assert [s for s, _ in CARLA_FULL.train_episodes] == list(CARLA_ABILITY)
    # one primary (All - Base on the five abilities' mean success), nothing post-hoc
    assert [c.name for c in CARLA_CONTRASTS if c.role == "primary"] == [CARLA_PRIMARY.name]
    assert CARLA_FULL.primary is CARLA_PRIMARY
    assert dict(CARLA_PRIMARY.terms) == {"all": 1.0, "base": -1.0}
    assert (CARLA_PRIMARY.metric, CARLA_PRIMARY.scenarios) == ("b2d_success", CARLA_ABILITY)
    assert all(c.role != "post-hoc" for c in CARLA_CONTRASTS)
    assert all(run in by for c in CARLA_CONTRASTS for run, _ in c.terms)
    assert len({c.name for c in CARLA_CONTRASTS}) == len(CARLA_CONTRASTS)
    assert len(jobs(CARLA_FULL)) == 15 and len(jobs(CARLA_QUICK)) == 4


def _fake_cfg():
    return dataclasses.replace(
        CARLA_QUICK,
        runs=tuple(RunSpec(a, a.replace("unw", "stps_mtps_unw"), seeds=3) for a in WINS),
        test_episodes=tuple((sc, 8) for sc in CARLA_ABILITY),
        seeds=None,
    )


def _fake_out(out: Path, cfg) -> None:
    """Closed-loop rows of the references and of every (run, seed) of ``cfg``.

    Seed k of an arm succeeds (driving score 100) on the first WINS[arm] + k - 1 episodes
    of each scenario and collides on the rest (route completion 40, driving score 24).
    """
    from examples.vad_like.study.runner import ROW_KEYS, eval_path, run_dir, write_json

    def rows(k: int, ts):
        out_rows = []
        for sc in CARLA_ABILITY:
            for i in range(8):
                ok = i < k
                row = dict.fromkeys(ROW_KEYS, 0.0)
                row.update(
                    scenario=sc,
                    seed=101000 + i,
                    train_seed=ts,
                    progress=100.0,
                    b2d_success=ok,
                    success=ok,
                    collision=not ok,
                    off_road=False,
                    route_completion=100.0 if ok else 40.0,
                    driving_score=100.0 if ok else 24.0,
                    crash_with=None if ok else "vehicle",
                    slots=None,
                )
                out_rows.append(row)
        return out_rows

    write_json(out / "eval" / "expert.json", {"eval_s": 1.0, "rows": rows(8, None)})
    write_json(out / "eval" / "lane_keep_pure_pursuit.json", {"eval_s": 1.0, "rows": rows(2, None)})
    for spec in cfg.runs:
        for seed in range(cfg.seeds_of(spec)):
            write_json(
                eval_path(out, spec, seed),
                {"eval_s": 2.0, "rows": rows(WINS[spec.name] + seed - 1, seed)},
            )
            summary = {
                "train_s": 3.0,
                "epochs_run": 2,
                "best_epoch": 1,
                "val": {"l2_avg_2s": 0.5, "l2_clean_avg_2s": 0.4, "lane_acc": 0.9},
                "class_counts": [8, 1, 1],
            }
            write_json(run_dir(out, spec, seed) / "summary.json", summary)
    write_json(out / "timings.json", {"runs_wall_s": 10.0})


def test_the_carla_report_from_runs_and_from_the_committed_bundle(tmp_path) -> None:
    from examples.vad_like.study.carla_report import report

    cfg = _fake_cfg()
    out = tmp_path / "out"
    _fake_out(out, cfg)
    results = tmp_path / "carla_study"
    res = report(cfg, out, results=results)
    c = res["results"]["contrasts"]["all_base"]
    assert c["value"] == pytest.approx(3 / 8)  # 7/8 - 4/8 on every ability
    assert c["seeds"] == [3, 3] and c["episodes"] == 40
    assert c["verdict"].startswith("positive")
    assert res["results"]["contrasts"]["all_base_collision"]["value"] == pytest.approx(-3 / 8)
    # driving score points: All 7 of 8 episodes at 100 and 1 at 24, Base 4 and 4
    ds = res["results"]["contrasts"]["all_base_driving_score"]
    assert ds["value"] == pytest.approx((100 * 7 + 24) / 8 - (100 * 4 + 24 * 4) / 8)
    base = res["results"]["outcomes"]["base"]
    assert base["ability"]["b2d_success"]["per_seed"] == [3 / 8, 4 / 8, 5 / 8]
    assert base["cut_in"]["b2d_success"]["mean"] == pytest.approx(0.5)
    assert base["ability"]["driving_score"]["mean"] == pytest.approx(62.0)
    md = (results / "RESULTS.md").read_text()
    assert "Status: **complete**" in md
    assert "**Yes: PGS_All succeeds detectably more often" in md
    assert "+37.5 points" in md
    assert "**pooled** t-interval" in md and "Driving Score" in md
    for fig in ("per_ability.png", "contrasts.png", "per_seed.png"):
        assert (results / "figures" / fig).stat().st_size > 1000
    # --report-only without the runs gives the same tables and text
    again = report(cfg, tmp_path / "empty", results=results)
    assert again["tables"] == res["tables"]
    assert (results / "RESULTS.md").read_text() == md
    # a missing seed is reported missing, never filled in
    from examples.vad_like.study.runner import eval_path

    eval_path(out, cfg.runs[1], 2).unlink()
    part = report(cfg, out, results=results)
    assert part["results"]["contrasts"]["all_base"]["seeds"] == [2, 3]  # (all, base)
    assert (
        "**incomplete**: 8 of 9 (run, seed) pairs finished (missing: all/s2)"
        in (results / "RESULTS.md").read_text()
    )


def test_the_carla_text_claims_no_more_than_its_verdict(tmp_path) -> None:
    from examples.vad_like.study.analysis import analyse, collect, verdict
    from examples.vad_like.study.carla_report import discussion, readme_paragraph

    cfg = _fake_cfg()
    out = tmp_path / "out"
    _fake_out(out, cfg)
    bundle = collect(cfg, out)
    res = analyse(bundle)
    c = res["contrasts"]["all_base"]
    c["welch"] = {"mean": c["value"], "low": -0.1, "high": 0.6, "n": 3}
    c["verdict"] = verdict(c)
    assert "**Not detectably" in discussion(bundle, res)
    assert "**Yes" not in discussion(bundle, res)
    assert "no difference between PGS_All and PGS_Base is detected" in readme_paragraph(bundle, res)


def test_the_town_episode_figure_draws_from_its_json(tmp_path) -> None:
    from examples.vad_like.study.carla_report import _near, _town_lanes, draw_town_episode

    lane = [[float(x), 0.0] for x in range(0, 200)]
    side = [[float(x), 3.5] for x in range(0, 200)]
    drive = {
        "ego": [[float(x), 0.5 * (x > 60), 0.0] for x in range(20, 120, 5)],
        "others": [[[float(x) + 10, 3.5, 0.0]] for x in range(20, 120, 5)],
        "collision": False,
        "b2d_success": True,
        "crash_with": None,
    }
    crash = {**drive, "collision": True, "b2d_success": False, "crash_with": "vehicle"}
    near = _near([lane, side], (10.0, -5.0, 150.0, 5.0))
    assert len(near) == 2 and all(10.0 <= p[0] <= 150.0 for ln in near for p in ln)
    assert len(_town_lanes([lane], every=5)[0]) == 41  # every 5th point and the last
    ep = {
        "scenario": "merge",
        "seed": 101000,
        "lanes": near,
        "town_lanes": _town_lanes([lane, side]),
        "drives": {"base": drive, "all": crash},
    }
    draw_town_episode(ep, tmp_path / "town.png")
    assert (tmp_path / "town.png").stat().st_size > 5000


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_a_tiny_carla_study_runs_and_reports(tmp_path) -> None:
    pytest.importorskip("torchdrivesim")
    from examples.vad_like.study import run_study, runner
    from examples.vad_like.study.carla_report import report

    cfg = dataclasses.replace(
        CARLA_QUICK,
        train_episodes=(("merge", 1),),
        val_episodes=1,
        test_episodes=(("merge", 1), ("cut_in", 1)),
        epochs=1,
        max_steps=2,
        d_model=16,
        runs=(RunSpec("base", "base", seeds=1), RunSpec("all", "all", seeds=1)),
        seeds=1,
        lockstep=2,
        ability=("merge", "cut_in"),
    )
    out = tmp_path / "out"
    run_study(cfg, out, workers=1)
    rows = json.loads(runner.eval_path(out, cfg.runs[1], 0).read_text())["rows"]
    assert [(r["scenario"], r["seed"]) for r in rows] == runner.episodes_of(cfg)
    assert all(0.0 <= r["driving_score"] <= 100.0 for r in rows)
    expert = json.loads((out / "eval" / "expert.json").read_text())["rows"]
    assert all(r["b2d_success"] for r in expert)
    res = report(cfg, out, results=tmp_path / "carla_study")
    assert "all_base" in res["results"]["contrasts"]
    assert set(res["bundle"]["runs"]) >= {"base", "all", "expert", "lane_keep_pure_pursuit"}
    md = (tmp_path / "carla_study" / "RESULTS.md").read_text()
    assert "Town06" in md and "Driving Score" in md
    ep = json.loads((tmp_path / "carla_study" / "results" / "town_episode.json").read_text())
    assert set(ep["drives"]) == {"base", "all"} and ep["scenario"] == "merge"
    assert len(ep["town_lanes"]) > 50 and ep["lanes"]  # Town06 has 68 lanes
    assert (tmp_path / "carla_study" / "figures" / "town_route.png").stat().st_size > 5000


def test_the_committed_carla_report_re_derives_from_its_bundle() -> None:
    """RESULTS.md and the README paragraph of the CARLA study are what its bundle gives."""
    from examples.vad_like.study.analysis import analyse
    from examples.vad_like.study.carla_report import (
        README_END,
        README_START,
        readme_paragraph,
        results_md,
    )

    here = HERE / "carla_study"
    bundle_path = here / "results" / "study.json"
    if not bundle_path.exists():
        pytest.skip("no CARLA study results committed yet")
    bundle = json.loads(bundle_path.read_text())
    res = analyse(bundle)
    assert (here / "RESULTS.md").read_text() == results_md(bundle, res)
    readme = (HERE / "README.md").read_text()
    inside = readme.split(README_START, 1)[1].split(README_END, 1)[0]
    assert inside == f"\n{readme_paragraph(bundle, res)}\n"
