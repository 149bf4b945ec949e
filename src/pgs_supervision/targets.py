"""Perception-derived targets of PGS: lane filter, target-lane labels, STPS snapping.

Everything here turns a planner's *perception outputs* (lane centerlines) and the expert
trajectory into labels. Labels carry no gradient: every function runs under
``torch.no_grad()``.

Frame (right-handed, metres, headings counter-clockwise from +x)::

          +y (left)
           ^
           |        LEFT lane    phi < 0
      -----+-----------------------------
           |   ego ---> (heading h = 0)      CURRENT lane  (d <= 0.5 W)
      -----+-----------------------------
           |        RIGHT lane   phi > 0
           +---------------------------> +x (forward)

With ego position ``e`` and heading ``h``, the signed side of a point ``p`` is the 2-D
cross product ``phi = (p - e) x (cos h, sin h) = dx sin h - dy cos h``: negative on the
left, positive on the right (the paper's ``phi_j``).

Glossary: B batch, L lanes, P points per polyline, T future steps.
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Any, NamedTuple

import torch
import torch.distributed as dist
from torch import Tensor, nn

from . import _ops
from . import diagnostics as _diagnostics
from ._validation import (
    NUMBERS,
    Dims,
    check_floating,
    check_index,
    check_int,
    check_number,
    check_same_device,
    check_tensor,
    compute_dtype,
    is_finite,
)

__all__ = [
    "IGNORE_INDEX",
    "LaneClassCounter",
    "LaneSlot",
    "RelevantLanes",
    "Snapped",
    "filter_relevant_lanes",
    "gather_lane_features",
    "inverse_frequency_weights",
    "label_target_lane",
    "snap_to_centerline",
    "stps_targets",
]

IGNORE_INDEX = -100
"""Label of samples without a usable target lane (the ``ignore_index`` of the losses)."""

NUM_SLOTS = 3


class LaneSlot(IntEnum):
    """The three lane slots of the relevant-lane set, in the paper's class-weight order."""

    CURRENT = 0
    LEFT = 1
    RIGHT = 2


class RelevantLanes(NamedTuple):
    """The relevant-lane set picked by :func:`filter_relevant_lanes`.

    Slots are ordered ``(CURRENT, LEFT, RIGHT)``, see :class:`LaneSlot`.

    Attributes:
        index: (B, 3) long, index into the L input lanes; -1 where the slot is empty.
        valid: (B, 3) bool, True where the slot holds a lane.
        distance: (B, 3) float, the lane's distance ``d_j`` to the ego; +inf where empty.
        points: (B, 3, P, 2) float, the lane's polyline; zeros where empty or padded.
        point_mask: (B, 3, P) bool, valid points of each slot's polyline.
    """

    # The contract names this field ``index``; it shadows ``tuple.index`` by design.
    index: Tensor  # type: ignore[assignment]
    valid: Tensor
    distance: Tensor
    points: Tensor
    point_mask: Tensor


class Snapped(NamedTuple):
    """A trajectory snapped onto a centerline (:func:`snap_to_centerline`).

    Attributes:
        points: (B, T, 2) the snapped trajectory: a centerline location where
            ``snapped``, the input point elsewhere.
        snapped: (B, T) bool, True where the point was replaced.
    """

    points: Tensor
    snapped: Tensor


# --------------------------------------------------------------------------- helpers


def _check_lanes(lanes: object) -> None:
    if not isinstance(lanes, RelevantLanes):
        got = type(lanes).__name__
        raise TypeError(f"`lanes` must be RelevantLanes (filter_relevant_lanes), got {got}")


def _point_validity(xy: Tensor, mask: Tensor | None) -> Tensor:
    """Valid = given mask (if any) and finite coordinates."""
    valid = torch.isfinite(xy).all(dim=-1)
    return valid if mask is None else valid & mask


