"""Adapters: the head outputs of published planner stacks as PGS inputs.

The core of the library works in one frame (below); real stacks do not. This module holds
every conversion: frames, the ``pc_range`` normalisation of map points, per-step offsets,
box encodings, class/score selection. Each ``from_*`` function returns a
:class:`PGSInputs` whose fields go straight into :func:`pgs_supervision.filter_relevant_lanes`,
:func:`pgs_supervision.label_target_lane` and the losses.

Frames (see ``docs/frames.md``)::

    library frame (ego at origin)        VAD / SparseDrive / Bench2DriveZoo LiDAR frame
            +x forward                              +y forward
             ^                                       ^
             |                                       |
   +y <------+  ego, heading 0            ego, heading +pi/2
   (left)                                            +------> +x (right)

    x_lib =  y_lidar          x_lidar = -y_lib
    y_lib = -x_lidar          y_lidar =  x_lib
    h_lib =  h_lidar - pi/2   (headings counter-clockwise from +x in both frames)

The conventions were read from the public sources listed in ``docs/porting.md``:

* ego plans ``(B, M, T, 2)`` are per-step offsets (cumulative sum = positions), one
  trajectory per driving command; the command is a one-hot vector (M = 3 on nuScenes:
  right, left, straight; M = 6 on Bench2Drive: CARLA RoadOption 1..6 minus one).
* map points ``(B, V, 20, 2)`` are sigmoid outputs normalised to ``pc_range`` (VAD); in
  SparseDrive they are metres.
* agent trajectories ``(B, A, K, T, 2)`` are per-step offsets whose cumulative sum is the
  displacement from the agent's box centre.
* VAD boxes are ``(cx, cy, log w, log l, cz, log h, sin r, cos r, vx, vy)`` with the
  mmdet3d (< 1.0) LiDAR yaw ``r = -h_lidar - pi/2``; SparseDrive boxes are
  ``(x, y, z, log l, log w, log h, sin h, cos h, vx, vy, vz)`` with the plain heading.

Nothing here synchronises with the host: selections are masks and fixed-size top-k. The
exception is :func:`carla_map_centerlines`, a data-preparation helper that builds
map perception on the host (NumPy).
Perception outputs are detached (they are labels for the ego plan); the ego plan keeps
its gradient.

Glossary: B batch, V map vectors, L lanes, P points, A agents, K modes, T steps,
M ego modes (commands), C classes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ._validation import Dims, check_floating, check_same_device
from .inputs import PGSInputs
from .losses import BENCH2DRIVE_EGO_SIZE, _check_ego_size

# BENCH2DRIVE_EGO_SIZE (re-exported): Bench2DriveZoo's VAD agent feeds the ego as
# 4.89238167 x 1.83671331 m (team_code/vad_b2d_agent.py); the library rounds to mm.

__all__ = [
    "BENCH2DRIVE_AGENT_CLASSES",
    "BENCH2DRIVE_CENTERLINE_CLASS",
    "BENCH2DRIVE_CLASSES",
    "BENCH2DRIVE_EGO_SIZE",
    "BENCH2DRIVE_MAP_CLASSES",
    "MAX_AGENT_SIZE",
    "NUSCENES_AGENT_CLASSES",
    "NUSCENES_CLASSES",
    "NUSCENES_EGO_SIZE",
    "VAD_BEV_WINDOW",
    "VAD_PC_RANGE",
    "MapLanes",
    "PGSInputs",
    "carla_map_centerlines",
    "carla_to_library",
    "carla_yaw_to_library",
    "convert_lidar_outputs",
    "denormalize_points",
    "from_bench2drive",
    "from_sparsedrive",
    "from_vad",
    "library_heading_to_lidar",
    "library_to_carla",
    "library_to_lidar",
    "lidar_heading_to_library",
    "lidar_to_library",
    "mmdet3d_yaw_to_heading",
    "normalize_points",
    "wrap_angle",
]

VAD_PC_RANGE: tuple[float, float, float, float, float, float] = (
    -15.0,
    -30.0,
    -2.0,
    15.0,
    30.0,
    2.0,
)
"""``point_cloud_range`` of VAD and its Bench2Drive port: (x_min, y_min, z_min, x_max, y_max,
z_max) in the LiDAR frame (x right: +-15 m, y forward: +-30 m)."""

VAD_BEV_WINDOW: tuple[float, float, float, float] = (-30.0, 30.0, -15.0, 15.0)
"""VAD's BEV window in the library frame: (x_min, x_max, y_min, y_max), metres; the
:data:`VAD_PC_RANGE` rectangle seen from the ego (30 m behind to 30 m ahead, 15 m to
either side)."""

NUSCENES_EGO_SIZE: tuple[float, float] = (4.084, 1.85)
"""(length, width) of the nuScenes ego in VAD's converter and metrics, metres."""


NUSCENES_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
"""Detection classes of VAD and SparseDrive on nuScenes, in head order."""

NUSCENES_AGENT_CLASSES: tuple[int, ...] = (0, 1, 2, 3, 4, 6, 7, 8)
"""The moving classes of :data:`NUSCENES_CLASSES` (no barrier, no traffic cone)."""

BENCH2DRIVE_CLASSES: tuple[str, ...] = (
    "car",
    "van",
    "truck",
    "bicycle",
    "traffic_sign",
    "traffic_cone",
    "traffic_light",
    "pedestrian",
    "others",
)
"""Detection classes of VAD on Bench2Drive (``VAD_base_e2e_b2d.py``), in head order."""

BENCH2DRIVE_AGENT_CLASSES: tuple[int, ...] = (0, 1, 2, 3, 7)
"""The moving classes of :data:`BENCH2DRIVE_CLASSES`: car, van, truck, bicycle, pedestrian."""

BENCH2DRIVE_MAP_CLASSES: tuple[str, ...] = (
    "Broken",
    "Solid",
    "SolidSolid",
    "Center",
    "TrafficLight",
    "StopSign",
)
"""Map classes of VAD on Bench2Drive, in head order."""

BENCH2DRIVE_CENTERLINE_CLASS = 3
"""Index of ``Center`` (lane centerlines) in :data:`BENCH2DRIVE_MAP_CLASSES`."""


