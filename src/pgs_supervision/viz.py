"""Bird's-eye plots of a PGS scene: lanes, slots, target lane, trajectories, boxes.

matplotlib is optional (``pip install 'pgs-supervision[viz]'``); it is imported inside the
functions, never at package import. Plots are drawn on a plain ``Figure`` with the Agg
canvas, so they work headless (no display, no pyplot state).

Orientation: the library frame's **x (forward) is drawn upwards** and **y (left) is drawn
to the left** (the horizontal axis shows -y), so the picture is what a driver sees from
above, with left on the left::

            x forward
               ^
               |
     left  <---+--->  right      (horizontal axis: -y)
              ego
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from ._validation import check_choice
from .losses import _default_start
from .sat import box_corners, box_overlap, trajectory_boxes
from .targets import IGNORE_INDEX, RelevantLanes, Snapped

if TYPE_CHECKING:  # pragma: no cover - typing only
    from matplotlib.axes import Axes

__all__ = [
    "draw_agents",
    "draw_ego",
    "draw_expert",
    "draw_lanes",
    "draw_slots",
    "ego_boxes",
    "finish_axes",
    "plot_scene",
    "save_scene_png",
]

SLOT_NAMES = ("CURRENT", "LEFT", "RIGHT")
SLOT_COLORS = ("tab:blue", "tab:green", "tab:orange")
_PERCEIVED = "#b0b0b0"
_EGO = "tab:purple"
_AGENT = "tab:gray"
_COLLISION = "tab:red"


def _require_matplotlib() -> Any:
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - exercised only without matplotlib
        raise ImportError(
            "pgs_supervision.viz needs matplotlib; install the `viz` extra: "
            "pip install 'pgs-supervision[viz]'"
        ) from exc
    return matplotlib


def _np(x: Any) -> np.ndarray | None:
    """A CPU float64 numpy copy of a tensor/array (detached); None stays None."""
    if x is None:
        return None
    if isinstance(x, Tensor):
        x = x.detach()
        return (x.double() if x.is_floating_point() else x).cpu().numpy()
    return np.asarray(x)


def _pick(x: Any, sample: int, name: str) -> np.ndarray | None:
    a = _np(x)
    if a is None:
        return None
    if a.ndim == 0 or not -a.shape[0] <= sample < a.shape[0]:
        raise ValueError(
            f"`sample` = {sample} is out of range for `{name}` of shape {tuple(a.shape)}"
        )
    return a[sample]


def _draw(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Library-frame points to plot coordinates: (horizontal, vertical) = (-y, x)."""
    return -xy[..., 1], xy[..., 0]


def _t(a: Any) -> Tensor:
    return torch.tensor(np.asarray(a, dtype=np.float64))  # a copy: inputs may be read-only


def _boxes(traj: np.ndarray, size: np.ndarray, start_xy: Any, start_heading: Any) -> np.ndarray:
    """(..., T, 5) boxes along ``traj``: the loss's rule (:func:`sat.trajectory_boxes`).

    Headings come from :func:`pgs_supervision.sat.trajectory_headings` with its
    ``min_step`` default, so the picture shows the boxes NTPS tests.
    """
    out = trajectory_boxes(_t(traj), _t(size), _t(start_xy), _t(start_heading))
    return out.numpy().reshape(*traj.shape[:-1], 5)


def _corners(boxes: np.ndarray) -> np.ndarray:
    """(..., 5) boxes (x, y, length, width, heading) to (..., 4, 2) corners (CCW from FL)."""
    return box_corners(_t(boxes)).numpy()


def _implicit_start(traj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start point/heading of agent trajectories (..., T, 2) without a given start.

    The rule of :func:`pgs_supervision.ntps_loss`: extrapolated backwards from the first
    offset, heading along it.
    """
    x = torch.as_tensor(np.moveaxis(traj[..., 0], -1, 0))
    y = torch.as_tensor(np.moveaxis(traj[..., 1], -1, 0))
    sx, sy, h = _default_start(x, y)
    return np.stack([sx.numpy(), sy.numpy()], axis=-1), h.numpy()


def _size_pair(size: Any) -> np.ndarray | None:
    if size is None:
        return None
    a = np.asarray(_np(size), dtype=np.float64).reshape(-1)
    if a.shape != (2,):
        raise ValueError(f"`ego_size` must be (length, width), got shape {tuple(a.shape)}")
    return a


def _new_axes() -> tuple[Any, Axes]:
    """A headless Figure (Agg canvas, no pyplot) with one Axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 8), dpi=100)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)


