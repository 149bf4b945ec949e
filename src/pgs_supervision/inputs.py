"""Named groups of loss inputs: agent forecasts, the ego start state, adapter outputs.

The losses take many tensors that always travel together. They are grouped here so a
call stays short and the meaning of each tensor (e.g. whether agent mode scores are
logits or probabilities) travels with it:

* :class:`AgentForecast`: the other agents' predicted motion, sizes, masks, mode scores
  (with their ``score_type``) and current states;
* :class:`EgoStart`: the ego's current position and heading;
* :class:`PGSInputs`: everything an adapter (``pgs_supervision.adapters.from_vad`` ...)
  reads from a planner stack, in the library frame. ``PGSLoss``, ``pgs_loss`` and
  ``ntps_loss`` accept it directly.

Glossary: B batch, L lanes, P points, A agents, K modes, T steps, M ego modes.
"""

from __future__ import annotations

from typing import NamedTuple

from torch import Tensor

__all__ = ["SCORE_TYPES", "AgentForecast", "EgoStart", "PGSInputs"]

SCORE_TYPES = ("logits", "probabilities")
"""What agent mode scores mean: ``"logits"`` (softmax over K gives the mode
probabilities) or ``"probabilities"`` (each in [0, 1], e.g. VAD's and SparseDrive's
per-mode sigmoids; normalised over K where weights are needed)."""


class AgentForecast(NamedTuple):
    """The other agents' predicted motion, as the NTPS loss reads it.

    Attributes:
        traj: (B, A, T, 2) or (B, A, K, T, 2) future box centres, metres, library frame.
        size: (B, A, 2) (length, width), metres.
        mask: (B, A) bool, True for real agents; ``None``: all real.
        scores: (B, A, K) mode scores; their meaning is ``score_type``.
        score_type: ``"logits"`` or ``"probabilities"`` (:data:`SCORE_TYPES`).
        start_xy: (B, A, 2) current box centres; ``None``: extrapolated backwards.
        start_heading: (B, A) current headings, radians; ``None``: the first offset's.

    Example:
        >>> import torch
        >>> agents = AgentForecast(torch.zeros(2, 4, 6, 2), torch.ones(2, 4, 2))
        >>> agents.score_type
        'logits'
    """

    traj: Tensor
    size: Tensor
    mask: Tensor | None = None
    scores: Tensor | None = None
    score_type: str = "logits"
    start_xy: Tensor | None = None
    start_heading: Tensor | None = None


class EgoStart(NamedTuple):
    """The ego's current state, where its first future box is oriented from.

    Attributes:
        xy: (B, 2) current position, metres; ``None``: the origin (ego-centred frame).
        heading: (B,) current heading, radians counter-clockwise from +x; ``None``: 0.
    """

    xy: Tensor | None = None
    heading: Tensor | None = None


class PGSInputs(NamedTuple):
    """A planner's outputs in the library frame, ready for the PGS targets and losses.

    Perception fields (lanes, agents) are detached; ``ego_traj`` and ``ego_traj_modes``
    keep the gradient of the planner's prediction. Invalid entries are zeros with a False
    mask (never NaN). Indices refer to the stack's own query order, so per-query features
    can be gathered with the same selection: ``features.gather(1, lane_index[..., None]
    .expand(-1, -1, D))``.

    Pass it to the losses as is: ``PGSLoss()(lane_logits, inputs, lanes)`` reads the
    expert trajectory, the agents (:attr:`agents`, with ``score_type``), the ego start and
    ``ego_size`` from it.

    Attributes:
        centerlines: (B, L, P, 2) centerline polylines, metres, library frame.
        lane_mask: (B, L) bool, centerline-class vectors scoring at least the threshold.
        point_mask: (B, L, P) bool, finite points of valid lanes.
        lane_scores: (B, L) centerline-class probability of each selected vector.
        lane_index: (B, L) long, index of each lane among the stack's map vectors.
        ego_traj: (B, T, 2) the ego plan of the commanded mode, positions.
        ego_traj_modes: (B, M, T, 2) every ego mode of the stack, positions.
        command: (B,) long, the driving command (index of the one-hot ``cmd``).
        gt_traj: (B, T, 2) expert trajectory, positions; None when no GT was given.
        gt_mask: (B, T) bool, valid expert steps; None when no GT was given.
        agent_traj: (B, A, K, T, 2) agents' future centres, absolute positions.
        agent_size: (B, A, 2) agents' (length, width), metres.
        agent_mask: (B, A) bool, agents of an allowed class scoring at least the threshold.
        agent_scores: (B, A, K) mode scores of each agent's trajectories, of type
            ``agent_score_type``.
        agent_start_xy: (B, A, 2) agents' current box centres.
        agent_start_heading: (B, A) agents' current headings, radians.
        agent_index: (B, A) long, index of each agent among the stack's queries.
        ego_size: (length, width) of the ego in metres; the losses use it.
        agent_score_type: what ``agent_scores`` are; the adapters give
            ``"probabilities"`` (the stacks' per-mode sigmoids).
    """

    centerlines: Tensor
    lane_mask: Tensor
    point_mask: Tensor
    lane_scores: Tensor
    lane_index: Tensor
    ego_traj: Tensor
    ego_traj_modes: Tensor
    command: Tensor
    gt_traj: Tensor | None
    gt_mask: Tensor | None
    agent_traj: Tensor
    agent_size: Tensor
    agent_mask: Tensor
    agent_scores: Tensor
    agent_start_xy: Tensor
    agent_start_heading: Tensor
    agent_index: Tensor
    ego_size: tuple[float, float]
    agent_score_type: str = "probabilities"

    @property
    def agents(self) -> AgentForecast:
        """The agent fields as an :class:`AgentForecast` (scores of ``agent_score_type``)."""
        return AgentForecast(
            traj=self.agent_traj,
            size=self.agent_size,
            mask=self.agent_mask,
            scores=self.agent_scores,
            score_type=self.agent_score_type,
            start_xy=self.agent_start_xy,
            start_heading=self.agent_start_heading,
        )

    @property
    def ego_start(self) -> EgoStart:
        """The adapters' frame is ego-centred: the ego starts at the origin, heading 0."""
        return EgoStart()


# pdoc resolves the generated ``__new__``'s string annotations in the module it names;
# namedtuple names a synthetic one, where ``Tensor`` is undefined.
for _cls in (AgentForecast, EgoStart, PGSInputs):
    _cls.__new__.__module__ = __name__
