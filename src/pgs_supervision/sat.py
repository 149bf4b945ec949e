r"""Oriented boxes and the separating axis theorem (SAT), batched.

Box format: ``(..., 5) = (x, y, length, width, heading)`` in metres and radians
(counter-clockwise from +x); ``length`` is measured along the heading, ``width`` across it.
Corners come counter-clockwise starting at the front-left corner::

                 left (+y when heading = 0)
                  ^
     1 rear-left  |                  0 front-left
        +---------|------------------+
        |         |                  |   ^
        |         c ---------------> |   | width
        |              heading       |   v
        +----------------------------+
     2 rear-right                    3 front-right
        <---------- length ---------->

Example: the box ``(0, 0, 4, 2, 0)`` (4 m long, 2 m wide, facing +x) has the corners
``[[2, 1], [-2, 1], [-2, -1], [2, -1]]``; the box ``(10, 5, 4, 2, pi / 2)`` has
``[[9, 7], [9, 3], [11, 3], [11, 7]]``.

Signed separation (``sat_separation``, ``box_separation``): the largest interval gap of the
two shapes' projections over the unit edge normals of both shapes. ``> 0``: separated, and
the value is a lower bound of their Euclidean distance; ``<= 0``: overlapping, and
``-value`` is the penetration depth (the length of the minimum translation that separates
them). ``*_overlap`` is ``separation <= 0``: touching counts as overlapping, as in
``shapely.intersects``.

Kernels: ``box_separation`` (with its gradient), ``box_overlap`` and the NTPS step mask
are torch ops (``torch.ops.pgs_supervision.*``, see ``pgs_supervision._ops``) with a fast
kernel per device: C on CPU for float32 (built when the package is installed; any
broadcast or strided layout runs without copies), Triton on CUDA; elsewhere, and with
``PGS_KERNELS=reference``, a chunked eager reference. All give the same masks and
separations (to ~1e-6 relative to the scene's extent) for every finite heading, and NaN
where the reference gives NaN. Polygons (``sat_separation``, ``sat_overlap``) are ops too:
C on CPU for float32 polygons of up to 16 vertices, the reference elsewhere, and the
gradient of ``sat_separation`` by autograd of the reference, in blocks, so memory stays
linear in the number of pairs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from . import _ops
from ._reference import last_valid_step, step_offsets
from ._validation import (
    NUMBERS,
    Dims,
    broadcast_shapes,
    check_floating,
    check_same_device,
    compute_dtype,
)

__all__ = [
    "FirstCollision",
    "box_corners",
    "box_overlap",
    "box_separation",
    "first_collision",
    "sat_overlap",
    "sat_separation",
    "trajectory_boxes",
    "trajectory_headings",
]


# --------------------------------------------------------------------------- validation


def _check_boxes(dims: Dims, name: str, boxes: object) -> Tensor:
    x = dims.check(name, boxes, "... 5")
    check_floating(name, x)
    return x


def _broadcast(name_a: str, a_shape: torch.Size, name_b: str, b_shape: torch.Size) -> torch.Size:
    try:
        return broadcast_shapes(a_shape, b_shape)
    except RuntimeError:
        raise ValueError(
            f"leading dimensions of `{name_a}` {tuple(a_shape)} and `{name_b}` "
            f"{tuple(b_shape)} do not broadcast"
        ) from None


# --------------------------------------------------------------------------- boxes


def box_corners(boxes: Tensor) -> Tensor:
    """Corners of oriented boxes, counter-clockwise from front-left.

    Args:
        boxes: ``(x, y, length, width, heading)`` boxes, metres and radians.

    Returns:
        Corners front-left, rear-left, rear-right, front-right (see the module diagram),
        in the compute dtype (float16/bfloat16 give float32).

    Shape:
        boxes: (..., 5) -> (..., 4, 2).
    """
    boxes = _check_boxes(Dims(), "boxes", boxes)
    boxes = boxes.to(compute_dtype(boxes))
    x, y, length, width, heading = boxes.unbind(-1)
    c, s = torch.cos(heading), torch.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    fx, fy = hl * c, hl * s  # centre -> front
    lx, ly = -hw * s, hw * c  # centre -> left side
    cx = torch.stack([x + fx + lx, x - fx + lx, x - fx - lx, x + fx - lx], dim=-1)
    cy = torch.stack([y + fy + ly, y - fy + ly, y - fy - ly, y + fy - ly], dim=-1)
    return torch.stack([cx, cy], dim=-1)


# --------------------------------------------------------------------------- polygons


_COMPUTE_DTYPES = (torch.float32, torch.float64)


def _prepare_boxes(boxes_a: Tensor, boxes_b: Tensor) -> tuple[Tensor, Tensor, torch.Size]:
    if (  # the common call, which passes every check below unchanged: one shape, one dtype
        isinstance(boxes_a, Tensor)
        and isinstance(boxes_b, Tensor)
        and boxes_a.dtype in _COMPUTE_DTYPES
        and boxes_b.dtype is boxes_a.dtype
        and boxes_a.shape == boxes_b.shape
        and boxes_a.ndim
        and boxes_a.shape[-1] == 5
        and boxes_a.device == boxes_b.device
        and not torch.compiler.is_compiling()
    ):
        return boxes_a, boxes_b, boxes_a.shape[:-1]
    dims = Dims()
    _check_boxes(dims, "boxes_a", boxes_a)
    _check_boxes(dims, "boxes_b", boxes_b)
    check_same_device("boxes_a", boxes_a, boxes_b=boxes_b)
    batch = _broadcast("boxes_a", boxes_a.shape[:-1], "boxes_b", boxes_b.shape[:-1])
    dtype = compute_dtype(boxes_a, boxes_b)
    return boxes_a.to(dtype), boxes_b.to(dtype), batch


def box_separation(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """Signed SAT separation of two sets of oriented boxes (closed form, 2 + 2 axes).

    The half-extent of box b on a unit axis u is ``l_b/2 |u . dir_b| + w_b/2 |u . n_b|``,
    so no corner is formed. Zero length or width boxes behave as segments (or points).
    Lengths and widths are expected non-negative (not checked: that would need a sync).

    Args:
        boxes_a: ``(x, y, length, width, heading)`` boxes.
        boxes_b: boxes, broadcast against ``boxes_a`` over the leading dims.

    Returns:
        The largest interval gap over the four box axes: ``> 0`` separated (a lower bound
        of the distance, metres), ``<= 0`` overlapping with ``-value`` the penetration
        depth. Differentiable with respect to every box parameter (finite gradients
        everywhere). float16/bfloat16 are computed and returned in float32.

    Shape:
        boxes_a: (..., 5), boxes_b: (..., 5) -> broadcast(...).
    """
    a, b, _ = _prepare_boxes(boxes_a, boxes_b)
    out: Tensor = _ops.OP["box_separation"](a, b)
    return out


def box_overlap(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """Whether oriented boxes overlap: ``box_separation(...) <= 0`` (touching overlaps).

    Args:
        boxes_a: ``(x, y, length, width, heading)`` boxes.
        boxes_b: boxes, broadcast against ``boxes_a`` over the leading dims.

    Returns:
        Bool tensor, True where the boxes intersect (as ``shapely.intersects``); computed
        without gradient.

    Shape:
        boxes_a: (..., 5), boxes_b: (..., 5) -> broadcast(...).
    """
    a, b, _ = _prepare_boxes(boxes_a, boxes_b)
    out: Tensor = _ops.OP["box_overlap"](a.detach(), b.detach())
    return out


def _prepare_polygons(poly_a: Tensor, poly_b: Tensor) -> tuple[Tensor, Tensor, torch.Size]:
    dims = Dims()
    dims.check("poly_a", poly_a, "... N 2")
    dims.check("poly_b", poly_b, "... M 2")
    for name, p in (("poly_a", poly_a), ("poly_b", poly_b)):
        check_floating(name, p)
        if p.shape[-2] == 0:
            raise ValueError(f"`{name}` must have at least one vertex, got {tuple(p.shape)}")
    check_same_device("poly_a", poly_a, poly_b=poly_b)
    batch = _broadcast("poly_a", poly_a.shape[:-2], "poly_b", poly_b.shape[:-2])
    dtype = compute_dtype(poly_a, poly_b)
    return poly_a.to(dtype), poly_b.to(dtype), batch


def sat_separation(poly_a: Tensor, poly_b: Tensor) -> Tensor:
    """Signed SAT separation of convex polygons (any vertex count, either winding).

    Args:
        poly_a: convex polygons, vertices in order (clockwise or counter-clockwise);
            repeated vertices (zero-length edges) are ignored, so points (N = 1) and
            segments (N = 2) are accepted.
        poly_b: convex polygons, broadcast against ``poly_a`` over the leading dims.

    Returns:
        The largest interval gap over the unit edge normals of both polygons: ``> 0``
        separated (a lower bound of the distance), ``<= 0`` overlapping with ``-value`` the
        penetration depth. Differentiable with respect to every vertex (finite gradients).
        Centres are made relative to ``poly_a``'s vertex mean before projecting.

    Note:
        Non-convex polygons are undefined input: projections of a concave polygon are
        those of its convex hull and the hull's bridging edges give no axis, so a box
        inside an L-shape's notch reads as overlapping, and shapes whose hulls are apart
        can too. Convexity is not checked (that would need a data-dependent test, i.e. a
        host sync); split concave shapes into convex parts and take the minimum.

    Shape:
        poly_a: (..., N, 2), poly_b: (..., M, 2) -> broadcast(...).
    """
    a, b, _ = _prepare_polygons(poly_a, poly_b)
    out: Tensor = _ops.OP["poly_separation"](a, b)
    return out


def sat_overlap(poly_a: Tensor, poly_b: Tensor) -> Tensor:
    """Whether convex polygons overlap: ``sat_separation(...) <= 0`` (touching overlaps).

    Args:
        poly_a: convex polygons (see :func:`sat_separation`).
        poly_b: convex polygons, broadcast against ``poly_a`` over the leading dims.

    Returns:
        Bool tensor, True where the polygons intersect; computed without gradient.

    Shape:
        poly_a: (..., N, 2), poly_b: (..., M, 2) -> broadcast(...).
    """
    a, b, _ = _prepare_polygons(poly_a, poly_b)
    out: Tensor = _ops.OP["poly_overlap"](a.detach(), b.detach())
    return out


# --------------------------------------------------------------------------- trajectories

#: Default ``min_step``: 5 cm. Planners emit waypoints every 0.1-0.5 s, so this is a speed
#: of 0.1-0.5 m/s; below it, centimetre regression/tracking jitter dominates the offset
#: (1 cm of noise on a 5 cm step already tilts the heading by ~11 degrees), and a parked
#: or creeping car should keep its yaw.
_DEFAULT_MIN_STEP = 0.05


def trajectory_headings(
    traj: Tensor,
    start_xy: Tensor,
    start_heading: Tensor,
    *,
    min_step: float = _DEFAULT_MIN_STEP,
) -> Tensor:
    """Heading of every step of a trajectory from its offset to the previous point.

    The first step's offset is taken from ``start_xy``. Offsets shorter than ``min_step``
    (or non-finite) keep the previous heading, starting from ``start_heading``, so a
    stationary car keeps its yaw (a forward fill through ``cummax``, no loop over T).
    Reversing gives the heading of the motion (a car backing up is seen turned around).

    Args:
        traj: future positions, metres.
        start_xy: position before the first step (e.g. the current position).
        start_heading: current heading, radians.
        min_step: shortest offset (metres) that defines a heading; default 5 cm.

    Returns:
        Headings in radians, in ``(-pi, pi]`` where computed from offsets, in the compute
        dtype. Differentiable with respect to ``traj``, ``start_xy`` and
        ``start_heading`` (finite gradients).

    Shape:
        traj: (..., T, 2), start_xy: (..., 2), start_heading: (...) -> (..., T), leading
        dims broadcast.
    """
    dims = Dims()
    dims.check("traj", traj, "... T 2")
    dims.check("start_xy", start_xy, "... 2")
    if not isinstance(start_heading, Tensor):
        raise TypeError(
            f"`start_heading` must be a torch.Tensor, got {type(start_heading).__name__}"
        )
    for name, t in (("traj", traj), ("start_xy", start_xy), ("start_heading", start_heading)):
        check_floating(name, t)
    check_same_device("traj", traj, start_xy=start_xy, start_heading=start_heading)
    if not (isinstance(min_step, NUMBERS) and not isinstance(min_step, bool) and min_step >= 0):
        raise ValueError(f"`min_step` must be a non-negative number, got {min_step!r}")
    batch = _broadcast("traj", traj.shape[:-2], "start_xy", start_xy.shape[:-1])
    batch = _broadcast("traj", batch, "start_heading", start_heading.shape)
    dtype = compute_dtype(traj, start_xy, start_heading)
    steps = traj.shape[-2]
    traj = traj.to(dtype).expand(*batch, steps, 2)
    start_xy = start_xy.to(dtype).expand(*batch, 2)
    start_heading = start_heading.to(dtype).expand(batch)
    ox, oy, _, valid = step_offsets(
        traj[..., 0], traj[..., 1], start_xy[..., 0], start_xy[..., 1], min_step
    )
    raw = torch.atan2(torch.where(valid, oy, 0.0), torch.where(valid, ox, 1.0))
    candidates = torch.cat([start_heading.unsqueeze(-1), raw], dim=-1)  # (..., T + 1)
    return torch.gather(candidates, -1, last_valid_step(valid))


def _trajectory_overlap(
    ax: Tensor,
    ay: Tensor,
    ex: Tensor,
    ey: Tensor,
    a_start: Tensor,
    e_start: Tensor,
    a_size: Tensor,
    e_size: Tensor,
) -> Tensor:
    """Step-wise overlap of the ego's and the agents' trajectory boxes, time-major (NTPS).

    The ``pgs_supervision::trajectory_overlap`` op (one C or Triton pass; the rules are
    those of ``_reference.trajectory_overlap``) with the default ``min_step``.

    Shape:
        ax, ay: (T, B, M, A); ex, ey: (T, B); a_start: (3, B, M, A); e_start: (3, B);
        a_size: (2, B, A); e_size: (2, B) -> (T, B, M, A) bool.
    """
    out: Tensor = _ops.OP["trajectory_overlap"](
        ax, ay, ex, ey, a_start, e_start, a_size, e_size, _DEFAULT_MIN_STEP
    )
    return out


def trajectory_boxes(
    traj: Tensor,
    size: Tensor,
    start_xy: Tensor,
    start_heading: Tensor,
    *,
    min_step: float = _DEFAULT_MIN_STEP,
) -> Tensor:
    """Oriented boxes along a trajectory, headings from :func:`trajectory_headings`.

    Args:
        traj: future positions (box centres), metres.
        size: ``(length, width)`` of the object, metres.
        start_xy: position before the first step.
        start_heading: current heading, radians.
        min_step: shortest offset (metres) that defines a heading.

    Returns:
        ``(x, y, length, width, heading)`` boxes per step, in the compute dtype.

    Shape:
        traj: (..., T, 2), size: (..., 2), start_xy: (..., 2), start_heading: (...)
        -> (..., T, 5), leading dims broadcast.
    """
    Dims().check("size", size, "... 2")
    check_floating("size", size)
    check_same_device("traj", traj, size=size)
    heading = trajectory_headings(traj, start_xy, start_heading, min_step=min_step)
    batch = _broadcast("traj", heading.shape[:-1], "size", size.shape[:-1])
    steps = traj.shape[-2]
    xy = traj.to(heading.dtype).expand(*batch, steps, 2)
    wl = size.to(heading.dtype).unsqueeze(-2).expand(*batch, steps, 2)
    return torch.cat([xy, wl, heading.expand(*batch, steps).unsqueeze(-1)], dim=-1)


# --------------------------------------------------------------------------- trajectory sets


class FirstCollision(NamedTuple):
    """The first collision of each candidate trajectory (see :func:`first_collision`).

    Attributes:
        step: (..., N) long, the first step at which the candidate's box overlaps any
            agent's box; ``-1`` if it never does.
        agent: (..., N) long, the lowest index of the agents overlapping it at ``step``;
            ``-1`` if it never collides.
    """

    step: Tensor
    agent: Tensor


# pdoc resolves the generated ``__new__``'s string annotations in the module it names;
# namedtuple names a synthetic one, where ``Tensor`` is undefined.
FirstCollision.__new__.__module__ = __name__


def _flat_batch(x: Tensor, lead: torch.Size, tail: int) -> Tensor:
    """``x`` broadcast to ``(*lead, *x.shape[-tail:])`` with the leading dims folded into one.

    An operand shared by the whole batch stays one block (a stride-0 view, not copied).
    """
    inner = x.shape[x.dim() - tail :]
    size = math.prod(lead)
    if math.prod(x.shape[: x.dim() - tail]) == 1:
        return x.reshape(1, *inner).expand(size, *inner)
    return x.expand(*lead, *inner).reshape(size, *inner)


def first_collision(
    ego_boxes: Tensor,
    agent_boxes: Tensor,
    *,
    ego_mask: Tensor | None = None,
    agent_mask: Tensor | None = None,
) -> FirstCollision:
    """First collision of each of N candidate ego trajectories with A agent forecasts.

    Scores a trajectory set (a planner's vocabulary of candidates, sampled rollouts, the
    modes of a multi-modal head) against the agents' predicted boxes, step by step. The
    result is exactly the reduction of the broadcast overlap mask::

        hit = box_overlap(ego_boxes[..., :, None, :, :], agent_boxes[..., None, :, :, :])
        hit &= ego_mask[..., :, None, :] & agent_mask[..., None, :, :]   # (..., N, A, T)
        step = first t with hit[..., n, :, t].any(), agent = first a with hit[..., n, a, step]

    (touching boxes collide, boxes with a NaN field never do), but the (N, A, T) mask is
    not formed: on CPU (float32) one C pass computes each box's axes once, skips the
    steps where the bounding circles of the candidate and of every agent are apart (a
    test with a safety margin, so it never skips a colliding or touching pair) and stops
    each candidate at its first collision; elsewhere the boxes go through
    :func:`box_overlap` in blocks of candidates. Computed without gradient.

    Args:
        ego_boxes: ``(x, y, length, width, heading)`` boxes of every candidate at every
            step (e.g. from :func:`trajectory_boxes`), metres and radians.
        agent_boxes: the agents' boxes at the same steps.
        ego_mask: True where a candidate's step is valid (padding: False); invalid steps
            never collide. ``None``: all valid.
        agent_mask: True where an agent (``(..., A)``) or an agent's step
            (``(..., A, T)``) is valid, with as many leading dims as ``agent_boxes``
            (size 1 broadcasts). ``None``: all valid.

    Returns:
        :class:`FirstCollision` ``(step, agent)``, long tensors, ``-1`` where a candidate
        never collides.

    Shape:
        ego_boxes: (..., N, T, 5), agent_boxes: (..., A, T, 5), ego_mask: (..., N, T),
        agent_mask: (..., A, T) or (..., A) -> step, agent: (..., N), leading dims
        broadcast.

    Example:
        >>> ego = torch.tensor([[[0.0, 0.0, 4.0, 2.0, 0.0], [5.0, 0.0, 4.0, 2.0, 0.0]]])
        >>> agent = torch.tensor([[[20.0, 0.0, 4.0, 2.0, 0.0], [9.0, 0.0, 4.0, 2.0, 0.0]]])
        >>> first_collision(ego, agent)  # the candidate's step 1 touches agent 0
        FirstCollision(step=tensor([1]), agent=tensor([0]))
    """
    dims = Dims()
    dims.check("ego_boxes", ego_boxes, "... N T 5", kind="float")
    dims.check("agent_boxes", agent_boxes, "... A T 5", kind="float")
    dims.optional("ego_mask", ego_mask, "... N T", kind="bool")
    if agent_mask is not None:
        rank = agent_boxes.dim() - 1
        if isinstance(agent_mask, Tensor) and agent_mask.dim() == rank - 1:
            dims.check("agent_mask", agent_mask, "... A", kind="bool")
            agent_mask = agent_mask.unsqueeze(-1).expand(*agent_mask.shape, agent_boxes.shape[-2])
        elif isinstance(agent_mask, Tensor) and agent_mask.dim() != rank:
            dots = "".join(f"{n}, " for n in agent_boxes.shape[:-3])
            raise ValueError(
                f"`agent_mask` must have shape ({dots}A, T) or ({dots}A) with A, T = "
                f"{tuple(agent_boxes.shape[-3:-1])}, got {tuple(agent_mask.shape)}"
            )
        dims.check("agent_mask", agent_mask, "... A T", kind="bool")
    check_same_device(
        "ego_boxes", ego_boxes, agent_boxes=agent_boxes, ego_mask=ego_mask, agent_mask=agent_mask
    )
    lead = _broadcast("ego_boxes", ego_boxes.shape[:-3], "agent_boxes", agent_boxes.shape[:-3])
    if ego_mask is not None:
        lead = _broadcast("ego_boxes", lead, "ego_mask", ego_mask.shape[:-2])
    if agent_mask is not None:
        lead = _broadcast("ego_boxes", lead, "agent_mask", agent_mask.shape[:-2])
    dtype = compute_dtype(ego_boxes, agent_boxes)
    ego = _flat_batch(ego_boxes.detach().to(dtype), lead, 3)
    agents = _flat_batch(agent_boxes.detach().to(dtype), lead, 3)
    em = None if ego_mask is None else _flat_batch(ego_mask, lead, 2)
    am = None if agent_mask is None else _flat_batch(agent_mask, lead, 2)
    step, agent = _ops.OP["first_collision"](ego, agents, em, am)
    shape = (*lead, ego_boxes.shape[-3])
    return FirstCollision(step.view(shape), agent.view(shape))
