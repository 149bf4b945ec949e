"""Tests of the VAD-like reference planner, its training losses and open-loop metrics."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from examples.vad_like.evaluate import EvalResult, collisions_with_agents, format_table
from examples.vad_like.model import (
    PlannerConfig,
    PolylineEncoder,
    VADLikePlanner,
    agent_motion_loss,
    model_inputs,
    relevant_lanes,
    synthetic_batch,
)
from examples.vad_like.train import VARIANTS, TrainConfig, build_loss, compute_losses

from pgs_supervision import filter_relevant_lanes

ROOT = Path(__file__).resolve().parents[2]
SMALL = {"d_model": 32, "num_heads": 2, "num_layers": 1}


def _model(head: str, **kw: object) -> VADLikePlanner:
    torch.manual_seed(0)
    return VADLikePlanner(PlannerConfig(head=head, **{**SMALL, **kw}))  # type: ignore[arg-type]


@pytest.mark.parametrize("cross", [False, True])
def test_attention_matches_multihead_attention(cross: bool) -> None:
    from examples.vad_like.model import _attention

    torch.manual_seed(0)
    mha = torch.nn.MultiheadAttention(16, 4, batch_first=True).double()
    x = torch.randn(5, 7, 16, dtype=torch.float64, requires_grad=True)
    kv = torch.randn(5, 3, 16, dtype=torch.float64, requires_grad=True) if cross else x
    pad = torch.rand(5, kv.shape[1]) < 0.5
    pad[:, 1] = False  # one key per row stays
    ref = mha(x, kv, kv, key_padding_mask=pad, need_weights=False)[0]
    out = _attention(mha, x, kv, pad)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    g = torch.randn_like(ref)
    inputs = [x, kv, mha.in_proj_weight, mha.out_proj.weight] if cross else [x, mha.in_proj_weight]
    g_ref = torch.autograd.grad(ref, inputs, g)
    g_out = torch.autograd.grad(out, inputs, g)
    for a, b in zip(g_out, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_polyline_encoder_split_layer_matches_concatenation() -> None:
    # point_mlp2's first layer is applied as two halves; the oracle concatenates.
    from examples.vad_like.model import _masked_max

    torch.manual_seed(0)
    enc = PolylineEncoder(16, 20.0).double()
    batch = synthetic_batch(4, num_agents=2, num_lanes=5, num_points=7)
    cl = batch["centerlines"].double()
    feats, valid = enc(cl, batch["lane_mask"], batch["point_mask"])

    def oracle() -> torch.Tensor:
        ok = batch["point_mask"] & batch["lane_mask"].unsqueeze(-1) & torch.isfinite(cl).all(-1)
        pts = torch.where(ok.unsqueeze(-1), cl.nan_to_num(), 0.0) / 20.0
        nxt = torch.cat([pts[:, :, 1:], pts[:, :, -1:]], dim=2)
        nxt_ok = torch.cat([ok[:, :, 1:], ok[:, :, -1:]], dim=2)
        prev = torch.cat([pts[:, :, :1], pts[:, :, :-1]], dim=2)
        direction = torch.where((nxt_ok & ok).unsqueeze(-1), nxt - pts, pts - prev)
        h = enc.point_mlp(torch.cat([pts, direction * ok.unsqueeze(-1) * 10.0], dim=-1))
        pooled = _masked_max(h, ok, dim=2)
        h = enc.point_mlp2(torch.cat([h, pooled.unsqueeze(2).expand_as(h)], dim=-1))
        return enc.out(_masked_max(h, ok, dim=2)) * ok.any(-1).unsqueeze(-1)

    torch.testing.assert_close(feats, oracle(), rtol=1e-12, atol=1e-12)
    assert valid.any() and not valid.all()


def test_polyline_encoder_packed_lanes_match_dense() -> None:
    # On CPU only the lanes with a valid point are encoded; every slot dense must agree,
    # in the features, the validity and the parameter gradients.
    torch.manual_seed(0)
    enc = PolylineEncoder(16, 20.0).double()
    batch = synthetic_batch(5, num_agents=2, num_lanes=6, num_points=7, seed=1)
    cl = batch["centerlines"].double()
    cl[0, 1, 2] = float("nan")  # a non-finite point
    batch["lane_mask"][2] = False  # a sample without lanes
    outs = []
    for pack in (True, False):
        enc.pack = pack
        enc.zero_grad()
        feats, valid = enc(cl, batch["lane_mask"], batch["point_mask"])
        (feats * torch.linspace(-1, 1, feats.numel()).view_as(feats).double()).sum().backward()
        outs.append((feats, valid, [p.grad.clone() for p in enc.parameters()]))
    (fa, va, ga), (fb, vb, gb) = outs
    assert torch.equal(va, vb) and not va[2].any()
    torch.testing.assert_close(fa, fb, rtol=1e-12, atol=1e-12)
    assert (fa[~va] == 0).all()
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    enc.pack = "auto"
    assert enc._packs(cl)
    with pytest.raises(ValueError, match="pack"):
        PolylineEncoder(8, 20.0, pack="yes")


@pytest.mark.parametrize("head", ["single", "topology"])
def test_forward_shapes(head: str) -> None:
    batch = synthetic_batch(5, num_agents=7, num_lanes=9, num_points=11)
    out = _model(head)(**model_inputs(batch))
    m = 1 if head == "single" else 3
    assert out.ego_traj.shape == (5, 6, 2)
    assert out.ego_modes.shape == (5, m, 6, 2)
    assert out.lane_logits.shape == (5, 3)
    assert out.agent_traj.shape == (5, 7, 6, 6, 2)
    assert out.agent_logits.shape == (5, 7, 6)
    torch.testing.assert_close(out.agent_scores.sum(-1), torch.ones(5, 7))
    assert out.map_features.shape == (5, 9, 32)
    assert out.lanes.index.shape == (5, 3)
    for t in (out.ego_traj, out.ego_modes, out.agent_traj, out.agent_logits):
        assert torch.isfinite(t).all()
    # The lanes are the paper's filter on the perceived centerlines with W = ego_state[:, 3].
    ref = filter_relevant_lanes(
        batch["centerlines"],
        lane_width=batch["ego_state"][:, 3],
        lane_mask=batch["lane_mask"],
        point_mask=batch["point_mask"],
    )
    torch.testing.assert_close(out.lanes.index, ref.index)


def test_topology_head_plans_with_best_valid_slot() -> None:
    batch = synthetic_batch(16, seed=3)
    out = _model("topology")(**model_inputs(batch))
    lanes = out.lanes
    assert (out.lane_logits[~lanes.valid] < -1e30).all()
    best = out.lane_logits.argmax(-1)
    has_any = lanes.valid.any(-1)
    assert lanes.valid[has_any, best[has_any]].all()
    expected = out.ego_modes[torch.arange(16), best]
    torch.testing.assert_close(out.ego_traj, expected)


def test_agent_trajectories_start_at_agent_centres() -> None:
    # With zero step outputs the trajectory is the agent centre: checks the frame and the
    # cumulative-offset construction.
    model = _model("single")
    last = model.agent_traj_head[-1]
    assert isinstance(last, torch.nn.Linear)
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    batch = synthetic_batch(3, seed=1)
    out = model(**model_inputs(batch))
    xy = batch["agent_states"][..., :2]
    torch.testing.assert_close(out.agent_traj, xy[:, :, None, None].expand_as(out.agent_traj))


def test_non_finite_and_empty_inputs() -> None:
    batch = synthetic_batch(4, seed=2)
    batch["centerlines"][0, :2, 3] = float("nan")
    batch["centerlines"][1, 0] = float("inf")
    batch["agent_states"][2, 0, 0] = float("nan")
    batch["lane_mask"][3] = False  # a sample without any lane
    batch["agent_mask"][3] = False  # ... and without agents
    for head in ("single", "topology"):
        out = _model(head)(**model_inputs(batch))
        assert torch.isfinite(out.ego_traj).all()
        assert torch.isfinite(out.map_features).all()
        assert not out.lanes.valid[3].any()
    # No lanes and no agents at all (L = 0, A = 0).
    empty = synthetic_batch(2, num_lanes=0, num_agents=0)
    for head in ("single", "topology"):
        model = _model(head)
        out = model(**model_inputs(empty))
        assert out.agent_traj.shape == (2, 0, 6, 6, 2)
        assert torch.isfinite(out.ego_traj).all()
        loss, _ = compute_losses(out, empty, build_loss(VARIANTS["all"], TrainConfig(), None))
        assert torch.isfinite(loss)
        loss.backward()


def test_agent_motion_loss_matches_loop() -> None:
    g = torch.Generator().manual_seed(0)
    traj = torch.randn(2, 3, 4, 5, 2, generator=g, requires_grad=True)
    logits = torch.randn(2, 3, 4, generator=g)
    future = torch.randn(2, 3, 5, 2, generator=g)
    fmask = torch.rand(2, 3, 5, generator=g) > 0.3
    fmask[1, 2] = False  # an agent without a valid step is skipped
    amask = torch.tensor([[True, True, False], [True, True, True]])
    res = agent_motion_loss(traj, logits, future, fmask, amask)
    regs, ces = [], []
    for b in range(2):
        for a in range(3):
            m = fmask[b, a] & amask[b, a]
            if not m.any():
                continue
            errs = [(traj[b, a, k][m] - future[b, a][m]).abs().sum(-1).mean() for k in range(4)]
            k_best = int(torch.stack(errs).argmin())
            regs.append(errs[k_best])
            ces.append(
                torch.nn.functional.cross_entropy(logits[b, a][None], torch.tensor([k_best]))
            )
    torch.testing.assert_close(res.regression, torch.stack(regs).mean())
    torch.testing.assert_close(res.classification, torch.stack(ces).mean())
    none = agent_motion_loss(traj, logits, future, fmask, torch.zeros(2, 3, dtype=torch.bool))
    assert none.regression.item() == 0.0
    none.regression.backward()
    assert traj.grad is not None


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_forward_backward(variant: str) -> None:
    spec = VARIANTS[variant]
    batch = synthetic_batch(8, seed=5)
    model = _model(spec.head)
    out = model(**model_inputs(batch))
    weights = torch.tensor([1.0, 10.0, 10.0])
    loss_fn = build_loss(
        spec, TrainConfig(variant=variant), weights if spec.class_weights else None
    )
    loss, parts = compute_losses(out, batch, loss_fn, variant=spec, sample_weights=weights)
    assert torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads
    assert all(torch.isfinite(g).all() for g in grads)
    # Disabled terms contribute nothing; enabled ones are what the weights say.
    expected = (
        spec.w_mtps * parts["mtps"]
        + spec.w_stps * parts["stps"]
        + spec.w_ntps * parts["ntps"]
        + spec.w_imitation * parts["imitation"]
        + parts["slot_ce"]  # the winner-takes-all control's slot scores (0 otherwise)
    )
    torch.testing.assert_close(parts["pgs"], expected)
    if spec.head == "topology":
        first = model.slot_score_head[0]
        assert isinstance(first, torch.nn.Linear)
        assert first.weight.grad is not None
        assert first.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("variant", ["base", "all"])
def test_training_steps_reduce_loss(variant: str) -> None:
    torch.manual_seed(0)
    spec = VARIANTS[variant]
    batch = synthetic_batch(32, seed=7)
    model = _model(spec.head)
    loss_fn = build_loss(spec, TrainConfig(variant=variant), None)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    losses = []
    for _ in range(25):
        loss, _ = compute_losses(model(**model_inputs(batch)), batch, loss_fn)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], losses


def test_validation_pass_metrics_match_evaluate_model() -> None:
    # train() takes the epoch's open-loop metrics from the validation-loss pass (trimmed
    # batches, one forward) instead of a second pass over the data.
    from examples.vad_like.evaluate import evaluate_model
    from examples.vad_like.train import validation_loss

    batch = synthetic_batch(9, num_agents=5, num_lanes=6, num_points=8, seed=3)
    batch["agent_mask"][:, 3:] = False  # padding slots that the trim drops
    model = _model("topology")
    spec = VARIANTS["all"]
    loss_fn = build_loss(spec, TrainConfig(), torch.tensor([1.0, 4.0, 6.0]))
    metrics = EvalResult()
    loss = validation_loss(model, batch, loss_fn, variant=spec, batch_size=4, metrics=metrics)
    assert loss == validation_loss(model, batch, loss_fn, variant=spec, batch_size=4)
    got, ref = metrics.summary(), evaluate_model(model, batch, batch_size=4).summary()
    assert got.keys() == ref.keys()
    for key, value in ref.items():
        assert got[key] == pytest.approx(value, rel=1e-5, abs=1e-6, nan_ok=True), key


def test_eval_metrics_on_known_plans() -> None:
    batch = synthetic_batch(6, seed=4)
    lanes = relevant_lanes(
        batch["centerlines"], batch["lane_mask"], batch["point_mask"], batch["ego_state"]
    )
    from pgs_supervision import label_target_lane

    label = label_target_lane(
        lanes, batch["ego_future"], gt_mask=batch["ego_future_mask"], horizon=4
    )
    res = EvalResult()
    res.add(batch["ego_future"], batch, lanes, label)
    s = res.summary()
    assert s["l2_1s"] == 0.0 and s["l2_avg_2s"] == 0.0
    assert s["lane_acc"] == 1.0
    # A plan shifted by 3 m sideways has L2 3 at every step.
    res = EvalResult()
    res.add(batch["ego_future"] + torch.tensor([0.0, 3.0]), batch, lanes, label)
    assert res.summary()["l2_3s"] == pytest.approx(3.0)
    assert "| x | single |" in format_table([("x", "single", s)])


def test_collisions_with_agents() -> None:
    batch = synthetic_batch(2, num_agents=2, seed=0)
    batch["agent_mask"][:] = True
    # Agent 0 drives exactly on the plan (collides), agent 1 is 20 m to the left.
    plan = batch["ego_future_clean"]
    batch["agent_future"][:, 0] = plan
    batch["agent_future"][:, 1] = plan + torch.tensor([0.0, 20.0])
    batch["agent_states"][:, 0, :2] = 0.0
    batch["agent_states"][:, 1, :2] = torch.tensor([0.0, 20.0])
    batch["agent_states"][:, :, 2] = 0.0
    batch["agent_future_mask"][:] = True
    hits = collisions_with_agents(plan, batch)
    assert hits.shape == (2, 2, 6)
    assert hits[:, 0].all() and not hits[:, 1].any()
    batch["agent_mask"][:, 0] = False
    assert not collisions_with_agents(plan, batch).any()


@pytest.mark.slow
def test_ddp_two_processes(tmp_path: Path) -> None:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), str(ROOT)]),
        "OMP_NUM_THREADS": "1",
    }
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        "-m",
        "examples.vad_like.train",
        "--variant",
        "all",
        "--synthetic",
        "47",
        "--batch-size",
        "8",
        "--epochs",
        "1",
        "--max-steps",
        "2",
        "--d-model",
        "32",
        "--out",
        str(tmp_path),
        "--no-progress",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["world_size"] == 2
    # Class counts are summed over both ranks: every one of the 47 samples counted once
    # (an odd size: a DistributedSampler would pad one rank with a duplicate).
    assert sum(summary["class_counts"]) == 47
    ckpt = torch.load(tmp_path / "all" / "checkpoint.pt", weights_only=True)
    assert ckpt["world_size"] == 2
    log = (tmp_path / "all" / "metrics.jsonl").read_text().strip().splitlines()
    assert len(log) == 1
    assert json.loads(log[0])["train"]["total"] > 0


def test_train_checkpoint_roundtrip_and_figures(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from examples.vad_like.evaluate import evaluate_model, save_figures
    from examples.vad_like.train import load_checkpoint, train

    data = synthetic_batch(24, seed=11)
    cfg = TrainConfig(
        variant="stps_mtps",
        epochs=2,
        batch_size=8,
        max_steps=2,
        out=str(tmp_path),
        progress=False,
        model=SMALL,
    )
    summary = train(cfg, data, data)
    assert len(summary["history"]) == 2
    assert "val" in summary["history"][-1]
    model, ckpt = load_checkpoint(summary["checkpoint"])
    assert ckpt["variant"] == "stps_mtps" and model.config.head == "topology"
    assert model.config.d_model == 32
    trained = summary["model"].eval()
    with torch.no_grad():
        a = trained(**model_inputs(data)).ego_traj
        b = model(**model_inputs(data)).ego_traj
    torch.testing.assert_close(a, b)
    s = evaluate_model(model, data).summary()
    assert s["samples"] == 24.0 and s["l2_1s"] > 0
    paths = save_figures(model, data, tmp_path / "fig", name="t", num=2)
    assert len(paths) == 2
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_train_runs_every_setting(tmp_path: Path) -> None:
    from examples.vad_like import bench_train

    path = tmp_path / "data.pt"
    torch.save(synthetic_batch(8, seed=2), path)
    rates = bench_train.main(
        ["--data", str(path), "--steps", "1", "--batch-size", "2", "--rounds", "1"]
    )
    assert set(rates) == {f"{v}/{s}" for v in ("base", "all") for s in bench_train.SETTINGS}
    assert all(r > 0 for r in rates.values())