def _as_batch_param(
    name: str, value: float | Tensor, batch: int, like: Tensor, *, positive: bool
) -> Tensor:
    """A scalar or (B,) hyper-parameter as a (B,) tensor of ``like``'s dtype/device."""
    if isinstance(value, Tensor):
        check_floating(name, value)
        check_same_device("centerlines", like, **{name: value})
        if value.dim() == 0:
            value = value.expand(batch)
        if value.shape != (batch,):
            raise ValueError(
                f"`{name}` must be a float or have shape (B,) = ({batch},), "
                f"got {tuple(value.shape)}"
            )
        return value.to(like.dtype)
    if not isinstance(value, NUMBERS) or isinstance(value, bool):
        raise TypeError(f"`{name}` must be a float or a tensor, got {type(value).__name__}")
    if not is_finite(value) or (positive and value <= 0) or value < 0:
        kind = "positive" if positive else "non-negative"
        raise ValueError(f"`{name}` must be a finite {kind} number, got {value}")
    return torch.full((batch,), float(value), dtype=like.dtype, device=like.device)


def _masked_argmin(values: Tensor, valid: Tensor, dim: int) -> tuple[Tensor, Tensor]:
    """Minimum and argmin of ``values`` over ``valid`` entries; +inf where none is valid."""
    inf = torch.full_like(values, math.inf)
    masked = torch.where(valid, values, inf)
    if masked.shape[dim] == 0:
        shape = list(masked.shape)
        del shape[dim]
        empty_min = torch.full(shape, math.inf, dtype=values.dtype, device=values.device)
        return empty_min, torch.zeros(shape, dtype=torch.long, device=values.device)
    return masked.min(dim=dim)


def _polyline_nearest(
    query: Tensor, poly: Tensor, poly_mask: Tensor, segments: bool
) -> tuple[Tensor, Tensor]:
    """Nearest location on a masked polyline for every query point (the op, any batch).

    ``segments``: segments join consecutive valid points and an isolated valid point is a
    degenerate segment; otherwise only the valid points are candidates.

    Args:
        query: (..., Q, 2) query points, finite.
        poly: (..., P, 2) polyline vertices, finite where valid.
        poly_mask: (..., P) valid vertices.
        segments: project onto segments (True) or pick vertices (False).

    Returns:
        ``(distance (..., Q), location (..., Q, 2))``; +inf distance and the query point
        itself where the polyline has no valid vertex.
    """
    lead, num_queries, num_points = query.shape[:-2], query.shape[-2], poly.shape[-2]
    rows = math.prod(lead)
    dist2, loc = _ops.OP["polyline_nearest"](
        query.reshape(rows, num_queries, 2),
        poly.reshape(rows, num_points, 2),
        poly_mask.reshape(rows, num_points),
        segments,
    )
    return dist2.sqrt().view(*lead, num_queries), loc.view(*lead, num_queries, 2)


# --------------------------------------------------------------------------- lane filter