def _add_polygon(ax: Axes, corners: np.ndarray, **kwargs: Any) -> None:
    from matplotlib.patches import Polygon

    hx, vy = _draw(corners)
    ax.add_patch(Polygon(np.stack([hx, vy], axis=-1), closed=True, **kwargs))


# --------------------------------------------------------------------------- layers


def draw_lanes(
    ax: Axes,
    centerlines: Tensor | np.ndarray,
    *,
    lane_mask: Tensor | np.ndarray | None = None,
    point_mask: Tensor | np.ndarray | None = None,
    sample: int = 0,
) -> None:
    """Draw the perceived centerlines of one sample (light grey).

    Args:
        ax: matplotlib Axes.
        centerlines: (B, L, P, 2) centerlines, library frame, metres.
        lane_mask: (B, L) valid lanes.
        point_mask: (B, L, P) valid points.
        sample: which batch element to draw.
    """
    cl = _pick(centerlines, sample, "centerlines")
    if cl is None or cl.ndim != 3 or cl.shape[-1] != 2:
        shape = tuple(np.asarray(_np(centerlines)).shape)
        raise ValueError(f"`centerlines` must have shape (B, L, P, 2), got {shape}")
    lm = _pick(lane_mask, sample, "lane_mask")
    pm = _pick(point_mask, sample, "point_mask")
    valid = np.isfinite(cl).all(axis=-1)
    if pm is not None:
        valid &= pm.astype(bool)
    if lm is not None:
        valid &= lm.astype(bool)[:, None]
    label: str | None = "perceived centerlines"
    for j in range(cl.shape[0]):  # plotting: per-lane artists
        if valid[j].any():
            hx, vy = _draw(cl[j][valid[j]])
            ax.plot(hx, vy, color=_PERCEIVED, lw=1.0, zorder=1, label=label)
            label = None


def _target(target_lane: Tensor | np.ndarray | None, sample: int) -> int | None:
    t = _pick(target_lane, sample, "target_lane")
    return None if t is None else int(t)


def draw_slots(
    ax: Axes,
    lanes: RelevantLanes,
    *,
    target_lane: Tensor | np.ndarray | None = None,
    sample: int = 0,
) -> None:
    """Draw the CURRENT / LEFT / RIGHT slots (blue / green / orange), the target thick.

    Args:
        ax: matplotlib Axes.
        lanes: :class:`pgs_supervision.RelevantLanes` of the scene.
        target_lane: (B,) target slot, or IGNORE_INDEX.
        sample: which batch element to draw.
    """
    tgt = _target(target_lane, sample)
    valid = _pick(lanes.valid, sample, "lanes.valid")
    pts = _pick(lanes.points, sample, "lanes.points")
    pmask = _pick(lanes.point_mask, sample, "lanes.point_mask")
    assert valid is not None
    assert pts is not None
    assert pmask is not None
    for s in range(len(SLOT_NAMES)):
        m = pmask[s].astype(bool) & np.isfinite(pts[s]).all(axis=-1)
        if not valid[s] or not m.any():
            continue
        hx, vy = _draw(pts[s][m])
        is_target = tgt == s
        ax.plot(
            hx, vy, color=SLOT_COLORS[s], lw=5.0 if is_target else 2.0,
            alpha=0.9 if is_target else 0.8, zorder=2,
            label=f"{SLOT_NAMES[s]}{' (target)' if is_target else ''}",
        )  # fmt: skip
        ax.annotate(
            SLOT_NAMES[s], (hx[-1], vy[-1]), xytext=(0, 4), textcoords="offset points",
            ha="center", fontsize=8, color=SLOT_COLORS[s],
        )  # fmt: skip


