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

from .targets import IGNORE_INDEX, RelevantLanes, Snapped

if TYPE_CHECKING:  # pragma: no cover - typing only
    from matplotlib.axes import Axes

__all__ = ["plot_scene", "save_scene_png"]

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


def _headings(traj: np.ndarray, start_xy: np.ndarray, start_heading: np.ndarray) -> np.ndarray:
    """Heading of each step from its offset to the previous point; short offsets keep it."""
    prev = np.concatenate([start_xy[..., None, :], traj[..., :-1, :]], axis=-2)
    d = traj - prev
    raw = np.arctan2(d[..., 1], d[..., 0])
    moving = np.hypot(d[..., 0], d[..., 1]) > 1e-3
    out = np.empty(traj.shape[:-1])
    h = np.asarray(start_heading, dtype=np.float64).copy()
    for t in range(traj.shape[-2]):  # plotting helper: T is small, numpy is fine here
        h = np.where(moving[..., t], raw[..., t], h)
        out[..., t] = h
    return out


def _corners(boxes: np.ndarray) -> np.ndarray:
    """(..., 5) boxes (x, y, length, width, heading) to (..., 4, 2) corners (CCW from FL)."""
    try:
        from .sat import box_corners  # the library's own convention when available

        return box_corners(torch.from_numpy(np.ascontiguousarray(boxes))).numpy()
    except ImportError:
        pass
    x, y, length, width, h = np.moveaxis(boxes, -1, 0)
    c, s = np.cos(h), np.sin(h)
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    lx = local[:, 0] * length[..., None]
    ly = local[:, 1] * width[..., None]
    cx = x[..., None] + c[..., None] * lx - s[..., None] * ly
    cy = y[..., None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([cx, cy], axis=-1)


def _traj_boxes(
    traj: np.ndarray, size: np.ndarray, start_xy: np.ndarray, start_heading: np.ndarray
) -> np.ndarray:
    """(..., T, 5) boxes along ``traj``; ``sat.trajectory_boxes`` when available."""
    try:
        from .sat import trajectory_boxes

        out = trajectory_boxes(
            torch.from_numpy(np.ascontiguousarray(traj)),
            torch.from_numpy(np.ascontiguousarray(size)),
            torch.from_numpy(np.ascontiguousarray(start_xy)),
            torch.from_numpy(np.ascontiguousarray(start_heading)),
        )
        boxes = out.detach().double().numpy()
        # Leading dims are those of ``traj`` (a scalar start heading may add a unit dim).
        return boxes.reshape(*traj.shape[:-1], 5)
    except ImportError:
        pass
    h = _headings(traj, start_xy, start_heading)
    sz = np.broadcast_to(size[..., None, :], traj.shape)
    return np.concatenate([traj, sz, h[..., None]], axis=-1)


def _implicit_start(traj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start point/heading of a trajectory without a given start: extrapolate backwards."""
    if traj.shape[-2] >= 2:
        d = traj[..., 1, :] - traj[..., 0, :]
    else:
        d = np.zeros((*traj.shape[:-2], 2))
        d[..., 0] = 1.0
    return traj[..., 0, :] - d, np.arctan2(d[..., 1], d[..., 0])


def _size_pair(size: Any) -> np.ndarray | None:
    if size is None:
        return None
    a = _np(size)
    assert a is not None
    a = np.asarray(a, dtype=np.float64).reshape(-1)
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
    agent_traj: Tensor | np.ndarray | None = None,
    agent_size: Tensor | np.ndarray | None = None,
    agent_mask: Tensor | np.ndarray | None = None,
    collisions: Tensor | np.ndarray | None = None,
    agent_scores: Tensor | np.ndarray | None = None,
    agent_start_xy: Tensor | np.ndarray | None = None,
    agent_start_heading: Tensor | np.ndarray | None = None,
    sample: int = 0,
    title: str | None = None,
) -> Axes:
    """Draw sample ``sample`` of a batch in bird's-eye view (x forward drawn upwards).

    Layers, each drawn only when its input is given: perceived centerlines (light grey),
    the relevant slots CURRENT / LEFT / RIGHT (blue / green / orange, labelled), the
    target lane (thick), the expert trajectory (black) and the STPS target (dashed, with
    snapped points marked), the ego plan (purple) and, with ``ego_size``, its future boxes,
    and agents' trajectories and future boxes. With ``collisions``, the boxes of
    overlapping (agent, step) pairs and the ego's boxes at those steps are red.

    Tensors may live on any device and may require grad: everything is detached and
    copied to the CPU. Headless: without ``ax`` a new ``Figure`` with the Agg canvas is
    made (get it with ``ax.figure``).

    Args:
        ax: matplotlib Axes to draw on; None creates a figure.
        centerlines: (B, L, P, 2) perceived centerlines, library frame, metres.
        lane_mask: (B, L) valid lanes.
        point_mask: (B, L, P) valid points.
        lanes: :class:`~pgs_supervision.RelevantLanes` of the same scene.
        target_lane: (B,) target slot (:class:`~pgs_supervision.LaneSlot`), or IGNORE_INDEX.
        gt_traj: (B, T, 2) expert trajectory.
        stps_target: :class:`~pgs_supervision.Snapped` or (B, T, 2) STPS target; with a
            plain tensor the snapped points are those that differ from ``gt_traj``.
        ego_traj: (B, T, 2) ego plan, or (B, S, T, 2) one per slot/mode (the target
            slot's is emphasised when ``target_lane`` is given).
        ego_size: (length, width) of the ego in metres; draws the ego's future boxes.
        agent_traj: (B, A, T, 2) or (B, A, K, T, 2) agents' future centres.
        agent_size: (B, A, 2) agents' (length, width); draws their future boxes.
        agent_mask: (B, A) valid agents.
        collisions: (B, A, T) bool, overlapping ego/agent boxes (``PGSLossOutput``).
        agent_scores: (B, A, K) mode scores; boxes follow the best mode (default mode 0).
        agent_start_xy: (B, A, 2) current agent centres (for the first box heading).
        agent_start_heading: (B, A) current agent headings.
        sample: which batch element to draw.
        title: axes title.

    Returns:
        The Axes drawn on.
    """
    _require_matplotlib()
    if ax is None:
        _, ax = _new_axes()

    cl = _pick(centerlines, sample, "centerlines")
    assert cl is not None
    if cl.ndim != 3 or cl.shape[-1] != 2:
        raise ValueError(
            f"`centerlines` must have shape (B, L, P, 2), got {tuple(_np(centerlines).shape)}"  # type: ignore[union-attr]
        )
    num_lanes = cl.shape[0]
    lm = _pick(lane_mask, sample, "lane_mask")
    pm = _pick(point_mask, sample, "point_mask")
    valid_pts = np.isfinite(cl).all(axis=-1)
    if pm is not None:
        valid_pts &= pm.astype(bool)
    if lm is not None:
        valid_pts &= lm.astype(bool)[:, None]

    labelled = False
    for j in range(num_lanes):  # plotting: per-lane artists
        m = valid_pts[j]
        if m.sum() < 1:
            continue
        hx, vy = _draw(cl[j][m])
        ax.plot(
            hx,
            vy,
            color=_PERCEIVED,
            lw=1.0,
            zorder=1,
            label=None if labelled else "perceived centerlines",
        )
        labelled = True

    tgt = None
    if target_lane is not None:
        t_arr = _pick(target_lane, sample, "target_lane")
        assert t_arr is not None
        tgt = int(t_arr)
    if lanes is not None:
        valid = _pick(lanes.valid, sample, "lanes.valid")
        pts = _pick(lanes.points, sample, "lanes.points")
        pmask = _pick(lanes.point_mask, sample, "lanes.point_mask")
        assert valid is not None
        assert pts is not None
        assert pmask is not None
        for s in range(len(SLOT_NAMES)):
            if not valid[s]:
                continue
            m = pmask[s].astype(bool) & np.isfinite(pts[s]).all(axis=-1)
            if not m.any():
                continue
            hx, vy = _draw(pts[s][m])
            is_target = tgt == s
            ax.plot(
                hx,
                vy,
                color=SLOT_COLORS[s],
                lw=5.0 if is_target else 2.0,
                alpha=0.9 if is_target else 0.8,
                zorder=2,
                label=f"{SLOT_NAMES[s]}{' (target)' if is_target else ''}",
            )
            ax.annotate(
                SLOT_NAMES[s],
                (hx[-1], vy[-1]),
                xytext=(0, 4),
                textcoords="offset points",
                ha="center",
                fontsize=8,
                color=SLOT_COLORS[s],
            )

    gt = _pick(gt_traj, sample, "gt_traj")
    if gt is not None:
        hx, vy = _draw(gt)
        ax.plot(hx, vy, "k.-", lw=1.5, ms=5, zorder=5, label="expert")

    if stps_target is not None:
        if isinstance(stps_target, Snapped):
            st = _pick(stps_target.points, sample, "stps_target.points")
            snapped = _pick(stps_target.snapped, sample, "stps_target.snapped")
        else:
            st = _pick(stps_target, sample, "stps_target")
            snapped = None
            if gt is not None and st is not None:
                snapped = np.linalg.norm(st - gt, axis=-1) > 1e-6
        assert st is not None
        hx, vy = _draw(st)
        ax.plot(hx, vy, "--", color="tab:cyan", lw=1.5, zorder=6, label="STPS target")
        if snapped is not None and snapped.astype(bool).any():
            sm = snapped.astype(bool)
            ax.plot(
                hx[sm],
                vy[sm],
                "o",
                mfc="none",
                mec="tab:cyan",
                ms=8,
                mew=1.5,
                zorder=6,
                label="snapped points",
            )

    coll = _pick(collisions, sample, "collisions")
    ego_coll_steps: np.ndarray | None = None
    if coll is not None:
        ego_coll_steps = np.atleast_1d(coll.astype(bool).any(axis=0))

    ego = _pick(ego_traj, sample, "ego_traj")
    esize = _size_pair(ego_size)
    if ego is not None:
        modes = ego[None] if ego.ndim == 2 else ego
        main = 0
        if ego.ndim == 3 and tgt is not None and 0 <= tgt < modes.shape[0]:
            main = tgt
        for m_i in range(modes.shape[0]):
            hx, vy = _draw(modes[m_i])
            is_main = m_i == main
            ax.plot(
                hx,
                vy,
                ".-",
                color=_EGO,
                lw=2.0 if is_main else 0.8,
                alpha=1.0 if is_main else 0.4,
                zorder=7,
                label="ego plan" if is_main else None,
            )
        if esize is not None:
            traj = modes[main]
            boxes = _traj_boxes(traj, esize, np.zeros(2), np.zeros(()))
            corners = _corners(boxes)
            for t in range(traj.shape[0]):
                hit = ego_coll_steps is not None and t < len(ego_coll_steps) and ego_coll_steps[t]
                _add_polygon(
                    ax,
                    corners[t],
                    fill=False,
                    ec=_COLLISION if hit else _EGO,
                    lw=1.5 if hit else 0.8,
                    alpha=0.9 if hit else 0.5,
                    zorder=4,
                )
        _add_polygon(
            ax,
            _corners(np.array([0.0, 0.0, *(esize if esize is not None else (4.0, 1.8)), 0.0])),
            fc=_EGO,
            ec="k",
            alpha=0.6,
            zorder=8,
            label="ego (now)",
        )

    at = _pick(agent_traj, sample, "agent_traj")
    if at is not None:
        if at.ndim == 3:
            at = at[:, None]
        if at.ndim != 4 or at.shape[-1] != 2:
            raise ValueError(
                "`agent_traj` must have shape (B, A, T, 2) or (B, A, K, T, 2), "
                f"got {tuple(_np(agent_traj).shape)}"  # type: ignore[union-attr]
            )
        num_agents, num_modes = at.shape[:2]
        am = _pick(agent_mask, sample, "agent_mask")
        am = np.ones(num_agents, bool) if am is None else am.astype(bool)
        am &= np.isfinite(at).reshape(num_agents, -1).all(axis=-1)
        sc = _pick(agent_scores, sample, "agent_scores")
        best = np.zeros(num_agents, int) if sc is None else np.argmax(sc, axis=-1)
        traj_best = at[np.arange(num_agents), best]  # (A, T, 2)
        sz = _pick(agent_size, sample, "agent_size")
        sxy = _pick(agent_start_xy, sample, "agent_start_xy")
        sh = _pick(agent_start_heading, sample, "agent_start_heading")
        if sxy is None or sh is None:
            isxy, ish = _implicit_start(traj_best)
            sxy = isxy if sxy is None else sxy
            sh = ish if sh is None else sh
        agent_corners: np.ndarray | None = None
        if sz is not None:
            agent_corners = _corners(_traj_boxes(traj_best, sz, sxy, sh))  # (A, T, 4, 2)
        labelled_agent = labelled_hit = False
        for a in range(num_agents):
            if not am[a]:
                continue
            for k in range(num_modes):
                hx, vy = _draw(at[a, k])
                ax.plot(
                    hx,
                    vy,
                    color=_AGENT,
                    lw=1.2 if k == best[a] else 0.6,
                    alpha=0.9 if k == best[a] else 0.4,
                    zorder=3,
                    label=None if labelled_agent else "agents",
                )
                labelled_agent = True
            if agent_corners is None:
                continue
            for t in range(agent_corners.shape[1]):
                hit = coll is not None and a < coll.shape[0] and t < coll.shape[1] and coll[a, t]
                _add_polygon(
                    ax,
                    agent_corners[a, t],
                    fill=bool(hit),
                    fc=_COLLISION if hit else "none",
                    ec=_COLLISION if hit else _AGENT,
                    lw=1.2 if hit else 0.6,
                    alpha=0.5 if hit else 0.6,
                    zorder=4,
                    label="overlap" if hit and not labelled_hit else None,
                )
                labelled_hit = labelled_hit or bool(hit)

    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("-y: right (m)")
    ax.set_ylabel("x: forward (m)")
    ax.grid(True, lw=0.3, alpha=0.5)
    if tgt is not None and title is None and tgt == IGNORE_INDEX:
        title = "target lane: IGNORE"
    if title is not None:
        ax.set_title(title)
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(loc="best", fontsize=7, framealpha=0.8)
    ax.autoscale_view()
    return ax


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