@torch.no_grad()
def filter_relevant_lanes(
    centerlines: Tensor,
    ego_xy: Tensor | None = None,
    ego_heading: Tensor | None = None,
    *,
    lane_width: float | Tensor = 3.5,
    lane_mask: Tensor | None = None,
    point_mask: Tensor | None = None,
    max_heading_diff: float | None = None,
) -> RelevantLanes:
    """Pick the CURRENT, LEFT and RIGHT lane centerlines around the ego (paper Eq. 9).

    For each lane ``j``, ``d_j = min_p ||p - ego||`` over its valid points, ``p*_j`` is the
    argmin and ``phi_j = (p*_j - ego) x (cos h, sin h)``. With lane width ``W``:

    * CURRENT: the lane with the smallest ``d_j`` among ``d_j <= 0.5 W``;
    * LEFT: the smallest ``d_j`` among ``0.5 W < d_j <= 1.5 W`` with ``phi_j < 0``;
    * RIGHT: the same with ``phi_j > 0``;
    * a slot with no candidate is empty (index -1, the paper's ``(F, P) = (0, 0)``).

    Points that are masked out or non-finite are ignored; a lane without a valid point is
    never selected. Ties are broken towards the lower lane index.

    Args:
        centerlines: (B, L, P, 2) perceived lane centerlines, metres.
        ego_xy: (B, 2) ego position; default the origin (an ego-centred frame).
        ego_heading: (B,) ego heading in radians; default 0 (x forward).
        lane_width: the standard lane width ``W`` in metres, a float or (B,).
        lane_mask: (B, L) bool, True for real (unpadded) lanes.
        point_mask: (B, L, P) bool, True for valid points.
        max_heading_diff: opt-in, radians. Skip lanes whose direction at ``p*_j``
            (central difference of the neighbouring valid points) differs from the ego
            heading by more than this angle, so oncoming or crossing lanes at junctions
            cannot be taken as LEFT/RIGHT. A lane with a single valid point has no
            direction and is not rejected. ``None`` (paper): no check. In ``[0, pi]``: a
            larger value (``45``: degrees, not radians) raises ValueError.

    Returns:
        :class:`RelevantLanes`, slots ``(CURRENT, LEFT, RIGHT)``; ``points`` in the
        computation dtype (float32 for half-precision inputs).

    Shape:
        - centerlines: (B, L, P, 2); ego_xy: (B, 2); ego_heading: (B,)
        - lane_mask: (B, L); point_mask: (B, L, P)
        - output index/valid/distance: (B, 3); points: (B, 3, P, 2); point_mask: (B, 3, P)

    Example:
        >>> import torch
        >>> xs = torch.linspace(-10.0, 40.0, 20)
        >>> road = torch.stack([torch.stack([xs, torch.full_like(xs, y)], -1)
        ...                     for y in (0.0, 3.5, -3.5)])[None]   # (1, 3, 20, 2)
        >>> filter_relevant_lanes(road).index
        tensor([[0, 1, 2]])
    """
    return _filter_relevant_lanes(
        centerlines, ego_xy, ego_heading, lane_mask, point_mask, lane_width, max_heading_diff
    )


def _check_filter_inputs(
    centerlines: Tensor,
    ego_xy: Tensor | None,
    ego_heading: Tensor | None,
    lane_mask: Tensor | None,
    point_mask: Tensor | None,
) -> None:
    dims = Dims()
    dims.check("centerlines", centerlines, "B L P 2", kind="float")
    dims.optional("ego_xy", ego_xy, "B 2", kind="float")
    dims.optional("ego_heading", ego_heading, "B", kind="float")
    dims.optional("lane_mask", lane_mask, "B L", kind="bool")
    dims.optional("point_mask", point_mask, "B L P", kind="bool")
    check_same_device(
        "centerlines", centerlines, ego_xy=ego_xy, ego_heading=ego_heading,
        lane_mask=lane_mask, point_mask=point_mask,
    )  # fmt: skip


