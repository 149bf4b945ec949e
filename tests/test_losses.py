"""Tests of the MTPS and STPS losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given
from hypothesis import strategies as st

from pgs_supervision import IGNORE_INDEX, MTPSLoss, PGSLoss, STPSLoss, mtps_loss, stps_loss

REDUCTIONS = ["none", "mean", "sum"]


def logits_case(b: int = 6, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 3, generator=g), torch.randint(0, 3, (b,), generator=g)


class TestMTPS:
    @pytest.mark.parametrize("reduction", REDUCTIONS)
    @pytest.mark.parametrize("weighted", [False, True])
    def test_equals_cross_entropy_when_all_valid(self, reduction: str, weighted: bool) -> None:
        logits, target = logits_case(8)
        target[2] = IGNORE_INDEX
        w = torch.tensor([1.074, 32.48, 26.505]) if weighted else None
        ours = mtps_loss(logits, target, class_weights=w, reduction=reduction)
        ref = F.cross_entropy(logits, target, weight=w, reduction=reduction)
        torch.testing.assert_close(ours, ref)
        valid = torch.ones(8, 3, dtype=torch.bool)
        torch.testing.assert_close(
            mtps_loss(logits, target, valid, class_weights=w, reduction=reduction), ref
        )

    def test_hand_computed(self) -> None:
        logits = torch.tensor([[0.0, math.log(3.0), 0.0]])
        valid = torch.tensor([[True, True, False]])
        # softmax over the two valid slots: p(LEFT) = 3/4.
        loss = mtps_loss(logits, torch.tensor([1]), valid)
        torch.testing.assert_close(loss, torch.tensor(-math.log(0.75)))

    def test_masked_slots_get_zero_probability_and_gradient(self) -> None:
        logits = torch.randn(4, 3, requires_grad=True)
        valid = torch.tensor([[True, False, True]] * 4)
        target = torch.tensor([0, 2, 0, 2])
        loss = mtps_loss(logits, target, valid)
        loss.backward()
        assert logits.grad is not None
        assert (logits.grad[:, 1] == 0).all()
        # equals CE over the two remaining classes
        ref = F.cross_entropy(logits[:, [0, 2]], torch.tensor([0, 1, 0, 1]))
        torch.testing.assert_close(loss, ref)

    def test_gradient_direction(self) -> None:
        logits = torch.zeros(1, 3, requires_grad=True)
        mtps_loss(logits, torch.tensor([2])).backward()
        assert logits.grad is not None
        assert logits.grad[0, 2] < 0 < logits.grad[0, 0]

    def test_gradcheck(self) -> None:
        logits = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
        valid = torch.tensor([[1, 1, 1], [1, 0, 1], [1, 1, 0], [0, 0, 0], [1, 0, 0]]).bool()
        target = torch.tensor([1, 2, 0, IGNORE_INDEX, 0])
        w = torch.tensor([1.0, 3.0, 2.0], dtype=torch.float64)
        assert torch.autograd.gradcheck(
            lambda x: mtps_loss(x, target, valid, class_weights=w), (logits,)
        )

    @pytest.mark.parametrize("reduction", REDUCTIONS)
    def test_empty_batch(self, reduction: str) -> None:
        logits = torch.zeros(0, 3, requires_grad=True)
        loss = mtps_loss(logits, torch.zeros(0, dtype=torch.long), reduction=reduction)
        assert loss.shape == ((0,) if reduction == "none" else ())
        if reduction != "none":
            assert loss.item() == 0.0
            loss.backward()

    def test_all_ignored_or_all_empty_slots(self) -> None:
        logits = torch.randn(3, 3, requires_grad=True)
        loss = mtps_loss(logits, torch.full((3,), IGNORE_INDEX))
        assert loss.item() == 0.0 and not torch.isnan(loss)
        loss.backward()
        assert logits.grad is not None and (logits.grad == 0).all()
        none_valid = torch.zeros(3, 3, dtype=torch.bool)
        loss = mtps_loss(logits, torch.tensor([0, 1, 2]), none_valid)
        assert loss.item() == 0.0

    def test_target_on_empty_slot_is_not_supervised(self) -> None:
        logits = torch.randn(2, 3)
        valid = torch.tensor([[True, False, True], [True, True, True]])
        target = torch.tensor([1, 0])
        torch.testing.assert_close(
            mtps_loss(logits, target, valid), F.cross_entropy(logits[1:], target[1:])
        )

    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
    def test_half_precision(self, dtype: torch.dtype) -> None:
        logits, target = logits_case()
        loss = mtps_loss(logits.to(dtype), target)
        assert loss.dtype == torch.float32
        torch.testing.assert_close(loss, F.cross_entropy(logits, target), atol=2e-2, rtol=2e-2)

    def test_module_equals_function_and_buffer(self) -> None:
        logits, target = logits_case()
        w = torch.tensor([1.0, 2.0, 3.0])
        mod = MTPSLoss(w, reduction="sum")
        torch.testing.assert_close(
            mod(logits, target), mtps_loss(logits, target, class_weights=w, reduction="sum")
        )
        assert "class_weights" in mod.state_dict()
        assert "reduction='sum'" in repr(mod)
        mod.to(torch.float64)
        assert mod.class_weights is not None and mod.class_weights.dtype == torch.float64
        assert MTPSLoss()(logits, target).shape == ()

    def test_constructor_validation(self) -> None:
        with pytest.raises(ValueError, match="`reduction`"):
            MTPSLoss(reduction="avg")
        with pytest.raises(ValueError, match=r"`class_weights` must have shape \(3,\)"):
            MTPSLoss(torch.ones(4))
        with pytest.raises(ValueError, match="non-negative"):
            MTPSLoss(torch.tensor([1.0, -1.0, 1.0]))
        assert MTPSLoss([1.0, 2.0, 3.0]).class_weights is not None  # type: ignore[arg-type]

    def test_bad_input(self) -> None:
        with pytest.raises(ValueError, match=r"`logits` must have shape \(B, C\), got \(3,\)"):
            mtps_loss(torch.zeros(3), torch.zeros(3, dtype=torch.long))
        with pytest.raises(
            ValueError, match=r"`target` must have shape \(B,\) = \(2,\), got \(3,\)"
        ):
            mtps_loss(torch.zeros(2, 3), torch.zeros(3, dtype=torch.long))
        with pytest.raises(TypeError, match="`target` must be an integer tensor"):
            mtps_loss(torch.zeros(2, 3), torch.zeros(2))
        with pytest.raises(ValueError, match="`valid`"):
            mtps_loss(torch.zeros(2, 3), torch.zeros(2, dtype=torch.long), torch.ones(2, 2).bool())
        with pytest.raises(TypeError, match="`valid` must be a bool tensor"):
            mtps_loss(torch.zeros(2, 3), torch.zeros(2, dtype=torch.long), torch.ones(2, 3))
        with pytest.raises(TypeError, match="`logits` must be a floating-point tensor"):
            mtps_loss(torch.zeros(2, 3, dtype=torch.long), torch.zeros(2, dtype=torch.long))
        with pytest.raises(ValueError, match="`reduction`"):
            mtps_loss(torch.zeros(2, 3), torch.zeros(2, dtype=torch.long), reduction="avg")

    @given(st.integers(1, 6), st.integers(0, 2**31 - 1))
    def test_padding_rows_do_not_change_mean(self, b: int, seed: int) -> None:
        logits, target = logits_case(b, seed)
        pad_logits = torch.cat([logits, torch.randn(3, 3) * 100])
        pad_target = torch.cat([target, torch.full((3,), IGNORE_INDEX)])
        torch.testing.assert_close(mtps_loss(pad_logits, pad_target), mtps_loss(logits, target))


class TestSTPS:
    def test_hand_computed(self) -> None:
        pred = torch.tensor([[[1.0, 1.0], [2.0, 0.0], [0.0, 0.0]]])
        target = torch.tensor([[[0.0, 0.0], [2.0, 1.0], [9.0, 9.0]]])
        mask = torch.tensor([[True, True, False]])
        assert stps_loss(pred, target, mask).item() == pytest.approx(1.5)  # (2 + 1) / 2
        assert stps_loss(pred, target, mask, reduction="sum").item() == pytest.approx(3.0)
        assert stps_loss(pred, target, mask, reduction="none").tolist() == [[2.0, 1.0, 0.0]]

    def test_gradient_direction_and_target_detached(self) -> None:
        pred = torch.zeros(1, 2, 2, requires_grad=True)
        target = torch.tensor([[[1.0, -1.0], [0.5, 2.0]]], requires_grad=True)
        stps_loss(pred, target).backward()
        assert pred.grad is not None
        assert torch.equal(pred.grad.sign(), -target.detach().sign())
        assert target.grad is None

    def test_gradcheck(self) -> None:
        pred = torch.randn(2, 4, 2, dtype=torch.float64, requires_grad=True)
        target = torch.randn(2, 4, 2, dtype=torch.float64)
        mask = torch.tensor([[1, 1, 0, 1], [0, 1, 1, 1]]).bool()
        assert torch.autograd.gradcheck(lambda x: stps_loss(x, target, mask), (pred,))

    def test_empty_and_fully_masked(self) -> None:
        pred = torch.zeros(0, 6, 2, requires_grad=True)
        loss = stps_loss(pred, torch.zeros(0, 6, 2))
        assert loss.item() == 0.0
        loss.backward()
        pred2 = torch.randn(2, 3, 2, requires_grad=True)
        loss = stps_loss(pred2, torch.full((2, 3, 2), float("nan")))
        assert loss.item() == 0.0
        loss.backward()
        assert pred2.grad is not None and (pred2.grad == 0).all()

    def test_non_finite_target_is_invalid(self) -> None:
        pred = torch.zeros(1, 2, 2)
        target = torch.tensor([[[1.0, 0.0], [float("nan"), 0.0]]])
        assert stps_loss(pred, target).item() == 1.0

    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
    def test_half_precision(self, dtype: torch.dtype) -> None:
        pred, target = torch.randn(2, 6, 2), torch.randn(2, 6, 2)
        loss = stps_loss(pred.to(dtype), target.to(dtype))
        assert loss.dtype == torch.float32
        torch.testing.assert_close(loss, stps_loss(pred, target), atol=3e-2, rtol=3e-2)

    @given(st.integers(1, 4), st.integers(1, 8), st.integers(0, 2**31 - 1))
    def test_masked_steps_do_not_change_result(self, b: int, t: int, seed: int) -> None:
        g = torch.Generator().manual_seed(seed)
        pred, target = torch.randn(b, t, 2, generator=g), torch.randn(b, t, 2, generator=g)
        mask = torch.rand(b, t, generator=g) > 0.3
        garbage = target.clone()
        garbage[~mask] = torch.randn(int((~mask).sum()), 2, generator=g) * 1e6
        torch.testing.assert_close(stps_loss(pred, garbage, mask), stps_loss(pred, target, mask))

    def test_module_equals_function(self) -> None:
        pred, target = torch.randn(3, 6, 2), torch.randn(3, 6, 2)
        for r in REDUCTIONS:
            torch.testing.assert_close(
                STPSLoss(r)(pred, target), stps_loss(pred, target, reduction=r)
            )
        assert "reduction='mean'" in repr(STPSLoss())

    def test_bad_input(self) -> None:
        with pytest.raises(
            ValueError, match=r"`target` must have shape \(B, T, 2\) = \(2, 6, 2\), got \(2, 5, 2\)"
        ):
            stps_loss(torch.zeros(2, 6, 2), torch.zeros(2, 5, 2))
        with pytest.raises(ValueError, match=r"`pred` must have shape \(B, T, 2\)"):
            stps_loss(torch.zeros(2, 6, 3), torch.zeros(2, 6, 2))
        with pytest.raises(ValueError, match="`mask`"):
            stps_loss(torch.zeros(2, 6, 2), torch.zeros(2, 6, 2), torch.ones(2, 5).bool())
        with pytest.raises(ValueError, match="`reduction`"):
            STPSLoss("avg")


@pytest.mark.slow
def test_compile_fullgraph_matches_eager() -> None:
    torch._dynamo.reset()
    logits, target = logits_case(6)
    valid = torch.rand(6, 3, generator=torch.Generator().manual_seed(1)) > 0.3
    w = torch.tensor([1.0, 3.0, 2.0])
    pred, tgt = torch.randn(6, 6, 2), torch.randn(6, 6, 2)
    mask = torch.rand(6, 6) > 0.2

    def both(lg, tg, v, p, t, m):  # type: ignore[no-untyped-def]
        return mtps_loss(lg, tg, v, class_weights=w), stps_loss(p, t, m)

    eager = both(logits, target, valid, pred, tgt, mask)
    compiled = torch.compile(both, fullgraph=True)(logits, target, valid, pred, tgt, mask)
    for a, b in zip(eager, compiled, strict=True):
        torch.testing.assert_close(a, b)


class TestMTPSDegenerate:
    def test_nan_logits_of_unsupervised_rows_give_finite_gradients(self) -> None:
        logits = torch.tensor([[1.0, 0.0, -1.0], [float("nan")] * 3], requires_grad=True)
        target = torch.tensor([0, IGNORE_INDEX])
        loss = mtps_loss(logits, target)
        loss.backward()
        assert torch.isfinite(loss)
        assert logits.grad is not None and torch.isfinite(logits.grad).all()
        assert (logits.grad[1] == 0).all()
        torch.testing.assert_close(loss, mtps_loss(logits[:1], target[:1]))

    @pytest.mark.parametrize(
        "weights",
        [[1.0, -1.0, 1.0], [1.0, float("nan"), 1.0], [0.0, 0.0, 0.0], [1.0, float("inf"), 1.0]],
    )
    def test_bad_class_weight_values_raise_in_modules(self, weights: list[float]) -> None:
        with pytest.raises(ValueError, match="`class_weights` must be finite and non-negative"):
            MTPSLoss(class_weights=torch.tensor(weights))
        with pytest.raises(ValueError, match="`class_weights` must be finite and non-negative"):
            PGSLoss(class_weights=torch.tensor(weights))

    def test_class_weights_type_errors(self) -> None:
        with pytest.raises(TypeError, match="`class_weights` must be a floating-point"):
            mtps_loss(torch.zeros(2, 3), torch.zeros(2, dtype=torch.long),
                      class_weights=torch.ones(3, dtype=torch.long))  # fmt: skip
        with pytest.raises(TypeError, match="`class_weights` must be a tensor or a sequence"):
            MTPSLoss(class_weights="uniform")  # type: ignore[arg-type]
        with pytest.raises(TypeError, match=r"`logits` must be a torch\.Tensor, got ndarray"):
            mtps_loss(np.zeros((2, 3)), torch.zeros(2, dtype=torch.long))  # type: ignore[arg-type]


# --------------------------------------------------------------------------- class weights


@pytest.mark.parametrize(
    "weights", [[1.0, -2.0, 3.0], [1.0, math.nan, 1.0], [1.0, math.inf, 1.0], [0.0, 0.0, 0.0]]
)
def test_functional_mtps_refuses_bad_class_weights(weights: list[float]) -> None:
    logits, target = logits_case()
    w = torch.tensor(weights)
    with pytest.raises(ValueError, match="`class_weights` must be finite and non-negative"):
        mtps_loss(logits, target, class_weights=w)
    with pytest.raises(ValueError, match="`class_weights` must be finite and non-negative"):
        MTPSLoss(class_weights=w)


def test_class_weights_are_read_once_per_tensor(monkeypatch: pytest.MonkeyPatch) -> None:
    """One host read the first time a weights tensor is seen, none per step after that."""
    from pgs_supervision import losses

    reads = []
    real = losses._check_class_weight_values
    monkeypatch.setattr(losses, "_check_class_weight_values", lambda w: reads.append(1) or real(w))
    logits, target = logits_case()
    w = torch.tensor([1.0, 2.0, 3.0])
    for _ in range(3):
        mtps_loss(logits, target, class_weights=w)
    assert len(reads) == 1
    w.mul_(-1.0)  # changed in place: read again, and refused
    with pytest.raises(ValueError, match="non-negative"):
        mtps_loss(logits, target, class_weights=w)
    assert len(reads) == 2
    other = torch.tensor([1.0, 2.0, 3.0])  # another tensor: read once
    mtps_loss(logits, target, class_weights=other)
    mtps_loss(logits, target, class_weights=other)
    assert len(reads) == 3
    fn = torch.compile(lambda x: mtps_loss(x, target, class_weights=other * 2), fullgraph=True,
                       backend="eager")  # fmt: skip
    torch.testing.assert_close(fn(logits), mtps_loss(logits, target, class_weights=other * 2))


def test_normalize_is_checked_and_local_without_a_process_group() -> None:
    logits, target = logits_case()
    w = torch.tensor([1.0, 32.0, 26.0])
    with pytest.raises(ValueError, match="`normalize` must be one of"):
        mtps_loss(logits, target, class_weights=w, normalize="world")
    with pytest.raises(ValueError, match="`normalize` must be one of"):
        MTPSLoss(normalize="world")
    with pytest.raises(ValueError, match="`mtps_normalize` must be one of"):
        PGSLoss(mtps_normalize="world")
    local = mtps_loss(logits, target, class_weights=w)
    torch.testing.assert_close(
        mtps_loss(logits, target, class_weights=w, normalize="global"), local
    )
    assert "normalize='global'" in repr(MTPSLoss(normalize="global"))
