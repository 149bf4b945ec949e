"""Deployment and distributed compatibility: torch.export, DDP all_reduce (gloo)."""

from __future__ import annotations

import os
import socket
import tempfile

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import Tensor, nn

from pgs_supervision import (
    IGNORE_INDEX,
    LaneClassCounter,
    filter_relevant_lanes,
    gather_lane_features,
)


class LaneHead(nn.Module):
    """The inference-time path of a PGS planner: lane filter, slot features, lane logits."""

    def __init__(self, dim: int = 8) -> None:
        super().__init__()
        self.proj = nn.Linear(dim, 1)

    def forward(
        self, centerlines: Tensor, lane_mask: Tensor, features: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        lanes = filter_relevant_lanes(centerlines, lane_mask=lane_mask)
        slot = gather_lane_features(features, lanes)
        logits = self.proj(slot).squeeze(-1)
        return lanes.index, lanes.valid, slot, logits


def _inputs(seed: int, batch: int = 3, lanes: int = 7, pts: int = 10, dim: int = 8):
    g = torch.Generator().manual_seed(seed)
    x = torch.linspace(-10.0, 30.0, pts)
    offsets = torch.randint(-3, 4, (batch, lanes), generator=g).float() * 3.5
    offsets = offsets + 0.3 * torch.randn(batch, lanes, generator=g)
    cl = torch.stack(
        (x.expand(batch, lanes, pts), offsets[..., None].expand(batch, lanes, pts)), dim=-1
    )
    mask = torch.rand(batch, lanes, generator=g) > 0.2
    feats = torch.randn(batch, lanes, dim, generator=g)
    return cl, mask, feats


@pytest.mark.slow
def test_torch_export_matches_eager() -> None:
    torch.manual_seed(0)
    model = LaneHead().eval()
    args = _inputs(0)
    exported = torch.export.export(model, args)
    eager = model(*args)
    for a, b in zip(exported.module()(*args), eager, strict=True):
        torch.testing.assert_close(a, b)
    # The exported program is not specialised to the example values.
    other = _inputs(1)
    for a, b in zip(exported.module()(*other), model(*other), strict=True):
        torch.testing.assert_close(a, b)
    # Sanity: the example has real slots, so the comparison is not vacuous.
    assert eager[1].any()
    assert (eager[0] >= 0).sum() >= 3


# --------------------------------------------------------------------------- DDP


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


RANK_LABELS = {
    0: [0, 0, 1, IGNORE_INDEX, 2],
    1: [0, 2, 2, 2, IGNORE_INDEX, IGNORE_INDEX, 0],
}


def _worker(rank: int, world: int, port: int, out_dir: str) -> None:
    os.environ["MASTER_ADDR"] = "127.0.0.1"
    os.environ["MASTER_PORT"] = str(port)
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        counter = LaneClassCounter()
        counter.update(torch.tensor(RANK_LABELS[rank]))
        counter.all_reduce()
        torch.save(counter.counts.clone(), os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_lane_class_counter_all_reduce_gloo() -> None:
    if not dist.is_available():
        pytest.skip("torch.distributed not available")
    world = 2
    with tempfile.TemporaryDirectory() as out_dir:
        mp.spawn(_worker, args=(world, _free_port(), out_dir), nprocs=world, join=True)
        results = [torch.load(os.path.join(out_dir, f"rank{r}.pt")) for r in range(world)]
    expected = torch.tensor([4, 1, 4])  # both ranks' labels, IGNORE skipped
    for counts in results:
        assert counts.tolist() == expected.tolist()


def test_all_reduce_without_process_group_is_noop() -> None:
    counter = LaneClassCounter().update(torch.tensor([0, 1, 1]))
    counter.all_reduce()
    assert counter.counts.tolist() == [1, 2, 0]


class ToyPlanner(nn.Module):
    """Slot logits and per-slot trajectories from slot features (a PGS head in miniature)."""

    def __init__(self, dim: int = 8, steps: int = 6) -> None:
        super().__init__()
        self.steps = steps
        self.score = nn.Linear(dim, 1)
        self.traj = nn.Linear(dim, steps * 2)

    def forward(self, slot: Tensor) -> tuple[Tensor, Tensor]:
        b = slot.shape[0]
        return self.score(slot).squeeze(-1), self.traj(slot).view(b, 3, self.steps, 2)


def _ddp_train_worker(rank: int, world: int, port: int, out_dir: str) -> None:
    from torch.nn.parallel import DistributedDataParallel

    from pgs_supervision import PGSLoss

    os.environ["MASTER_ADDR"] = "127.0.0.1"
    os.environ["MASTER_PORT"] = str(port)
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        torch.manual_seed(0)  # same initial weights on every rank
        model = DistributedDataParallel(ToyPlanner())
        opt = torch.optim.SGD(model.parameters(), lr=0.05)
        cl, mask, feats = _inputs(10 + rank, batch=4)  # different data per rank
        lanes = filter_relevant_lanes(cl, lane_mask=mask)
        slot = gather_lane_features(feats, lanes)
        steps = torch.arange(1, 7).float()
        gt = torch.stack([3 * steps.expand(4, -1), 0.5 * steps.expand(4, -1)], -1)
        agents = gt[:, None] + torch.tensor([2.0, 0.0])
        criterion = PGSLoss(w_imitation=1.0)
        losses = []
        for _ in range(8):
            logits, trajs = model(slot)
            out = criterion(
                logits, trajs, lanes, gt, agent_traj=agents, agent_size=torch.ones(4, 1, 2) * 2
            )
            opt.zero_grad()
            out.total.backward()
            opt.step()
            losses.append(float(out.total))
        params = torch.cat([p.detach().flatten() for p in model.parameters()])
        torch.save({"losses": losses, "params": params}, os.path.join(out_dir, f"r{rank}.pt"))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_pgs_loss_trains_inside_ddp() -> None:
    if not dist.is_available():
        pytest.skip("torch.distributed not available")
    with tempfile.TemporaryDirectory() as out_dir:
        mp.spawn(_ddp_train_worker, args=(2, _free_port(), out_dir), nprocs=2, join=True)
        results = [torch.load(os.path.join(out_dir, f"r{r}.pt")) for r in range(2)]
    for res in results:
        assert res["losses"][-1] < res["losses"][0]
    # Gradients were averaged: both ranks hold the same weights after training.
    torch.testing.assert_close(results[0]["params"], results[1]["params"])