def draw_expert(
    ax: Axes,
    gt_traj: Tensor | np.ndarray | None = None,
    stps_target: Snapped | Tensor | np.ndarray | None = None,
    *,
    sample: int = 0,
) -> None:
    """Draw the expert trajectory (black) and the STPS target (dashed, snapped points ringed).

    Args:
        ax: matplotlib Axes.
        gt_traj: (B, T, 2) expert trajectory.
        stps_target: :class:`pgs_supervision.Snapped` or (B, T, 2) STPS target; with a
            plain tensor the snapped points are those that differ from ``gt_traj``.
        sample: which batch element to draw.
    """
    gt = _pick(gt_traj, sample, "gt_traj")
    if gt is not None:
        hx, vy = _draw(gt)
        ax.plot(hx, vy, "k.-", lw=1.5, ms=5, zorder=5, label="expert")
    if stps_target is None:
        return
    if isinstance(stps_target, Snapped):
        st = _pick(stps_target.points, sample, "stps_target.points")
        snapped = _pick(stps_target.snapped, sample, "stps_target.snapped")
    else:
        st = _pick(stps_target, sample, "stps_target")
        snapped = None if gt is None else np.linalg.norm(st - gt, axis=-1) > 1e-6
    assert st is not None
    hx, vy = _draw(st)
    ax.plot(hx, vy, "--", color="tab:cyan", lw=1.5, zorder=6, label="STPS target")
    if snapped is not None and snapped.astype(bool).any():
        sm = snapped.astype(bool)
        ax.plot(
            hx[sm], vy[sm], "o", mfc="none", mec="tab:cyan", ms=8, mew=1.5, zorder=6,
            label="snapped points",
        )  # fmt: skip


def ego_boxes(
    ego_traj: Tensor | np.ndarray,
    ego_size: Sequence[float] | Tensor,
    *,
    ego_start_xy: Tensor | np.ndarray | None = None,
    ego_start_heading: Tensor | np.ndarray | None = None,
    sample: int = 0,
) -> np.ndarray:
    """(T, 5) future ego boxes of one sample, as NTPS builds them.

    Args:
        ego_traj: (B, T, 2) ego plan.
        ego_size: (length, width) in metres.
        ego_start_xy: (B, 2) current ego position; default the origin.
        ego_start_heading: (B,) current ego heading; default 0.
        sample: which batch element.

    Returns:
        (T, 5) boxes ``(x, y, length, width, heading)``.
    """
    traj = _pick(ego_traj, sample, "ego_traj")
    size = _size_pair(ego_size)
    assert traj is not None
    assert size is not None
    sxy = _pick(ego_start_xy, sample, "ego_start_xy")
    sh = _pick(ego_start_heading, sample, "ego_start_heading")
    return _boxes(traj, size, np.zeros(2) if sxy is None else sxy, 0.0 if sh is None else sh)