def _filter_relevant_lanes(
    centerlines: Tensor,
    ego_xy: Tensor | None,
    ego_heading: Tensor | None,
    lane_mask: Tensor | None,
    point_mask: Tensor | None,
    lane_width: float | Tensor,
    max_heading_diff: float | None,
) -> RelevantLanes:
    """:func:`filter_relevant_lanes` with positional arguments (the eager kernel)."""
    _check_filter_inputs(centerlines, ego_xy, ego_heading, lane_mask, point_mask)
    if max_heading_diff is not None:
        max_heading_diff = check_number("max_heading_diff", max_heading_diff)
        if max_heading_diff > math.pi:  # every difference is <= pi: a value in degrees
            value = max_heading_diff
            raise ValueError(
                f"`max_heading_diff` is an angle in radians in [0, pi], got {value} "
                f"(degrees? math.radians({value}) = {math.radians(value):.4f})"
            )
    batch, _, num_points, _ = centerlines.shape
    dtype = compute_dtype(centerlines, ego_xy, ego_heading)
    dev = centerlines.device
    pts = centerlines.to(dtype)
    width = _as_batch_param("lane_width", lane_width, batch, pts, positive=True)
    if ego_xy is None:
        ego = torch.zeros(batch, 2, dtype=dtype, device=dev)
    else:
        ego = torch.nan_to_num(ego_xy.to(dtype))
    heading = (
        torch.zeros(batch, dtype=dtype, device=dev)
        if ego_heading is None
        else torch.nan_to_num(ego_heading.to(dtype))
    )

    cos_h, sin_h = torch.cos(heading), torch.sin(heading)
    half_w = 0.5 * width
    candidate = None
    if max_heading_diff is not None and num_points > 0:
        # The opt-in direction check needs each lane's nearest point first (``lane_nearest``).
        valid, _, arg, _ = _ops.OP["lane_nearest"](pts, point_mask, lane_mask, ego)
        candidate = _heading_ok(pts, valid, arg, heading, float(max_heading_diff))
    # One pass over the (B, L, P) points: nearest valid point per lane, the slot rule and
    # the gather of the chosen lanes (the ``lane_slots`` op); labels, so no gradient.
    index, slot_valid, slot_d2, slot_pts, slot_pmask = _ops.OP["lane_slots"](
        pts.detach(), point_mask, lane_mask, candidate, ego, cos_h, sin_h, half_w
    )
    if _diagnostics.lanes_due():  # the points' validity only when the check runs
        valid = _ops.OP["lane_nearest"](pts, point_mask, lane_mask, ego)[0]
        _diagnostics.check_lanes(pts, valid, ego, heading, width, slot_valid[:, 0])
    return RelevantLanes(index, slot_valid, slot_d2.sqrt(), slot_pts, slot_pmask)


def _heading_ok(
    pts: Tensor, valid: Tensor, arg: Tensor, heading: Tensor, max_diff: float
) -> Tensor:
    """(B, L) True where the lane direction at its nearest point is within ``max_diff``."""
    num_points = pts.shape[2]
    idx = torch.arange(num_points, device=pts.device)
    # Nearest valid neighbour before/after the argmin point (or the point itself).
    big = num_points
    after = torch.where(valid & (idx > arg.unsqueeze(-1)), idx, big).min(-1).values
    before = torch.where(valid & (idx < arg.unsqueeze(-1)), idx, -1).max(-1).values
    hi = torch.where(after < big, after, arg)
    lo = torch.where(before >= 0, before, arg)
    p_hi = pts.gather(2, hi[..., None, None].expand(*hi.shape, 1, 2)).squeeze(2)
    p_lo = pts.gather(2, lo[..., None, None].expand(*lo.shape, 1, 2)).squeeze(2)
    direction = p_hi - p_lo
    has_dir = (hi != lo) & (torch.linalg.vector_norm(direction, dim=-1) > 0)
    lane_heading = torch.atan2(direction[..., 1], direction[..., 0])
    diff = torch.remainder(lane_heading - heading[:, None] + math.pi, 2 * math.pi) - math.pi
    return ~has_dir | (diff.abs() <= max_diff)