# --------------------------------------------------------------------------- frames


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles to (-pi, pi].

    Shape:
        - angle: (...)
        - output: (...)
    """
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def lidar_to_library(xy: Tensor) -> Tensor:
    """Points from the VAD/nuScenes LiDAR frame (x right, y forward) to the library frame.

    ``x_lib = y_lidar`` (forward), ``y_lib = -x_lidar`` (left). A rotation by -pi/2, so
    distances and handedness are kept; offsets convert the same way as positions.

    Example: a point 2 m to the right and 10 m ahead, ``(2, 10)`` in LiDAR, is ``(10, -2)``.

    Shape:
        - xy: (..., 2)
        - output: (..., 2)
    """
    Dims().check("xy", xy, "... 2")
    return torch.stack((xy[..., 1], -xy[..., 0]), dim=-1)


def library_to_lidar(xy: Tensor) -> Tensor:
    """Inverse of :func:`lidar_to_library`: ``x_lidar = -y_lib``, ``y_lidar = x_lib``.

    Shape:
        - xy: (..., 2)
        - output: (..., 2)
    """
    Dims().check("xy", xy, "... 2")
    return torch.stack((-xy[..., 1], xy[..., 0]), dim=-1)


def lidar_heading_to_library(heading: Tensor) -> Tensor:
    """Headings (counter-clockwise from LiDAR +x) to the library frame: ``h - pi/2``.

    The ego, heading +pi/2 in the LiDAR frame, has heading 0 in the library frame.

    Shape:
        - heading: (...)
        - output: (...), wrapped to (-pi, pi]
    """
    return wrap_angle(heading - math.pi / 2)


def library_heading_to_lidar(heading: Tensor) -> Tensor:
    """Inverse of :func:`lidar_heading_to_library`: ``h + pi/2``, wrapped to (-pi, pi]."""
    return wrap_angle(heading + math.pi / 2)


def mmdet3d_yaw_to_heading(yaw: Tensor) -> Tensor:
    """The yaw of mmdet3d (< 1.0) LiDAR boxes, used by VAD, to a LiDAR-frame heading.

    VAD's and Bench2DriveZoo's converters store ``yaw = -heading - pi/2`` (the box length
    lies along LiDAR -y at yaw 0), so ``heading = -yaw - pi/2``.

    Shape:
        - yaw: (...)
        - output: (...), wrapped to (-pi, pi]
    """
    return wrap_angle(-yaw - math.pi / 2)


def denormalize_points(points: Tensor, pc_range: Sequence[float] = VAD_PC_RANGE) -> Tensor:
    """Map points from ``[0, 1]`` (VAD's sigmoid outputs) to metres in the LiDAR frame.

    ``x = u (x_max - x_min) + x_min``, ``y = v (y_max - y_min) + y_min`` with
    ``pc_range = (x_min, y_min, z_min, x_max, y_max, z_max)``.

    Shape:
        - points: (..., 2) normalised (u, v)
        - output: (..., 2) metres
    """
    Dims().check("points", points, "... 2")
    x0, y0, sx, sy = _range_scalars(pc_range)
    return torch.stack((points[..., 0] * sx + x0, points[..., 1] * sy + y0), dim=-1)


def normalize_points(points: Tensor, pc_range: Sequence[float] = VAD_PC_RANGE) -> Tensor:
    """Inverse of :func:`denormalize_points` (metres to ``[0, 1]`` inside ``pc_range``).

    Shape:
        - points: (..., 2) metres
        - output: (..., 2) normalised
    """
    Dims().check("points", points, "... 2")
    x0, y0, sx, sy = _range_scalars(pc_range)
    return torch.stack(((points[..., 0] - x0) / sx, (points[..., 1] - y0) / sy), dim=-1)


def _range_scalars(pc_range: Sequence[float]) -> tuple[float, float, float, float]:
    """(x_min, y_min, x_span, y_span) as Python floats (no host-to-device copy)."""
    if len(pc_range) != 6:
        raise ValueError(
            "`pc_range` must be (x_min, y_min, z_min, x_max, y_max, z_max), "
            f"got {len(pc_range)} values"
        )
    x0, y0, _, x1, y1, _ = (float(v) for v in pc_range)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"`pc_range` must have x_max > x_min and y_max > y_min, got {pc_range}")
    return x0, y0, x1 - x0, y1 - y0


def carla_to_library(xy: Tensor, ego_xy: Tensor, ego_yaw_deg: Tensor) -> Tensor:
    """CARLA world points (left-handed, yaw in degrees) to the ego-centred library frame.

    CARLA's world is left-handed (x, y on the ground, z up, yaw clockwise seen from
    above). Mirroring y makes it right-handed (``y_r = -y``, ``yaw_r = -yaw``); the points
    are then expressed relative to the ego position and rotated by minus its heading.

    Args:
        xy: (B, N, 2) CARLA world points, metres.
        ego_xy: (B, 2) ego location in the CARLA world.
        ego_yaw_deg: (B,) ego yaw in degrees, as ``carla.Rotation.yaw``.

    Returns:
        (B, N, 2) points in the library frame (x forward, y left of the ego).

    Shape:
        - xy: (B, N, 2)
        - ego_xy: (B, 2)
        - ego_yaw_deg: (B,)
        - output: (B, N, 2)
    """
    dims = Dims()
    dims.check("xy", xy, "B N 2")
    dims.check("ego_xy", ego_xy, "B 2")
    dims.check("ego_yaw_deg", ego_yaw_deg, "B")
    check_same_device("xy", xy, ego_xy=ego_xy, ego_yaw_deg=ego_yaw_deg)
    d = xy - ego_xy[:, None, :]
    dx, dy = d[..., 0], -d[..., 1]
    h = -torch.deg2rad(ego_yaw_deg)[:, None]
    c, s = torch.cos(h), torch.sin(h)
    return torch.stack((c * dx + s * dy, -s * dx + c * dy), dim=-1)


def carla_yaw_to_library(yaw_deg: Tensor, ego_yaw_deg: Tensor) -> Tensor:
    """CARLA yaws (degrees, clockwise) to headings relative to the ego (radians, CCW).

    Shape:
        - yaw_deg: (B, N)
        - ego_yaw_deg: (B,)
        - output: (B, N), wrapped to (-pi, pi]
    """
    dims = Dims()
    dims.check("yaw_deg", yaw_deg, "B N")
    dims.check("ego_yaw_deg", ego_yaw_deg, "B")
    return wrap_angle(-torch.deg2rad(yaw_deg - ego_yaw_deg[:, None]))


def library_to_carla(xy: Tensor, ego_xy: Tensor, ego_yaw_deg: Tensor) -> Tensor:
    """Inverse of :func:`carla_to_library`: ego-centred library points to the CARLA world.

    Rotates by the ego heading, adds the (mirrored) ego position and mirrors y back, e.g.
    to compare STPS targets with the lanelets of a CARLA map.

    Args:
        xy: (B, N, 2) library-frame points (x forward, y left of the ego), metres.
        ego_xy: (B, 2) ego location in the CARLA world.
        ego_yaw_deg: (B,) ego yaw in degrees, as ``carla.Rotation.yaw``.

    Returns:
        (B, N, 2) CARLA world points.

    Shape:
        - xy: (B, N, 2)
        - ego_xy: (B, 2)
        - ego_yaw_deg: (B,)
        - output: (B, N, 2)
    """
    dims = Dims()
    dims.check("xy", xy, "B N 2")
    dims.check("ego_xy", ego_xy, "B 2")
    dims.check("ego_yaw_deg", ego_yaw_deg, "B")
    check_same_device("xy", xy, ego_xy=ego_xy, ego_yaw_deg=ego_yaw_deg)
    h = -torch.deg2rad(ego_yaw_deg)[:, None]
    c, s = torch.cos(h), torch.sin(h)
    dx = c * xy[..., 0] - s * xy[..., 1]
    dy = s * xy[..., 0] + c * xy[..., 1]
    return torch.stack((dx + ego_xy[:, None, 0], -dy + ego_xy[:, None, 1]), dim=-1)


# --------------------------------------------------------------------------- CARLA maps


class MapLanes(NamedTuple):
    """Lane centerlines of a map around each ego, as a planner perceives them.

    Attributes:
        centerlines: (B, L, P, 2) ego-centred library-frame polylines, metres; zeros
            where padded.
        lane_mask: (B, L) bool, True for real lanes.
        source: (B, L) long, the index of the input polyline each lane was cut from;
            -1 where padded. One input polyline can give several lanes (it may leave
            the window and come back).
    """

    centerlines: Tensor
    lane_mask: Tensor
    source: Tensor


# pdoc resolves the generated ``__new__``'s string annotations in the module it names;
# namedtuple names a synthetic one, where ``Tensor`` is undefined.
MapLanes.__new__.__module__ = __name__


def carla_map_centerlines(
    polylines: Sequence[Any],
    ego_xy: Tensor,
    ego_yaw_deg: Tensor,
    *,
    window: Sequence[float] = VAD_BEV_WINDOW,
    num_points: int = 20,
    max_lanes: int | None = None,
    dtype: torch.dtype = torch.float32,
) -> MapLanes:
    """Map centerlines in CARLA's world frame as VAD-like perception around each ego.

    Ground-truth map perception for a planner trained on CARLA (Bench2Drive's towns, the
    Lanelet2 maps shipped with torchdrivesim): every polyline is converted with
    :func:`carla_to_library` (CARLA is left-handed: mirrored first), clipped to the BEV
    ``window`` (exactly, at the window's edges; each part inside is its own lane, as
    Bench2Drive's map annotation keeps the part of a lane inside the range) and resampled
    to ``num_points`` points evenly spaced along its length (as VAD's
    ``LiDARInstanceLines`` does with ``fixed_num=20``). The result goes straight into
    :func:`pgs_supervision.filter_relevant_lanes` with ``lane_mask``.

    Lanes are what the map's polylines are: a map cut into short pieces (lanelets a few
    metres long between junctions) gives short lanes, and the lane filter then sees the
    piece ahead of the ego in its own lane as a lane beside it when that piece ends within
    1.5 lane widths (``README.md``, "Real CARLA maps"); join consecutive pieces first where
    the map allows it.

    A data-preparation helper: it runs on the host (NumPy, float64) and returns CPU
    tensors; it is not meant for a compiled forward pass.

    Example (a lane 3.5 m to world +x of an ego facing world +y is on its LEFT, because
    CARLA's world is left-handed)::

        lanes = carla_map_centerlines(
            [np.array([[3.5, -50.0], [3.5, 50.0]])], torch.zeros(1, 2), torch.tensor([90.0])
        )
        lanes.centerlines[0, 0, :, 1]  # all 3.5: y is left in the library frame

    Args:
        polylines: N polylines in the CARLA world frame, each an array-like (N_i, 2) of
            metres in driving direction (e.g. every lanelet's ``centerline``, or
            ``carla.Map`` waypoints of each lane); one of zero length gives no lane.
        ego_xy: (B, 2) ego locations in the CARLA world.
        ego_yaw_deg: (B,) ego yaws in degrees, as ``carla.Rotation.yaw``.
        window: (x_min, x_max, y_min, y_max) of the BEV window in the library frame,
            metres, containing the ego; :data:`VAD_BEV_WINDOW` by default.
        num_points: points per output polyline (P >= 2).
        max_lanes: keep at most this many lanes per sample, the ones nearest to the ego
            (in their order); None: all.
        dtype: floating dtype of ``centerlines``.

    Returns:
        :class:`MapLanes`; lanes ordered by input polyline, then along it. L is the largest
        number of lanes of a sample (at least 1), or ``max_lanes``.

    Shape:
        - ego_xy: (B, 2); ego_yaw_deg: (B,)
        - output centerlines: (B, L, P, 2); lane_mask, source: (B, L)
    """
    dims = Dims()
    dims.check("ego_xy", ego_xy, "B 2", kind="float")
    dims.check("ego_yaw_deg", ego_yaw_deg, "B", kind="float")
    if isinstance(num_points, bool) or not isinstance(num_points, int) or num_points < 2:
        raise ValueError(f"`num_points` must be an int >= 2, got {num_points!r}")
    if max_lanes is not None and (
        isinstance(max_lanes, bool) or not isinstance(max_lanes, int) or max_lanes < 1
    ):
        raise ValueError(f"`max_lanes` must be a positive int or None, got {max_lanes!r}")
    box = _window(window)
    lines = [_as_polyline(i, p) for i, p in enumerate(polylines)]
    ego = ego_xy.detach().to("cpu", torch.float64)
    yaw = ego_yaw_deg.detach().to("cpu", torch.float64)
    batch = ego.shape[0]
    sample, line, start, stop, verts = _crop(_Segments(lines), ego, yaw, box)
    keep = np.ones(len(sample), dtype=bool)
    if max_lanes is not None and len(sample):
        gap = np.minimum.reduceat(_origin_distances(verts, start), start)
        rank = np.lexsort((gap, sample))  # by sample, nearest first
        pos = np.arange(len(rank)) - np.searchsorted(sample[rank], sample[rank])
        keep[rank[pos >= max_lanes]] = False
    counts = np.bincount(sample[keep], minlength=batch) if batch else np.zeros(0, int)
    num_lanes = max_lanes or max(int(counts.max()) if batch else 0, 1)
    out = np.zeros((batch, num_lanes, num_points, 2))
    source = np.full((batch, num_lanes), -1, dtype=np.int64)
    if keep.any():
        kept = np.flatnonzero(keep)  # sorted by (sample, polyline, position along it)
        slot = np.arange(len(kept)) - np.searchsorted(sample[kept], sample[kept])
        out[sample[kept], slot] = _resample_runs(verts, start, stop, num_points)[kept]
        source[sample[kept], slot] = line[kept]
    src = torch.from_numpy(source)
    return MapLanes(torch.from_numpy(out).to(dtype), src >= 0, src)


def _window(window: Sequence[float]) -> tuple[float, float, float, float]:
    if len(window) != 4:
        raise ValueError(f"`window` must be (x_min, x_max, y_min, y_max), got {len(window)} values")
    x0, x1, y0, y1 = (float(v) for v in window)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"`window` must have x_max > x_min and y_max > y_min, got {window}")
    if not (x0 <= 0 <= x1 and y0 <= 0 <= y1):
        raise ValueError(f"`window` must contain the ego (the origin), got {window}")
    return x0, x1, y0, y1


def _as_polyline(i: int, polyline: Any) -> np.ndarray:
    """One input polyline as a finite (N, 2) float64 array without repeated points."""
    pts = np.asarray(polyline.cpu() if isinstance(polyline, Tensor) else polyline, float)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
        raise ValueError(f"`polylines[{i}]` must have shape (N, 2) with N >= 2, got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError(f"`polylines[{i}]` has non-finite points")
    keep = np.concatenate([[True], np.any(pts[1:] != pts[:-1], axis=1)])
    return pts[keep]  # a single point (zero length) gives no lane


class _Segments:
    """All segments of the input polylines, in chunks of ``CHUNK`` with bounding boxes."""

    CHUNK = 16

    def __init__(self, lines: list[np.ndarray]) -> None:
        sizes = np.array([max(len(p) - 1, 0) for p in lines], dtype=np.int64)
        self.line = np.repeat(np.arange(len(lines)), sizes)  # (S,) polyline of each segment
        if len(self.line):
            self.a = np.concatenate([p[:-1] for p in lines if len(p) > 1])  # (S, 2)
            self.b = np.concatenate([p[1:] for p in lines if len(p) > 1])
        else:
            self.a = self.b = np.zeros((0, 2))
        # Chunks never span two polylines: a chunk starts every CHUNK segments of a line.
        pos = np.arange(len(self.line)) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        self.chunk = np.cumsum((pos % self.CHUNK) == 0) - 1  # (S,) chunk of each segment
        n = int(self.chunk[-1]) + 1 if len(self.chunk) else 0
        first = np.flatnonzero((pos % self.CHUNK) == 0)
        lo, hi = np.minimum(self.a, self.b), np.maximum(self.a, self.b)
        self.lo = np.minimum.reduceat(lo, first) if n else np.zeros((0, 2))  # (C, 2)
        self.hi = np.maximum.reduceat(hi, first) if n else np.zeros((0, 2))
        self.first = first  # (C,) first segment of each chunk
        self.count = np.diff(np.append(first, len(self.line)))  # (C,) segments per chunk

    def near(self, ego: np.ndarray, reach: float) -> np.ndarray:
        """(M, 2) (sample, chunk) pairs whose box comes within ``reach`` of the sample's ego."""
        gap = np.maximum(
            np.maximum(self.lo[None] - ego[:, None], ego[:, None] - self.hi[None]), 0.0
        )
        return np.argwhere(np.hypot(gap[..., 0], gap[..., 1]) <= reach)


def _crop(
    segs: _Segments, ego: Tensor, yaw: Tensor, box: tuple[float, float, float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The parts inside ``box`` of every polyline near each sample, in the library frame.

    Only the chunks of segments that come near a sample's ego are looked at. Each segment
    is converted to the sample's ego frame and clipped to the box (Liang-Barsky);
    consecutive clipped segments of one polyline that meet form one run. Everything is
    done at once, without a Python loop over samples, points or segments.

    Returns:
        ``(sample, line, start, stop, verts)``: per run its sample and polyline index
        and the slice ``start:stop`` of its vertices in ``verts`` (V, 2). Runs are sorted
        by sample, polyline and position along the polyline.
    """
    x0, x1, y0, y1 = box
    reach = math.hypot(max(abs(x0), abs(x1)), max(abs(y0), abs(y1)))
    pairs = segs.near(ego.numpy(), reach)  # sorted by sample, then chunk
    if len(pairs) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty, empty, np.zeros((0, 2))
    counts = segs.count[pairs[:, 1]]
    owner = np.repeat(np.arange(len(pairs)), counts)
    seg = np.repeat(segs.first[pairs[:, 1]], counts) + (
        np.arange(len(owner)) - np.repeat(np.cumsum(counts) - counts, counts)
    )  # global segment index, increasing within a sample
    smp = pairs[owner, 0]
    ends = torch.from_numpy(np.stack([segs.a[seg], segs.b[seg]], axis=1))  # (K, 2, 2)
    local = carla_to_library(ends, ego[smp], yaw[smp]).numpy()
    p0, delta = local[:, 0], local[:, 1] - local[:, 0]
    t0, t1 = np.zeros(len(seg)), np.ones(len(seg))
    ok = np.ones(len(seg), dtype=bool)
    for p, q in (
        (-delta[:, 0], p0[:, 0] - x0), (delta[:, 0], x1 - p0[:, 0]),
        (-delta[:, 1], p0[:, 1] - y0), (delta[:, 1], y1 - p0[:, 1]),
    ):  # fmt: skip
        ok &= ~((p == 0) & (q < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = q / p
        t0 = np.where(p < 0, np.maximum(t0, r), t0)
        t1 = np.where(p > 0, np.minimum(t1, r), t1)
    ok &= t0 < t1
    # A clipped segment continues the run of the previous one when both are whole at
    # their shared point: the same sample and polyline, the next segment, the previous
    # one kept up to its end and this one from its start.
    cont = np.zeros(len(seg), dtype=bool)
    cont[1:] = (
        ok[:-1] & (t1[:-1] == 1.0) & (t0[1:] == 0.0) & (seg[1:] == seg[:-1] + 1)
        & (smp[1:] == smp[:-1]) & (segs.line[seg[1:]] == segs.line[seg[:-1]])
    )  # fmt: skip
    kept = np.flatnonzero(ok)
    first = ~cont[kept]  # kept segments that start a run
    # Vertices: a run's start point, then the end point of each of its segments.
    a = p0[kept] + t0[kept, None] * delta[kept]
    b = p0[kept] + t1[kept, None] * delta[kept]
    verts = np.empty((len(kept) + int(first.sum()), 2))
    at = np.arange(len(kept)) + np.cumsum(first)  # where each b goes
    verts[at] = b
    verts[at[first] - 1] = a[first]
    start = at[first] - 1
    stop = np.append(start[1:], len(verts))
    head = kept[first]
    return smp[head], segs.line[seg[head]], start, stop, verts


def _resample_runs(verts: np.ndarray, start: np.ndarray, stop: np.ndarray, num: int) -> np.ndarray:
    """(R, num, 2): each run's ``num`` points evenly spaced along it, both ends included."""
    step = np.hypot(*np.diff(verts, axis=0).T)
    step[stop[:-1] - 1] = 0.0  # no step from one run to the next
    arc = np.concatenate([[0.0], np.cumsum(step)])
    base = arc[start]
    length = arc[stop - 1] - base
    run = np.repeat(np.arange(len(start)), stop - start)
    # One increasing key over all runs: run index * span + arc length within the run.
    span = float(length.max()) + 1.0
    key = run * span + (arc - base[run])
    target = np.arange(len(start))[:, None] * span + length[:, None] * np.linspace(0, 1, num)
    return np.stack([np.interp(target, key, verts[:, k]) for k in (0, 1)], axis=-1)


def _origin_distances(verts: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Per vertex segment, its distance to the origin (the ego); inf across runs."""
    a, d = verts[:-1], verts[1:] - verts[:-1]
    t = np.clip(-(a * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-300), 0.0, 1.0)
    dist = np.hypot(*(a + t[:, None] * d).T)
    dist = np.append(dist, np.inf)
    dist[start[1:] - 1] = np.inf  # the step from one run to the next is no segment
    return dist


# --------------------------------------------------------------------------- selection


def _select_topk(scores: Tensor, valid: Tensor, k: int | None) -> tuple[Tensor, Tensor]:
    """Indices (B, k) of the k best valid entries and their validity; all when k is None.

    Fixed-size (no host sync): with fewer than k valid entries the tail is padding with a
    False mask. Without ``k`` the order and size of the input are kept.
    """
    batch, n = scores.shape
    if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 0):
        raise ValueError(
            f"`max_lanes` / `max_agents` must be a non-negative int or None, got {k!r}"
        )
    if k is None or k >= n:
        idx = torch.arange(n, device=scores.device).expand(batch, n)
        return idx, valid
    key = torch.where(valid, scores, torch.full_like(scores, -math.inf))
    _, idx = key.topk(k, dim=1)
    return idx, valid.gather(1, idx)


def _take(x: Tensor, idx: Tensor) -> Tensor:
    """Gather along dim 1 with ``idx`` (B, k), broadcasting over trailing dims."""
    shape = idx.shape + (1,) * (x.dim() - 2)
    return torch.take_along_dim(x, idx.reshape(shape), dim=1)


def _zero_where_invalid(x: Tensor, valid: Tensor) -> Tensor:
    """Replace entries where ``valid`` (broadcast on trailing dims) is False by zero."""
    v = valid.reshape(valid.shape + (1,) * (x.dim() - valid.dim()))
    return torch.where(v, x, torch.zeros_like(x))


def _finite(x: Tensor, keep: int) -> Tensor:
    """All-finite over every dim after the first ``keep`` dims."""
    f = torch.isfinite(x)
    return f.flatten(keep).all(dim=-1) if f.dim() > keep else f


def _last(x: Any, ndim: int, name: str) -> Tensor:
    """The last decoder layer of a stacked tensor or a list of per-layer tensors."""
    if isinstance(x, (list, tuple)):
        x = x[-1]
    if not isinstance(x, Tensor):
        raise TypeError(
            f"`{name}` must be a torch.Tensor or a list of them, got {type(x).__name__}"
        )
    if x.dim() == ndim + 1:
        x = x[-1]
    if x.dim() != ndim:
        raise ValueError(
            f"`{name}` must have {ndim} dims (or {ndim + 1} with decoder layers first), "
            f"got shape {tuple(x.shape)}"
        )
    return x


def _squeeze_to(name: str, x: Tensor, ndim: int) -> Tensor:
    """Drop singleton dims after the batch dim until ``x`` has ``ndim`` dims.

    VAD's data pipeline adds them (``ego_fut_trajs`` (B, 1, T, 2), ``ego_fut_masks``
    (B, 1, 1, T), ``ego_fut_cmd`` (B, 1, 1, M)) and its ``loss()`` squeezes them.
    """
    if not isinstance(x, Tensor):
        raise TypeError(f"`{name}` must be a torch.Tensor, got {type(x).__name__}")
    while x.dim() > ndim and x.shape[1] == 1:
        x = x.squeeze(1)
    return x


def convert_lidar_outputs(
    *,
    ego_offsets: Tensor,
    command: Tensor,
    map_points: Tensor,
    lane_scores: Tensor,
    agent_xy: Tensor,
    agent_heading: Tensor,
    agent_size: Tensor,
    agent_class_scores: Tensor,
    agent_offsets: Tensor,
    agent_mode_scores: Tensor,
    gt_offsets: Tensor | None = None,
    gt_masks: Tensor | None = None,
    lane_score_thresh: float = 0.5,
    agent_classes: Sequence[int] | None = None,
    agent_score_thresh: float = 0.5,
    max_lanes: int | None = None,
    max_agents: int | None = None,
    ego_size: tuple[float, float] = NUSCENES_EGO_SIZE,
) -> PGSInputs:
    """Metric LiDAR-frame outputs (x right, y forward) to :class:`PGSInputs`.

    The shared back end of the ``from_*`` adapters, usable directly for any stack that
    plans in a LiDAR-style frame with per-step offsets.

    Args:
        ego_offsets: (B, M, T, 2) ego plans, per-step offsets, one per mode/command.
        command: (B, M) one-hot (or scores) of the mode to supervise; argmax is taken.
        map_points: (B, V, P, 2) map polylines in metres.
        lane_scores: (B, V) probability that each vector is a centerline.
        agent_xy: (B, A, 2) agents' box centres, metres.
        agent_heading: (B, A) agents' headings in the LiDAR frame, radians.
        agent_size: (B, A, 2) agents' (length, width), metres.
        agent_class_scores: (B, A, C) class probabilities (argmax = class, max = score).
        agent_offsets: (B, A, K, T, 2) agents' trajectories, per-step offsets from the
            box centre.
        agent_mode_scores: (B, A, K) probabilities of the agents' modes (the returned
            ``agent_score_type`` is ``"probabilities"``).
        gt_offsets: (B, T, 2) expert trajectory, per-step offsets; optional.
        gt_masks: (B, T) valid expert steps (bool or 0/1 floats); optional.
        lane_score_thresh: vectors with ``lane_scores >= lane_score_thresh`` are lanes.
        agent_classes: class indices that count as agents; None: every class.
        agent_score_thresh: agents whose class score is at least this are kept.
        max_lanes: keep the ``max_lanes`` best-scoring lanes (fixed size); None: all V.
        max_agents: keep the ``max_agents`` best-scoring agents; None: all A.
        ego_size: (length, width) of the ego, metres.

    Returns:
        The :class:`PGSInputs` in the library frame.

    Shape:
        - ego_offsets: (B, M, T, 2); command: (B, M)
        - map_points: (B, V, P, 2); lane_scores: (B, V)
        - agent_xy: (B, A, 2); agent_heading: (B, A); agent_size: (B, A, 2)
        - agent_class_scores: (B, A, C); agent_offsets: (B, A, K, T, 2)
        - agent_mode_scores: (B, A, K); gt_offsets: (B, T, 2); gt_masks: (B, T)
    """
    tensors = {
        "ego_offsets": ego_offsets, "command": command, "map_points": map_points,
        "lane_scores": lane_scores, "agent_xy": agent_xy, "agent_heading": agent_heading,
        "agent_size": agent_size, "agent_class_scores": agent_class_scores,
        "agent_offsets": agent_offsets, "agent_mode_scores": agent_mode_scores,
        "gt_offsets": gt_offsets, "gt_masks": gt_masks,
    }  # fmt: skip
    _check_lidar_outputs(tensors)
    ego_length, ego_width = _check_ego_size(tuple(ego_size))
    # Ego plan: differentiable, commanded mode picked with a gather (no host sync).
    ego_modes = lidar_to_library(ego_offsets.cumsum(dim=-2))
    cmd = command.argmax(dim=-1)
    ego_traj = torch.take_along_dim(ego_modes, cmd[:, None, None, None], dim=1).squeeze(1)
    gt_traj, gt_mask = _expert(gt_offsets, gt_masks)
    lanes = _select_lanes(map_points, lane_scores, lane_score_thresh, max_lanes)
    ok = _agent_ok(agent_class_scores, agent_score_thresh, agent_classes)
    agents = _select_agents(
        ok, agent_xy, agent_heading, agent_size, agent_offsets, agent_mode_scores, max_agents
    )
    return PGSInputs(
        *lanes, ego_traj=ego_traj, ego_traj_modes=ego_modes, command=cmd, gt_traj=gt_traj,
        gt_mask=gt_mask, **agents, ego_size=(ego_length, ego_width),
        agent_score_type="probabilities",
    )  # fmt: skip


_SPECS = {
    "ego_offsets": "B M T 2", "command": "B M", "map_points": "B V P 2", "lane_scores": "B V",
    "agent_xy": "B A 2", "agent_heading": "B A", "agent_size": "B A 2",
    "agent_class_scores": "B A C", "agent_offsets": "B A K T 2", "agent_mode_scores": "B A K",
    "gt_offsets": "B T 2", "gt_masks": "B T",
}  # fmt: skip
_FLOATING = ("ego_offsets", "map_points", "agent_xy", "agent_offsets")


def _check_lidar_outputs(tensors: dict[str, Tensor | None]) -> None:
    """Shapes, dtypes and devices of :func:`convert_lidar_outputs`' inputs."""
    dims = Dims()
    for name, spec in _SPECS.items():
        dims.optional(name, tensors[name], spec)
    for name in _FLOATING:
        check_floating(name, tensors[name])  # type: ignore[arg-type]  # required, checked above
    ref = tensors["ego_offsets"]
    assert ref is not None
    check_same_device("ego_offsets", ref, **tensors)


def _expert(gt_offsets: Tensor | None, gt_masks: Tensor | None) -> tuple[Tensor | None, ...]:
    """Expert positions (a label, detached) and their validity, or ``(None, None)``."""
    if gt_offsets is None:
        return None, None
    gt_traj = lidar_to_library(gt_offsets.detach().cumsum(dim=-2))
    if gt_masks is None:
        gt_mask = torch.ones(gt_traj.shape[:2], dtype=torch.bool, device=gt_traj.device)
    else:
        gt_mask = gt_masks > 0.5 if gt_masks.dtype != torch.bool else gt_masks
    gt_mask = gt_mask & _finite(gt_traj, 2)
    return _zero_where_invalid(gt_traj, gt_mask), gt_mask


def _select_lanes(
    map_points: Tensor, lane_scores: Tensor, thresh: float, max_lanes: int | None
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Centerline-class vectors by score, fixed-size top-k: the five lane fields."""
    pts = map_points.detach()
    scores = lane_scores.detach()
    point_ok = torch.isfinite(pts).all(dim=-1)
    lane_ok = (scores >= thresh) & torch.isfinite(scores) & point_ok.any(dim=-1)
    lane_index, lane_mask = _select_topk(scores, lane_ok, max_lanes)
    centerlines = lidar_to_library(_take(pts, lane_index))
    point_mask = _take(point_ok, lane_index) & lane_mask[..., None]
    centerlines = _zero_where_invalid(centerlines, point_mask)
    sel_scores = _zero_where_invalid(_take(scores, lane_index), lane_mask)
    return centerlines, lane_mask, point_mask, sel_scores, lane_index


def _agent_ok(
    class_scores: Tensor, thresh: float, agent_classes: Sequence[int] | None
) -> tuple[Tensor, Tensor]:
    """``(score, ok)`` per agent: the best class score and whether it is an allowed agent."""
    cls_scores = class_scores.detach()
    a_score, a_class = cls_scores.max(dim=-1)
    agent_ok = (a_score >= thresh) & torch.isfinite(a_score)
    if agent_classes is None:
        return a_score, agent_ok
    num_classes = cls_scores.shape[-1]
    cls_list = sorted({int(c) for c in agent_classes})
    if any(c < 0 or c >= num_classes for c in cls_list):
        raise ValueError(f"`agent_classes` must be indices in [0, {num_classes}), got {cls_list}")
    # Comparisons with Python ints: no host-to-device copy of a class table.
    allowed = torch.zeros_like(agent_ok)
    for c in cls_list:  # a handful of classes, not a loop over data
        allowed = allowed | (a_class == c)
    return a_score, agent_ok & allowed


def _select_agents(
    score_ok: tuple[Tensor, Tensor],
    agent_xy: Tensor,
    agent_heading: Tensor,
    agent_size: Tensor,
    agent_offsets: Tensor,
    agent_mode_scores: Tensor,
    max_agents: int | None,
) -> dict[str, Tensor]:
    """Allowed agents with finite geometry, fixed-size top-k: the agent fields."""
    a_score, agent_ok = score_ok
    xy = agent_xy.detach()
    positions = xy[:, :, None, None, :] + agent_offsets.detach().cumsum(dim=-2)
    heading = lidar_heading_to_library(agent_heading.detach())
    size = agent_size.detach()
    mode_scores = agent_mode_scores.detach()
    finite = _finite(positions, 2) & torch.isfinite(heading) & _finite(size, 2)
    agent_ok = agent_ok & finite & _finite(mode_scores, 2)
    index, mask = _select_topk(a_score, agent_ok, max_agents)
    return {
        "agent_traj": _zero_where_invalid(lidar_to_library(_take(positions, index)), mask),
        "agent_size": _zero_where_invalid(_take(size, index), mask),
        "agent_mask": mask,
        "agent_scores": _zero_where_invalid(_take(mode_scores, index), mask),
        "agent_start_xy": _zero_where_invalid(lidar_to_library(_take(xy, index)), mask),
        "agent_start_heading": _zero_where_invalid(_take(heading, index), mask),
        "agent_index": index,
    }


# --------------------------------------------------------------------------- VAD


def from_vad(
    outs: Mapping[str, Any],
    ego_fut_trajs: Tensor | None = None,
    ego_fut_masks: Tensor | None = None,
    ego_fut_cmd: Tensor | None = None,
    *,
    centerline_class: int,
    pc_range: Sequence[float] = VAD_PC_RANGE,
    map_score_thresh: float = 0.5,
    agent_classes: Sequence[int] | None = NUSCENES_AGENT_CLASSES,
    agent_score_thresh: float = 0.5,
    max_lanes: int | None = None,
    max_agents: int | None = None,
    ego_size: tuple[float, float] = NUSCENES_EGO_SIZE,
) -> PGSInputs:
    """VAD head outputs (``VADHead.forward``'s dict) and GT batch fields to PGS inputs.

    Reads the last decoder layer of ``all_cls_scores`` (B, A, C) logits, ``all_bbox_preds``
    (B, A, 10) ``(cx, cy, log w, log l, cz, log h, sin, cos, vx, vy)`` with the centre in
    metres, ``all_traj_preds`` (B, A, K*T*2 or K, T*2) per-step offsets,
    ``all_traj_cls_scores`` (B, A, K) logits, ``map_all_pts_preds`` (B, V, P, 2) in
    ``[0, 1]`` of ``pc_range``, ``map_all_cls_scores`` (B, V, C) logits, and
    ``ego_fut_preds`` (B, M, T, 2) per-step offsets. Sigmoids are applied as VAD does.

    The released nuScenes VAD predicts ``['divider', 'ped_crossing', 'boundary']``, no
    centerlines: PGS needs a map head with a centerline class, whose index is
    ``centerline_class`` (3 on Bench2Drive, see :func:`from_bench2drive`).

    Args:
        outs: the dict returned by ``VADHead.forward`` (decoder layers stacked first, or
            already the last layer).
        ego_fut_trajs: (B, T, 2) expert per-step offsets (VAD's ``ego_fut_gt``; extra
            singleton dims such as (B, 1, T, 2) are squeezed).
        ego_fut_masks: (B, T) valid expert steps (or (B, 1, 1, T)).
        ego_fut_cmd: (B, M) one-hot command (or (B, 1, 1, M)); required, it picks the
            ego mode.
        centerline_class: index of the centerline class in the map head.
        pc_range: VAD's ``point_cloud_range``.
        map_score_thresh: centerline probability threshold (VAD's ``map_thresh`` is 0.5).
        agent_classes: class indices that count as agents; None: all classes.
        agent_score_thresh: agent class-score threshold (VAD's ``agent_thresh`` is 0.5).
        max_lanes: keep at most this many best-scoring lanes (fixed size).
        max_agents: keep at most this many best-scoring agents (fixed size).
        ego_size: (length, width), :data:`NUSCENES_EGO_SIZE` by default.

    Returns:
        :class:`PGSInputs` in the library frame.
    """
    if ego_fut_cmd is None:
        raise ValueError("`ego_fut_cmd` is required: it selects the supervised ego mode")
    ego = _last(outs["ego_fut_preds"], 4, "outs['ego_fut_preds']")
    cmd = _squeeze_to("ego_fut_cmd", ego_fut_cmd, 2)
    map_pts = _last(outs["map_all_pts_preds"], 4, "outs['map_all_pts_preds']")
    map_cls = _last(outs["map_all_cls_scores"], 3, "outs['map_all_cls_scores']")
    boxes = _last(outs["all_bbox_preds"], 3, "outs['all_bbox_preds']")
    cls = _last(outs["all_cls_scores"], 3, "outs['all_cls_scores']")
    traj_cls = _last(outs["all_traj_cls_scores"], 3, "outs['all_traj_cls_scores']")
    traj = _vad_agent_trajs(outs["all_traj_preds"], traj_cls)
    _check_centerline_class(centerline_class, map_cls)
    Dims().check("outs['all_bbox_preds']", boxes, "B A 10")
    gt = None if ego_fut_trajs is None else _squeeze_to("ego_fut_trajs", ego_fut_trajs, 3)
    masks = None if ego_fut_masks is None else _squeeze_to("ego_fut_masks", ego_fut_masks, 2)
    length = _exp_size(boxes[..., 3])
    width = _exp_size(boxes[..., 2])
    heading = mmdet3d_yaw_to_heading(torch.atan2(boxes[..., 6], boxes[..., 7]))
    return convert_lidar_outputs(
        ego_offsets=ego,
        command=cmd,
        map_points=denormalize_points(map_pts.detach(), pc_range),
        lane_scores=map_cls.detach().sigmoid()[..., centerline_class],
        agent_xy=boxes[..., 0:2],
        agent_heading=heading,
        agent_size=torch.stack((length, width), dim=-1),
        agent_class_scores=cls.detach().sigmoid(),
        agent_offsets=traj,
        agent_mode_scores=traj_cls.detach().sigmoid(),
        gt_offsets=gt,
        gt_masks=masks,
        lane_score_thresh=map_score_thresh,
        agent_classes=agent_classes,
        agent_score_thresh=agent_score_thresh,
        max_lanes=max_lanes,
        max_agents=max_agents,
        ego_size=ego_size,
    )


def _vad_agent_trajs(traj: Any, traj_cls: Tensor) -> Tensor:
    """VAD's ``all_traj_preds`` as (B, A, K, T, 2) per-step offsets.

    Accepts the stacked decoder layers (n, B, A, K, T*2) as ``VADHead.forward`` returns
    them, one layer (B, A, K, T*2) or (B, A, K*T*2), or already (B, A, K, T, 2).
    """
    if isinstance(traj, (list, tuple)):
        traj = traj[-1]
    if not isinstance(traj, Tensor):
        raise TypeError(
            f"`outs['all_traj_preds']` must be a torch.Tensor, got {type(traj).__name__}"
        )
    if traj.dim() == 6 or (traj.dim() == 5 and traj.shape[-1] != 2):
        traj = traj[-1]
    batch, agents, modes = traj_cls.shape
    if traj.dim() not in (3, 4, 5) or tuple(traj.shape[:2]) != (batch, agents):
        raise ValueError(
            "`outs['all_traj_preds']` must have shape (B, A, K, T*2) = "
            f"({batch}, {agents}, {modes}, T*2) (decoder layers first allowed), "
            f"got {tuple(traj.shape)}"
        )
    return traj.reshape(batch, agents, modes, -1, 2)


def from_bench2drive(
    outs: Mapping[str, Any],
    ego_fut_trajs: Tensor | None = None,
    ego_fut_masks: Tensor | None = None,
    ego_fut_cmd: Tensor | None = None,
    *,
    centerline_class: int = BENCH2DRIVE_CENTERLINE_CLASS,
    pc_range: Sequence[float] = VAD_PC_RANGE,
    map_score_thresh: float = 0.5,
    agent_classes: Sequence[int] | None = BENCH2DRIVE_AGENT_CLASSES,
    agent_score_thresh: float = 0.5,
    max_lanes: int | None = None,
    max_agents: int | None = None,
    ego_size: tuple[float, float] = BENCH2DRIVE_EGO_SIZE,
) -> PGSInputs:
    """VAD on Bench2Drive (Bench2DriveZoo) to PGS inputs: :func:`from_vad` with its defaults.

    Bench2DriveZoo's VAD head is VAD's; the differences are the dataset's: six one-hot
    commands (CARLA RoadOption 1..6 shifted to 0..5, VOID mapped to LANEFOLLOW), map
    classes :data:`BENCH2DRIVE_MAP_CLASSES` with centerlines at index 3 (``Center``),
    detection classes :data:`BENCH2DRIVE_CLASSES`, and the Lincoln MKZ ego
    :data:`BENCH2DRIVE_EGO_SIZE`. Steps are 0.5 s (``sample_interval=5`` at 10 Hz), so
    the paper's 2 s label horizon is ``horizon=4``.

    Args and returns: as :func:`from_vad`.
    """
    return from_vad(
        outs,
        ego_fut_trajs,
        ego_fut_masks,
        ego_fut_cmd,
        centerline_class=centerline_class,
        pc_range=pc_range,
        map_score_thresh=map_score_thresh,
        agent_classes=agent_classes,
        agent_score_thresh=agent_score_thresh,
        max_lanes=max_lanes,
        max_agents=max_agents,
        ego_size=ego_size,
    )


# --------------------------------------------------------------------------- SparseDrive


def from_sparsedrive(
    det_output: Mapping[str, Any],
    map_output: Mapping[str, Any],
    motion_output: Mapping[str, Any],
    planning_output: Mapping[str, Any],
    gt_ego_fut_trajs: Tensor | None = None,
    gt_ego_fut_masks: Tensor | None = None,
    gt_ego_fut_cmd: Tensor | None = None,
    *,
    centerline_class: int,
    map_score_thresh: float = 0.5,
    agent_classes: Sequence[int] | None = NUSCENES_AGENT_CLASSES,
    agent_score_thresh: float = 0.5,
    max_lanes: int | None = None,
    max_agents: int | None = None,
    ego_size: tuple[float, float] = NUSCENES_EGO_SIZE,
) -> PGSInputs:
    """SparseDrive head outputs (``MotionPlanningHead`` and the det/map heads) to PGS inputs.

    Reads the last decoder layer of: ``det_output["classification"]`` (B, A, C) logits and
    ``det_output["prediction"]`` (B, A, 11) ``(x, y, z, log l, log w, log h, sin h, cos h,
    vx, vy, vz)`` (SparseDrive's converter stores ``dims[:, [1, 0, 2]]``, length first,
    and the plain LiDAR heading); ``map_output["classification"]`` (B, V, C) logits and
    ``map_output["prediction"]`` (B, V, P*2) in metres; ``motion_output["classification"]``
    (B, A, K) logits and ``["prediction"]`` (B, A, K, T_m, 2) per-step offsets (the first
    T ego steps are used); ``planning_output["classification"]`` (B, 1, 3*M) logits and
    ``["prediction"]`` (B, 1, 3*M, T, 2) per-step offsets, grouped by the 3 commands. The
    ego plan is the commanded group's best-scoring mode (as SparseDrive's decoder picks
    it); ``ego_traj_modes`` holds the commanded group's M modes.

    The released nuScenes model has map classes ``['ped_crossing', 'divider', 'boundary']``:
    PGS needs a head with a centerline class, whose index is ``centerline_class``.

    Args:
        det_output: the detection head's output dict (``classification``, ``prediction``).
        map_output: the map head's output dict (``classification``, ``prediction``).
        motion_output: the motion head's output dict (``classification``, ``prediction``).
        planning_output: the planning output dict (``classification``, ``prediction``).
        gt_ego_fut_trajs: (B, T, 2) expert per-step offsets.
        gt_ego_fut_masks: (B, T) valid expert steps.
        gt_ego_fut_cmd: (B, 3) one-hot command (right, left, straight); required.
        centerline_class: index of the centerline class in the map head.
        map_score_thresh: centerline probability threshold.
        agent_classes: class indices that count as agents; None: all classes.
        agent_score_thresh: agent class-score threshold.
        max_lanes: keep at most this many best-scoring lanes (fixed size).
        max_agents: keep at most this many best-scoring agents (fixed size).
        ego_size: (length, width), :data:`NUSCENES_EGO_SIZE` by default.

    Returns:
        :class:`PGSInputs` in the library frame.
    """
    if gt_ego_fut_cmd is None:
        raise ValueError("`gt_ego_fut_cmd` is required: it selects the supervised ego mode")
    det_cls = _last(det_output["classification"], 3, "det_output['classification']")
    det_box = _last(det_output["prediction"], 3, "det_output['prediction']")
    map_cls = _last(map_output["classification"], 3, "map_output['classification']")
    map_pts = _last(map_output["prediction"], 3, "map_output['prediction']")
    mot_cls = _last(motion_output["classification"], 3, "motion_output['classification']")
    mot_reg = _last(motion_output["prediction"], 5, "motion_output['prediction']")
    plan_cls = _last(planning_output["classification"], 3, "planning_output['classification']")
    # (B, 1, 3*M, T, 2) per layer: 5-D, so a stacked tensor of layers is 6-D.
    plan_reg = _last(planning_output["prediction"], 5, "planning_output['prediction']")
    cmd = _squeeze_to("gt_ego_fut_cmd", gt_ego_fut_cmd, 2)
    _check_centerline_class(centerline_class, map_cls)
    if det_box.shape[-1] < 8:
        raise ValueError(
            f"`det_output['prediction']` must have shape (B, A, 11), got {tuple(det_box.shape)}"
        )
    batch, num_cmd = cmd.shape
    Dims().check("planning_output['prediction']", plan_reg, f"{batch} 1 N T 2")
    steps = plan_reg.shape[-2]
    plan_reg = plan_reg.reshape(batch, num_cmd, -1, steps, 2)
    plan_cls = plan_cls.reshape(batch, num_cmd, -1)
    c = cmd.argmax(dim=-1)
    group = torch.take_along_dim(plan_reg, c[:, None, None, None, None], dim=1).squeeze(1)
    group_cls = torch.take_along_dim(plan_cls, c[:, None, None], dim=1).squeeze(1)
    best = group_cls.detach().argmax(dim=-1)
    one_hot = torch.nn.functional.one_hot(best, group.shape[1]).to(group.dtype)
    gt = None if gt_ego_fut_trajs is None else _squeeze_to("gt_ego_fut_trajs", gt_ego_fut_trajs, 3)
    masks = (
        None if gt_ego_fut_masks is None else _squeeze_to("gt_ego_fut_masks", gt_ego_fut_masks, 2)
    )
    return convert_lidar_outputs(
        ego_offsets=group,
        command=one_hot,
        map_points=map_pts.detach().reshape(map_pts.shape[0], map_pts.shape[1], -1, 2),
        lane_scores=map_cls.detach().sigmoid()[..., centerline_class],
        agent_xy=det_box[..., 0:2],
        agent_heading=torch.atan2(det_box[..., 6], det_box[..., 7]),
        agent_size=_exp_size(det_box[..., 3:5]),
        agent_class_scores=det_cls.detach().sigmoid(),
        agent_offsets=mot_reg[..., :steps, :],
        agent_mode_scores=mot_cls.detach().sigmoid(),
        gt_offsets=gt,
        gt_masks=masks,
        lane_score_thresh=map_score_thresh,
        agent_classes=agent_classes,
        agent_score_thresh=agent_score_thresh,
        max_lanes=max_lanes,
        max_agents=max_agents,
        ego_size=ego_size,
    )


MAX_AGENT_SIZE = 50.0
"""Largest decoded agent length or width, metres (a log-size is clamped at its log): an
untrained head's log-size of 50 would otherwise decode to 5e21 m and an infinite loss."""


def _exp_size(log_size: Tensor) -> Tensor:
    """``exp`` of a box log-size, clamped to :data:`MAX_AGENT_SIZE`."""
    return log_size.clamp(max=math.log(MAX_AGENT_SIZE)).exp()


def _check_centerline_class(centerline_class: int, map_cls: Tensor) -> None:
    if isinstance(centerline_class, bool) or not isinstance(centerline_class, int):
        raise TypeError(f"`centerline_class` must be an int, got {type(centerline_class).__name__}")
    if not 0 <= centerline_class < map_cls.shape[-1]:
        raise ValueError(
            f"`centerline_class` must be in [0, {map_cls.shape[-1]}) for map scores of shape "
            f"{tuple(map_cls.shape)}, got {centerline_class}"
        )
