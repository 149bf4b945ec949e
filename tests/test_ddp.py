"""MTPS under DistributedDataParallel: ``normalize="global"`` gives the global batch's gradient.

A real two-process gloo group on CPU: each rank trains one DDP model on its half of a batch
whose classes (and so class weights) are unevenly split, and the gradients DDP averages are
compared with one process's on the whole batch.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from pgs_supervision import MTPSLoss

WEIGHTS = [1.074, 32.48, 26.505]  # the paper's


def _batch() -> tuple[torch.Tensor, torch.Tensor]:
    """8 samples: rank 0 gets only CURRENT labels, rank 1 the rare, heavily weighted ones."""
    g = torch.Generator().manual_seed(1)
    return torch.randn(8, 4, generator=g), torch.tensor([0, 0, 0, 0, 0, 1, 2, 1])


def _model() -> torch.nn.Linear:
    torch.manual_seed(0)
    return torch.nn.Linear(4, 3)


def _worker(rank: int, world: int, init: str, out_dir: str) -> None:
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    dist.init_process_group("gloo", init_method=f"file://{init}", rank=rank, world_size=world)
    try:
        x, target = _batch()
        shard = slice(rank * 4, rank * 4 + 4)
        out = {}
        for normalize in ("local", "global"):
            model = _model()
            ddp = DistributedDataParallel(model)  # alive through backward (its hooks)
            loss = MTPSLoss(torch.tensor(WEIGHTS), normalize=normalize)
            value = loss(ddp(x[shard]), target[shard])
            value.backward()  # DDP averages the ranks' gradients
            assert model.weight.grad is not None
            out[normalize] = (value.detach(), model.weight.grad.clone())
        torch.save(out, f"{out_dir}/rank{rank}.pt")
        del ddp  # its reducer's hooks go before the group does
        dist.barrier()  # neither rank tears gloo down while the other still uses it
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_global_normalisation_gives_the_gradient_of_the_global_batch(tmp_path: Path) -> None:
    import torch.distributed as dist
    import torch.multiprocessing as mp

    if not dist.is_available():
        pytest.skip("torch.distributed is not available")
    mp.spawn(_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]
    x, target = _batch()
    model = _model()
    whole = MTPSLoss(torch.tensor(WEIGHTS))(model(x), target)  # one process, whole batch
    whole.backward()
    assert model.weight.grad is not None
    for res in ranks:  # DDP gives every rank the same averaged gradient
        torch.testing.assert_close(res["global"][1], model.weight.grad, atol=1e-6, rtol=1e-5)
    # the ranks' values average to the global mean
    torch.testing.assert_close((ranks[0]["global"][0] + ranks[1]["global"][0]) / 2, whole.detach())
    # each rank's own mean: a different gradient (what "global" is for)
    off = (ranks[0]["local"][1] - model.weight.grad).abs().max() / model.weight.grad.abs().max()
    assert off > 0.1, off