def gather_lane_features(features: Tensor, lanes: RelevantLanes) -> Tensor:
    """Slot features from per-lane features: the paper's ``F`` of each relevant lane.

    Differentiable with respect to ``features`` (the slot selection itself is a label).

    Args:
        features: (B, L, D) features of the perceived centerlines (e.g. map queries).
        lanes: the :class:`RelevantLanes` of the same centerlines.

    Returns:
        (B, 3, D) features of the CURRENT, LEFT and RIGHT slots; zeros for empty slots.

    Raises:
        ValueError: ``features`` has fewer lanes than ``lanes`` selects from (on CPU; the
            lane indices are values, so on CUDA an index past L is a device-side assert).

    Shape:
        - features: (B, L, D)
        - output: (B, 3, D)
    """
    dims = Dims()
    dims.check("lanes.index", lanes.index, "B 3")
    dims.check("features", features, "B L D")
    check_same_device("features", features, **{"lanes.index": lanes.index})
    batch, num_lanes, feat_dim = features.shape
    if num_lanes == 0:
        return features.new_zeros(batch, NUM_SLOTS, feat_dim) + 0.0 * features.sum()
    idx = lanes.index.clamp(min=0)[..., None].expand(batch, NUM_SLOTS, feat_dim)
    try:
        picked = features.gather(1, idx)
    except (IndexError, RuntimeError) as err:  # a slot's lane index is not below L
        largest = int(lanes.index.max())  # the error path only: no host read otherwise
        raise ValueError(
            f"`lanes` selects lane {largest} but `features` has L = {num_lanes} lanes: "
            "`features` must be the (B, L, D) features of the L centerlines given to "
            f"filter_relevant_lanes, got features {tuple(features.shape)} for lanes.index "
            f"{tuple(lanes.index.shape)}"
        ) from err
    return torch.where(lanes.valid.unsqueeze(-1), picked, torch.zeros_like(picked))


# --------------------------------------------------------------------------- labels


@torch.no_grad()
def label_target_lane(
    lanes: RelevantLanes,
    gt_traj: Tensor,
    *,
    gt_mask: Tensor | None = None,
    horizon: int | None = None,
    terminal: int = 1,
) -> Tensor:
    """Target-lane label: the slot nearest to the end of the expert trajectory.

    The first ``horizon`` steps of ``gt_traj`` are kept; over the last ``terminal`` valid
    points of what is kept, each point's distance to each valid slot's polyline (its
    segments, so the label does not depend on the point spacing) is averaged, and the
    slot with the smallest average is the label. The paper matches on the first 2 s: set
    ``horizon`` to 2 s times the trajectory rate (4 at 2 Hz).

    Args:
        lanes: the :class:`RelevantLanes` of the sample.
        gt_traj: (B, T, 2) expert trajectory in the frame of the centerlines.
        gt_mask: (B, T) bool valid steps; non-finite steps are invalid too.
        horizon: number of leading steps to keep (``None``: all).
        terminal: how many of the last valid kept points are averaged (>= 1).

    Returns:
        (B,) long labels in ``{0, 1, 2}`` (:class:`LaneSlot`), ``IGNORE_INDEX`` where no
        slot is valid or no kept step is valid.

    Shape:
        - gt_traj: (B, T, 2); gt_mask: (B, T)
        - output: (B,)
    """
    dims = Dims()
    _check_lanes(lanes)
    dims.check("lanes.points", lanes.points, "B 3 P 2")
    dims.check("gt_traj", gt_traj, "B T 2", kind="float")
    dims.optional("gt_mask", gt_mask, "B T", kind="bool")
    check_same_device("gt_traj", gt_traj, **{"lanes.points": lanes.points, "gt_mask": gt_mask})
    if horizon is not None:
        check_int("horizon", horizon)
    check_int("terminal", terminal)

    dtype = compute_dtype(gt_traj, lanes.points)
    traj = gt_traj[:, :horizon].to(dtype)
    valid = _point_validity(traj, None if gt_mask is None else gt_mask[:, :horizon])
    traj = torch.where(valid.unsqueeze(-1), traj, torch.zeros_like(traj))
    # Rank from the end among valid steps: 1 for the last valid step, 2 for the one before.
    rank_from_end = valid.flip(-1).long().cumsum(-1).flip(-1)
    selected = valid & (rank_from_end <= terminal)  # (B, T')

    dist, _ = _polyline_nearest(
        traj.unsqueeze(1).expand(-1, NUM_SLOTS, -1, -1),
        lanes.points.to(dtype),
        lanes.point_mask,
        segments=True,
    )  # (B, 3, T')
    sel = selected.unsqueeze(1)
    count = sel.sum(-1)
    mean = torch.where(sel, dist, torch.zeros_like(dist)).sum(-1) / count.clamp(min=1)
    usable = lanes.valid & lanes.point_mask.any(-1) & (count > 0)
    best, label = _masked_argmin(mean, usable, dim=-1)
    return torch.where(torch.isfinite(best), label, torch.full_like(label, IGNORE_INDEX))


