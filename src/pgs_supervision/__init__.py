"""pgs-supervision: perception-guided self-supervision for end-to-end driving planners.

Implements "Prioritizing Perception-Guided Self-Supervision" (PGS, NeurIPS 2025): a
planner's own perception outputs -- lane centerlines and other agents' predicted motion --
supervise its ego trajectory (MTPS: target-lane classification, STPS: centerline-snapped
regression target, NTPS: a hinge on future box overlaps found with the SAT).

Glossary of shapes: B batch, L lanes, P points per polyline, T future steps, A agents,
K modes. Frame: right-handed 2-D, metres, headings counter-clockwise from +x; a point is
on the LEFT of the ego when ``(p - ego) x (cos h, sin h) < 0``.
"""

from .inputs import AgentForecast, EgoStart, PGSInputs
from .losses import (
    BENCH2DRIVE_EGO_SIZE,
    MTPSLoss,
    NTPSLoss,
    PGSLoss,
    PGSLossOutput,
    STPSLoss,
    mtps_loss,
    ntps_hinge,
    ntps_loss,
    pgs_loss,
    stps_loss,
)
from .sat import (
    FirstCollision,
    box_corners,
    box_overlap,
    box_separation,
    first_collision,
    sat_overlap,
    sat_separation,
    trajectory_boxes,
    trajectory_headings,
)
from .targets import (
    IGNORE_INDEX,
    LaneClassCounter,
    LaneSlot,
    RelevantLanes,
    Snapped,
    filter_relevant_lanes,
    gather_lane_features,
    inverse_frequency_weights,
    label_target_lane,
    snap_to_centerline,
    stps_targets,
)

__version__ = "0.1.0"

__all__ = [
    "BENCH2DRIVE_EGO_SIZE",
    "IGNORE_INDEX",
    "AgentForecast",
    "EgoStart",
    "FirstCollision",
    "LaneClassCounter",
    "LaneSlot",
    "MTPSLoss",
    "NTPSLoss",
    "PGSInputs",
    "PGSLoss",
    "PGSLossOutput",
    "RelevantLanes",
    "STPSLoss",
    "Snapped",
    "__version__",
    "box_corners",
    "box_overlap",
    "box_separation",
    "filter_relevant_lanes",
    "first_collision",
    "gather_lane_features",
    "inverse_frequency_weights",
    "label_target_lane",
    "mtps_loss",
    "ntps_hinge",
    "ntps_loss",
    "pgs_loss",
    "sat_overlap",
    "sat_separation",
    "snap_to_centerline",
    "stps_loss",
    "stps_targets",
    "trajectory_boxes",
    "trajectory_headings",
]
