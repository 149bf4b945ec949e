"""highway-env's world frame and the library's ego frame; the only conversions.

highway-env draws its world with y pointing *down* (a positive lateral offset is to the
right of travel, headings turn clockwise on screen). Everything this world hands to the
planner and to :mod:`pgs_supervision` is in the library's right-handed **ego frame**::

        y (left)
        ^
        |      ego at the origin, heading 0 along +x
        +-----> x (forward)

:func:`world_to_ego` converts points, :func:`vector_to_ego` offsets and velocities,
:func:`heading_to_ego` headings; :func:`ego_to_world` takes plans back.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ego_to_world", "heading_to_ego", "vector_to_ego", "world_to_ego"]


def world_to_ego(xy: np.ndarray, ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """Converts highway-env world points to the right-handed ego frame.

    Flips y (highway-env is y-down), then translates to the ego centre and rotates so the
    ego heading is 0: x forward, y left.

    Args:
        xy: (..., 2) world points (highway-env frame), metres.
        ego_xy: (2,) ego centre in the world frame.
        ego_heading: ego heading in highway-env's convention (clockwise on screen), rad.

    Returns:
        (..., 2) float64 points in the ego frame.
    """
    d = np.asarray(xy, dtype=np.float64) - np.asarray(ego_xy, dtype=np.float64)
    return vector_to_ego(d, ego_heading)


def vector_to_ego(v: np.ndarray, ego_heading: float) -> np.ndarray:
    """Converts world vectors (offsets, velocities) to the ego frame (no translation).

    Shape:
        v (..., 2) -> (..., 2).
    """
    v = np.asarray(v, dtype=np.float64)
    h = -ego_heading  # right-handed heading of the ego
    c, s = math.cos(h), math.sin(h)
    x, y = v[..., 0], -v[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], axis=-1)


def heading_to_ego(heading: np.ndarray | float, ego_heading: float) -> np.ndarray:
    """World headings (highway-env convention) to ego-frame headings, wrapped to [-pi, pi)."""
    h = -(np.asarray(heading, dtype=np.float64) - ego_heading)
    return (h + math.pi) % (2.0 * math.pi) - math.pi


def ego_to_world(xy: np.ndarray, ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """The inverse of :func:`world_to_ego`.

    Args:
        xy: (..., 2) points in the ego frame (x forward, y left), metres.
        ego_xy: (2,) ego centre, highway-env world frame.
        ego_heading: ego heading, highway-env convention, rad.

    Returns:
        (..., 2) float64 points in highway-env's (y-down) world frame.
    """
    p = np.asarray(xy, dtype=np.float64)
    h = -float(ego_heading)  # right-handed heading
    c, s = math.cos(h), math.sin(h)
    x = c * p[..., 0] - s * p[..., 1]
    y = s * p[..., 0] + c * p[..., 1]
    return np.stack([x, -y], axis=-1) + np.asarray(ego_xy, dtype=np.float64)