def inverse_frequency_weights(counts: Tensor) -> Tensor:
    """Inverse-frequency class weights ``counts.sum() / counts.clamp(min=1)``.

    With frequencies 93.1 % / 3.08 % / 3.77 % (current / left / right) this gives the
    paper's ``[1.074, 32.48, 26.5]``. A class never seen gets the weight of a class seen
    once.

    A setup-time function (once per training run): it checks the values, which reads them
    on the host (skipped while ``torch.compile`` traces it).

    Args:
        counts: (C,) non-negative, finite class counts (integer or float, not bool) with a
            positive sum.

    Returns:
        (C,) float32 weights (float64 for float64 counts).

    Raises:
        ValueError: negative or non-finite counts, or no count at all (all-zero weights
            would silently switch MTPS off).

    Shape:
        - counts: (C,)
        - output: (C,)
    """
    Dims().check("counts", counts, "C")
    if counts.dtype == torch.bool or counts.is_complex():
        raise TypeError(f"`counts` must be an integer or float tensor, got dtype {counts.dtype}")
    dtype = torch.float64 if counts.dtype == torch.float64 else torch.float32
    c = counts.detach().to(dtype)
    if not torch.compiler.is_compiling():  # a traced call cannot read values: unchecked
        _check_counts(c)
    return c.sum() / c.clamp(min=1)


def _check_counts(c: Tensor) -> None:
    """Raise unless the counts are finite, non-negative and not all zero (one host sync)."""
    finite, negative, total = torch.stack(
        [torch.isfinite(c).all().to(c.dtype), (c < 0).any().to(c.dtype), c.sum()]
    ).tolist()
    if not finite or negative:
        raise ValueError(f"`counts` must be finite and non-negative, got {c.tolist()}")
    if not total > 0:
        raise ValueError(
            "`counts` sum to 0: no label was counted, so there are no class frequencies "
            "(update the LaneClassCounter with labels first)"
        )


