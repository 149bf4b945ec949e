"""Half precision and autocast: float32 results equal to the float32 run within tolerance.

Tolerances: inputs rounded to bfloat16 carry a relative error of 2^-8 (0.4 %), float16
2^-11; coordinates of tens of metres therefore move by up to ~0.1 m (bf16) before the
float32 computation starts. Losses are compared at 3e-2 relative (bf16) / 5e-3 (fp16).
"""

from __future__ import annotations

import pytest
import torch

from pgs_supervision import PGSLoss, filter_relevant_lanes

from .test_pgs_loss import synthetic_batch

TOL = {torch.bfloat16: 3e-2, torch.float16: 5e-3}


def terms(batch: dict[str, torch.Tensor], dtype: torch.dtype | None) -> torch.Tensor:
    def cast(x: torch.Tensor) -> torch.Tensor:
        return x.to(dtype) if dtype is not None and x.is_floating_point() else x

    lanes = filter_relevant_lanes(cast(batch["centerlines"]), lane_mask=batch["lane_mask"])
    out = PGSLoss(w_imitation=1.0, ntps_margin=6.0)(
        cast(batch["lane_logits"]),
        cast(batch["ego"]),
        lanes,
        cast(batch["gt"]),
        gt_mask=batch["gt_mask"],
        agent_traj=cast(batch["agent_traj"]),
        agent_size=cast(batch["agent_size"]),
        agent_mask=batch["agent_mask"],
        agent_scores=cast(batch["agent_scores"]),
    )
    return torch.stack([out.total, out.mtps, out.stps, out.imitation])


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_inputs_give_float32_losses(dtype: torch.dtype) -> None:
    batch = synthetic_batch(b=4, lanes=12, agents=0)
    ref = terms(batch, None)
    half = terms(batch, dtype)
    assert half.dtype == torch.float32
    torch.testing.assert_close(half, ref, rtol=TOL[dtype], atol=TOL[dtype])


def test_cpu_autocast_bfloat16() -> None:
    batch = synthetic_batch(b=4, lanes=12, agents=20)
    ref = terms(batch, None)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        auto = terms(batch, None)
    assert auto.dtype == torch.float32
    torch.testing.assert_close(auto, ref, rtol=1e-5, atol=1e-5)