def draw_ego(
    ax: Axes,
    ego_traj: Tensor | np.ndarray,
    *,
    ego_size: Sequence[float] | Tensor | None = None,
    ego_start_xy: Tensor | np.ndarray | None = None,
    ego_start_heading: Tensor | np.ndarray | None = None,
    collisions: Tensor | np.ndarray | None = None,
    target_lane: Tensor | np.ndarray | None = None,
    sample: int = 0,
) -> np.ndarray | None:
    """Draw the ego plan (purple), its future boxes and its current box.

    Args:
        ax: matplotlib Axes.
        ego_traj: (B, T, 2) ego plan, or (B, S, T, 2) one per slot/mode (the target
            slot's is emphasised and boxed when ``target_lane`` is given).
        ego_size: (length, width) in metres; draws the boxes.
        ego_start_xy: (B, 2) current ego position; default the origin.
        ego_start_heading: (B,) current ego heading; default 0.
        collisions: (B, A, T) bool; the ego's boxes at steps with an overlap are red.
        target_lane: (B,) target slot.
        sample: which batch element to draw.

    Returns:
        The (T, 5) ego boxes drawn, None without ``ego_size``.
    """
    ego = _pick(ego_traj, sample, "ego_traj")
    assert ego is not None
    modes = ego[None] if ego.ndim == 2 else ego
    tgt = _target(target_lane, sample)
    main = tgt if ego.ndim == 3 and tgt is not None and 0 <= tgt < modes.shape[0] else 0
    for m_i in range(modes.shape[0]):
        hx, vy = _draw(modes[m_i])
        is_main = m_i == main
        ax.plot(
            hx, vy, ".-", color=_EGO, lw=2.0 if is_main else 0.8,
            alpha=1.0 if is_main else 0.4, zorder=7, label="ego plan" if is_main else None,
        )  # fmt: skip
    if ego_size is None:
        return None
    sxy = _pick(ego_start_xy, sample, "ego_start_xy")
    sh = _pick(ego_start_heading, sample, "ego_start_heading")
    start_xy = np.zeros(2) if sxy is None else sxy
    start_h = np.zeros(()) if sh is None else np.asarray(sh)
    size = _size_pair(ego_size)
    assert size is not None
    boxes = _boxes(modes[main], size, start_xy, start_h)
    coll = _pick(collisions, sample, "collisions")
    hits = np.zeros(len(boxes), bool)
    if coll is not None:
        any_agent = np.atleast_1d(np.asarray(coll, bool).any(axis=0))
        hits[: len(any_agent)] = any_agent[: len(boxes)]
    for t, corners in enumerate(_corners(boxes)):
        hit = bool(hits[t])
        _add_polygon(
            ax, corners, fill=False, ec=_COLLISION if hit else _EGO, lw=1.5 if hit else 0.8,
            alpha=0.9 if hit else 0.5, zorder=4,
        )  # fmt: skip
    now = np.array([*start_xy, *size, float(start_h)])
    _add_polygon(ax, _corners(now), fc=_EGO, ec="k", alpha=0.6, zorder=8, label="ego (now)")
    return boxes


def _agent_modes_drawn(at: np.ndarray, scores: np.ndarray | None, agent_modes: str) -> np.ndarray:
    """(A, M) mode indices NTPS uses: the best (``"top1"``) or every mode."""
    num_agents, num_modes = at.shape[:2]
    if agent_modes == "top1":
        best = np.zeros(num_agents, int) if scores is None else np.argmax(scores, axis=-1)
        return best[:, None]
    return np.broadcast_to(np.arange(num_modes), (num_agents, num_modes))