class LaneClassCounter(nn.Module):
    """Streaming target-lane class counts over a dataset, for inverse-frequency weights.

    A ``Module`` so the counts are buffers: they move with ``.to(device)`` and are saved
    in ``state_dict()``. Count the labels of one pass over the training set (the targets
    of the lanes your planner perceives, or of ground-truth lanes if that is what it
    is trained on), ``all_reduce()`` under ``torch.distributed``, then ``weights()``::

        counter = LaneClassCounter()
        for batch in loader:
            counter.update(label_target_lane(lanes, batch["gt"], horizon=4))
        counter.all_reduce()
        loss = MTPSLoss(class_weights=counter.weights())

    ``local_counts`` holds this rank's own labels; ``counts`` is what ``weights()`` uses:
    the sum over ranks as of the last ``all_reduce()`` plus the labels counted since
    (without torch.distributed, the same as ``local_counts``). ``all_reduce()`` always
    reduces the local counts into a fresh copy, as torchmetrics' sync does, so calling it
    again gives the same global counts.

    Args:
        num_classes: number of classes (3 lane slots).
    """

    counts: Tensor
    local_counts: Tensor

    def __init__(self, num_classes: int = NUM_SLOTS) -> None:
        super().__init__()
        self.num_classes = check_int("num_classes", num_classes)
        self.register_buffer("counts", torch.zeros(num_classes, dtype=torch.long))
        self.register_buffer("local_counts", torch.zeros(num_classes, dtype=torch.long))

    @torch.no_grad()
    def update(self, labels: Tensor) -> LaneClassCounter:
        """Add a batch of labels; values outside ``[0, num_classes)`` (IGNORE_INDEX) are skipped.

        Args:
            labels: (N,) or any-shaped integer labels.

        Returns:
            ``self``, for chaining.
        """
        check_tensor("labels", labels)
        check_index("labels", labels)
        flat = labels.reshape(-1).to(self.counts.device)
        keep = (flat >= 0) & (flat < self.num_classes)
        idx = flat.clamp(0, self.num_classes - 1)
        self.local_counts.scatter_add_(0, idx, keep.long())
        self.counts.scatter_add_(0, idx, keep.long())
        return self

    def weights(self) -> Tensor:
        """(C,) inverse-frequency weights of ``counts``; ValueError before any label."""
        return inverse_frequency_weights(self.counts)

    def frequencies(self) -> Tensor:
        """(C,) float32 class frequencies of ``counts`` (zeros before any update)."""
        c = self.counts.float()
        return c / c.sum().clamp(min=1)

    @torch.no_grad()
    def all_reduce(self, group: dist.ProcessGroup | None = None) -> LaneClassCounter:
        """Set ``counts`` to the sum of ``local_counts`` over the ranks of ``group``.

        Idempotent: a copy of the local counts is reduced, so repeated calls give the same
        global counts. A no-op (``counts`` = ``local_counts``) without torch.distributed.
        With the NCCL backend the counter must be on the rank's CUDA device.

        Returns:
            ``self``, for chaining.
        """
        total = self.local_counts.clone()
        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(total, op=dist.ReduceOp.SUM, group=group)
        self.counts.copy_(total)
        return self

    def reset(self) -> None:
        """Zero the counts."""
        self.counts.zero_()
        self.local_counts.zero_()

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        # 0.1.0 saved only ``counts`` (this rank's, unless all_reduce had run).
        if prefix + "counts" in state_dict and prefix + "local_counts" not in state_dict:
            state_dict[prefix + "local_counts"] = state_dict[prefix + "counts"].clone()
        super()._load_from_state_dict(state_dict, prefix, *args)

    def extra_repr(self) -> str:
        """Hyper-parameters shown in ``repr``."""
        return f"num_classes={self.num_classes}"


# --------------------------------------------------------------------------- STPS targets


@torch.no_grad()
def snap_to_centerline(
    traj: Tensor,
    centerline: Tensor,
    radius: float | Tensor,
    *,
    traj_mask: Tensor | None = None,
    point_mask: Tensor | None = None,
    mode: str = "point",
) -> Snapped:
    """Replace trajectory points near a centerline by the centerline (paper Eq. 12-13).

    ``mode="point"`` (paper): the nearest valid centerline *point* replaces ``traj_t``
    when it lies within ``radius``. ``mode="segment"`` (opt-in): the orthogonal
    projection onto the nearest polyline *segment* replaces it, so targets are not
    quantised to the centerline's point spacing (with 2.5 m spacing, point mode moves a
    target up to 1.25 m along the lane, which the L1 loss then teaches as a speed error).

    Points are replaced only where the trajectory step is valid (mask and finite) and the
    centerline has a valid point; elsewhere ``traj`` is returned unchanged. Snapping is
    idempotent: a snapped point lies on the centerline, at distance 0.

    Args:
        traj: (B, T, 2) trajectory, metres.
        centerline: (B, P, 2) one centerline per sample, same frame.
        radius: snapping radius ``w`` in metres, a float or (B,).
        traj_mask: (B, T) bool valid steps.
        point_mask: (B, P) bool valid centerline points; non-finite points are invalid.
        mode: ``"point"`` or ``"segment"``.

    Returns:
        :class:`Snapped` with ``points`` (B, T, 2) in the computation dtype and
        ``snapped`` (B, T) bool.

    Shape:
        - traj: (B, T, 2); centerline: (B, P, 2)
        - traj_mask: (B, T); point_mask: (B, P)
        - output points: (B, T, 2); snapped: (B, T)
    """
    dims = Dims()
    dims.check("traj", traj, "B T 2")
    dims.check("centerline", centerline, "B P 2")
    check_floating("traj", traj)
    check_floating("centerline", centerline)
    dims.optional("traj_mask", traj_mask, "B T", kind="bool")
    dims.optional("point_mask", point_mask, "B P", kind="bool")
    check_same_device(
        "traj", traj, centerline=centerline, traj_mask=traj_mask, point_mask=point_mask
    )
    if mode not in ("point", "segment"):
        raise ValueError(f"`mode` must be 'point' or 'segment', got {mode!r}")
    dtype = compute_dtype(traj, centerline)
    xy = traj.to(dtype)
    batch = xy.shape[0]
    rad = _as_batch_param("radius", radius, batch, xy, positive=False)

    line = centerline.to(dtype)
    line_valid = _point_validity(line, point_mask)
    line = torch.where(line_valid.unsqueeze(-1), line, torch.zeros_like(line))
    step_valid = _point_validity(xy, traj_mask)
    query = torch.where(step_valid.unsqueeze(-1), xy, torch.zeros_like(xy))

    best, nearest = _polyline_nearest(query, line, line_valid, segments=mode == "segment")
    snapped = step_valid & (best <= rad[:, None])
    return Snapped(torch.where(snapped.unsqueeze(-1), nearest, xy), snapped)


@torch.no_grad()
def stps_targets(
    lanes: RelevantLanes,
    target_lane: Tensor,
    gt_traj: Tensor,
    radius: float | Tensor,
    *,
    gt_mask: Tensor | None = None,
    mode: str = "point",
) -> Snapped:
    """STPS regression target: the expert trajectory snapped onto the target slot's lane.

    Samples labelled ``IGNORE_INDEX`` (no usable lane) keep the expert trajectory.

    Args:
        lanes: the :class:`RelevantLanes` of the sample.
        target_lane: (B,) long slot labels (:func:`label_target_lane`).
        gt_traj: (B, T, 2) expert trajectory.
        radius: snapping radius in metres, a float or (B,).
        gt_mask: (B, T) bool valid steps.
        mode: ``"point"`` (paper) or ``"segment"``, see :func:`snap_to_centerline`.

    Returns:
        :class:`Snapped` (B, T, 2) target and (B, T) snapped mask.

    Shape:
        - target_lane: (B,); gt_traj: (B, T, 2); gt_mask: (B, T)
        - output points: (B, T, 2); snapped: (B, T)
    """
    dims = Dims()
    _check_lanes(lanes)
    dims.check("lanes.points", lanes.points, "B 3 P 2")
    dims.check("target_lane", target_lane, "B", kind="index")
    check_same_device("lanes.points", lanes.points, target_lane=target_lane)
    batch, _, num_points, _ = lanes.points.shape
    known = (target_lane >= 0) & (target_lane < NUM_SLOTS)
    slot = target_lane.clamp(0, NUM_SLOTS - 1)
    line = lanes.points.gather(1, slot[:, None, None, None].expand(batch, 1, num_points, 2))
    line_mask = lanes.point_mask.gather(1, slot[:, None, None].expand(batch, 1, num_points))
    return snap_to_centerline(
        gt_traj,
        line.squeeze(1),
        radius,
        traj_mask=gt_mask,
        point_mask=line_mask.squeeze(1) & known.unsqueeze(-1),
        mode=mode,
    )


# pdoc resolves the generated ``__new__``'s string annotations in the module it names;
# namedtuple names a synthetic one, where ``Tensor`` is undefined.
for _cls in (RelevantLanes, Snapped):
    _cls.__new__.__module__ = __name__