def draw_agents(
    ax: Axes,
    agent_traj: Tensor | np.ndarray,
    *,
    agent_size: Tensor | np.ndarray | None = None,
    agent_mask: Tensor | np.ndarray | None = None,
    agent_scores: Tensor | np.ndarray | None = None,
    agent_modes: str = "top1",
    agent_start_xy: Tensor | np.ndarray | None = None,
    agent_start_heading: Tensor | np.ndarray | None = None,
    ego_boxes: np.ndarray | None = None,
    collisions: Tensor | np.ndarray | None = None,
    sample: int = 0,
) -> None:
    """Draw agents' trajectories and the future boxes of the modes NTPS uses.

    With ``agent_modes="top1"`` the best-scoring mode is boxed, with ``"all"`` or
    ``"weighted"`` every mode (as the loss tests them). A box is red where it overlaps
    the ego box of its step: tested with :func:`pgs_supervision.box_overlap` against
    ``ego_boxes`` (per mode, so ``"all"`` shows which mode collides), or, without them,
    read from ``collisions`` for ``"top1"`` (whose boxes are the ones it refers to).

    Args:
        ax: matplotlib Axes.
        agent_traj: (B, A, T, 2) or (B, A, K, T, 2) agents' future centres.
        agent_size: (B, A, 2) (length, width); draws the boxes.
        agent_mask: (B, A) valid agents.
        agent_scores: (B, A, K) mode scores (logits or probabilities: only the order counts).
        agent_modes: ``"top1" | "all" | "weighted"``, as given to the loss.
        agent_start_xy: (B, A, 2) current agent centres (for the first box heading).
        agent_start_heading: (B, A) current agent headings.
        ego_boxes: (T, 5) ego boxes of the sample (:func:`ego_boxes`).
        collisions: (B, A, T) bool, ``PGSLossOutput.collisions``.
        sample: which batch element to draw.
    """
    at = _pick(agent_traj, sample, "agent_traj")
    assert at is not None
    at = at[:, None] if at.ndim == 3 else at
    if at.ndim != 4 or at.shape[-1] != 2:
        shape = tuple(np.asarray(_np(agent_traj)).shape)
        raise ValueError(
            f"`agent_traj` must have shape (B, A, T, 2) or (B, A, K, T, 2), got {shape}"
        )
    am = _pick(agent_mask, sample, "agent_mask")
    am = np.ones(at.shape[0], bool) if am is None else am.astype(bool)
    am &= np.isfinite(at).reshape(at.shape[0], -1).all(axis=-1)
    drawn = _agent_modes_drawn(at, _pick(agent_scores, sample, "agent_scores"), agent_modes)
    label: str | None = "agents"
    for a in np.flatnonzero(am):
        for k in range(at.shape[1]):
            main = k in drawn[a]
            hx, vy = _draw(at[a, k])
            ax.plot(hx, vy, color=_AGENT, lw=1.2 if main else 0.6, alpha=0.9 if main else 0.4,
                    zorder=3, label=label)  # fmt: skip
            label = None
    size = _pick(agent_size, sample, "agent_size")
    if size is None:
        return
    sel = np.take_along_axis(at, drawn[..., None, None], axis=1)  # (A, M, T, 2)
    sxy = _pick(agent_start_xy, sample, "agent_start_xy")
    sh = _pick(agent_start_heading, sample, "agent_start_heading")
    isxy, ish = _implicit_start(sel)
    sxy = isxy if sxy is None else np.broadcast_to(sxy[:, None], isxy.shape)
    sh = ish if sh is None else np.broadcast_to(sh[:, None], ish.shape)
    boxes = _boxes(sel, np.broadcast_to(size[:, None], (*sel.shape[:2], 2)), sxy, sh)
    hits = _agent_hits(boxes, ego_boxes, collisions, sample, agent_modes)
    _draw_agent_boxes(ax, boxes, hits, am)


def _agent_hits(
    boxes: np.ndarray, ego: np.ndarray | None, collisions: Any, sample: int, agent_modes: str
) -> np.ndarray:
    """(A, M, T) bool: which drawn agent boxes overlap the ego box of their step."""
    if ego is not None and ego.shape[0] == boxes.shape[2]:
        return box_overlap(_t(ego), _t(boxes)).numpy()
    hits = np.zeros(boxes.shape[:3], bool)
    coll = _pick(collisions, sample, "collisions")
    if coll is not None and agent_modes == "top1":
        steps = min(coll.shape[1], boxes.shape[2])
        hits[:, 0, :steps] = coll[: boxes.shape[0], :steps].astype(bool)
    return hits


def _draw_agent_boxes(ax: Axes, boxes: np.ndarray, hits: np.ndarray, valid: np.ndarray) -> None:
    corners = _corners(boxes)  # (A, M, T, 4, 2)
    labelled = False
    for a, m, t in np.ndindex(*boxes.shape[:3]):
        if not valid[a]:
            continue
        hit = bool(hits[a, m, t])
        _add_polygon(
            ax, corners[a, m, t], fill=hit, fc=_COLLISION if hit else "none",
            ec=_COLLISION if hit else _AGENT, lw=1.2 if hit else 0.6,
            alpha=0.5 if hit else 0.6, zorder=4,
            label="overlap" if hit and not labelled else None,
        )  # fmt: skip
        labelled = labelled or hit


def finish_axes(ax: Axes, title: str | None = None) -> Axes:
    """Equal aspect, axis labels (x forward up, -y right), grid, legend and title."""
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("-y: right (m)")
    ax.set_ylabel("x: forward (m)")
    ax.grid(True, lw=0.3, alpha=0.5)
    if title is not None:
        ax.set_title(title)
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(loc="best", fontsize=7, framealpha=0.8)
    ax.autoscale_view()
    return ax


def plot_scene(
    ax: Axes | None = None,
    *,
    centerlines: Tensor | np.ndarray,
    lane_mask: Tensor | np.ndarray | None = None,
    point_mask: Tensor | np.ndarray | None = None,
    lanes: RelevantLanes | None = None,
    target_lane: Tensor | np.ndarray | None = None,
    gt_traj: Tensor | np.ndarray | None = None,
    stps_target: Snapped | Tensor | np.ndarray | None = None,
    ego_traj: Tensor | np.ndarray | None = None,
    ego_size: Sequence[float] | Tensor | None = None,
    ego_start_xy: Tensor | np.ndarray | None = None,
    ego_start_heading: Tensor | np.ndarray | None = None,
    agent_traj: Tensor | np.ndarray | None = None,
    agent_size: Tensor | np.ndarray | None = None,
    agent_mask: Tensor | np.ndarray | None = None,
    collisions: Tensor | np.ndarray | None = None,
    agent_scores: Tensor | np.ndarray | None = None,
    agent_modes: str = "top1",
    agent_start_xy: Tensor | np.ndarray | None = None,
    agent_start_heading: Tensor | np.ndarray | None = None,
    sample: int = 0,
    title: str | None = None,
) -> Axes:
    """Draw sample ``sample`` of a batch in bird's-eye view (x forward drawn upwards).

    Composes :func:`draw_lanes`, :func:`draw_slots`, :func:`draw_expert`,
    :func:`draw_ego`, :func:`draw_agents` and :func:`finish_axes` (use them directly
    for custom figures); each layer is drawn only when its input is given. The boxes are
    the ones NTPS tests: the ego's from its start state, the agents' for the modes of
    ``agent_modes``, red where they overlap.

    Tensors may live on any device and may require grad: everything is detached and
    copied to the CPU. Headless: without ``ax`` a new ``Figure`` with the Agg canvas is
    made (get it with ``ax.figure``). The arguments are those of the drawing functions.

    Returns:
        The Axes drawn on.
    """
    _require_matplotlib()
    check_choice("agent_modes", agent_modes, ("top1", "all", "weighted"))
    ax = _new_axes()[1] if ax is None else ax
    draw_lanes(ax, centerlines, lane_mask=lane_mask, point_mask=point_mask, sample=sample)
    if lanes is not None:
        draw_slots(ax, lanes, target_lane=target_lane, sample=sample)
    draw_expert(ax, gt_traj, stps_target, sample=sample)
    boxes = None
    if ego_traj is not None:
        boxes = draw_ego(
            ax, ego_traj, ego_size=ego_size, ego_start_xy=ego_start_xy,
            ego_start_heading=ego_start_heading, collisions=collisions,
            target_lane=target_lane, sample=sample,
        )  # fmt: skip
    if agent_traj is not None:
        draw_agents(
            ax, agent_traj, agent_size=agent_size, agent_mask=agent_mask,
            agent_scores=agent_scores, agent_modes=agent_modes, agent_start_xy=agent_start_xy,
            agent_start_heading=agent_start_heading, ego_boxes=boxes, collisions=collisions,
            sample=sample,
        )  # fmt: skip
    if title is None and _target(target_lane, sample) == IGNORE_INDEX:
        title = "target lane: IGNORE"
    return finish_axes(ax, title)


def save_scene_png(path: str | Path, *, dpi: int = 100, **kwargs: Any) -> Path:
    """Plot a scene with :func:`plot_scene` (``kwargs``) and save it as a PNG.

    Headless (Agg canvas, no pyplot). Parent directories are created.

    Args:
        path: output file; ``.png`` is the format written.
        dpi: resolution.
        **kwargs: the keyword arguments of :func:`plot_scene` (not ``ax``).

    Returns:
        The path written.
    """
    _require_matplotlib()
    if "ax" in kwargs:
        raise TypeError("save_scene_png makes its own figure; do not pass `ax`")
    fig, ax = _new_axes()
    plot_scene(ax, **kwargs)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, format="png", dpi=dpi)
    return out
