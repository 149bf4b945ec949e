"""A small VAD-like vectorised planner with PGS's Road-Topology-Guided planning head.

The planner works on *perceived* vector inputs (noisy lane centerlines and agent boxes in
the ego frame) instead of camera images, so it trains on two CPU cores in minutes while
keeping the structure of VAD / the paper's baseline (Sec. 3.1):

* map queries: a PointNet/VectorNet-style polyline encoder (per-point MLP, masked
  max-pool, a second MLP on the point features concatenated with the pooled lane feature,
  masked max-pool again), then one self-attention layer among the lanes;
* object queries: an MLP on the agent states;
* the unified motion decoder: the ego query (learned embedding + goal point + command +
  ego state, ``MLP_ego(q_ego (+) g (+) c)``) and ``A x K`` agent-mode queries
  (``MLP_obj(q_obj (+) e_k)``, ``K`` learned intent embeddings) attend to each other
  (self-attention, padded agents masked) and to the map queries (cross-attention, padded
  lanes masked), ``num_layers`` times;
* an agent motion head: ``K`` trajectories per agent (cumulative offsets from the agent's
  centre, ego frame) with mode logits, trained winner-takes-all;
* one of two ego heads:

  - ``"single"``: one trajectory ``MLP_traj_e(q_ego)`` (the paper's baseline head, used by
    the variants base, stps and ntps);
  - ``"topology"``: the paper's Road-Topology-Guided planning head (Sec. 3.2): the
    relevant lanes (CURRENT, LEFT, RIGHT) are picked from the perceived centerlines by
    :func:`pgs_supervision.filter_relevant_lanes`, their map-query features gathered by
    :func:`pgs_supervision.gather_lane_features`, ``H_i = q_ego (+) F_i``, and two MLPs
    give a score and a trajectory per slot. The plan is the trajectory of the best
    valid slot.

Frame: ego frame, x forward, y left, metres, the ego at the origin with heading 0.
Glossary: B batch, L lanes, P points per polyline, A agents, K agent modes, T steps.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pgs_supervision import RelevantLanes, filter_relevant_lanes, gather_lane_features

__all__ = [
    "MODEL_INPUTS",
    "AgentMotionLoss",
    "PlannerConfig",
    "PlannerOutput",
    "VADLikePlanner",
    "agent_motion_loss",
    "load_checkpoint",
    "model_inputs",
    "relevant_lanes",
    "synthetic_batch",
]

#: Batch keys the planner reads (everything else in a batch is a label or metadata).
MODEL_INPUTS = (
    "centerlines",
    "lane_mask",
    "point_mask",
    "agent_states",
    "agent_mask",
    "ego_state",
    "command",
    "goal",
)

HEADS = ("single", "topology")


@dataclass
class PlannerConfig:
    """Hyper-parameters of :class:`VADLikePlanner` (saved with every checkpoint).

    Attributes:
        head: ``"single"`` (one ego trajectory) or ``"topology"`` (PGS's
            Road-Topology-Guided head with three lane slots).
        d_model: width of every query.
        num_heads: attention heads.
        num_layers: layers of the unified motion decoder.
        map_layers: self-attention layers among the map queries.
        num_modes: ``K``, agent motion modes (intent embeddings).
        horizon: ``T``, future steps of every trajectory.
        num_commands: size of the high-level command vocabulary.
        dropout: dropout in attention and feed-forward blocks.
        coord_scale: metres per unit of the normalised input coordinates.
        step_scale: metres per unit of the predicted per-step offsets.
        default_lane_width: lane width (metres) used for the lane filter where
            ``ego_state[:, 3]`` is not a positive finite number.
        max_heading_diff: opt-in heading check of the lane filter (radians, ``None``:
            the paper's filter without it).
        mask_ego_dynamics: zero the yaw rate and acceleration of ``ego_state`` before the
            ego query (the expert's own current controls: the copycat shortcut); speed and
            lane width stay.
    """

    head: str = "single"
    d_model: int = 64
    num_heads: int = 4
    num_layers: int = 2
    map_layers: int = 1
    num_modes: int = 6
    horizon: int = 6
    num_commands: int = 4
    dropout: float = 0.0
    coord_scale: float = 20.0
    step_scale: float = 5.0
    default_lane_width: float = 3.5
    max_heading_diff: float | None = None
    mask_ego_dynamics: bool = False

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise ValueError(f"`head` must be one of {HEADS}, got {self.head!r}")
        if self.d_model % self.num_heads:
            raise ValueError(
                f"`d_model` ({self.d_model}) must be divisible by `num_heads` ({self.num_heads})"
            )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable copy."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PlannerConfig:
        """Build from :meth:`to_dict` output, ignoring unknown keys."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


class PlannerOutput(NamedTuple):
    """Everything the planner predicts for one batch.

    Attributes:
        ego_traj: (B, T, 2) the plan: the single head's trajectory, or the trajectory of
            the highest-scoring valid slot of the topology head.
        ego_modes: (B, M, T, 2) all ego trajectories: M = 1 for the single head, M = 3
            (CURRENT, LEFT, RIGHT) for the topology head.
        lane_logits: (B, 3) slot logits, empty slots filled with the dtype's minimum.
            The single head makes no lane decision: zeros (no gradient).
        lanes: the :class:`~pgs_supervision.RelevantLanes` of the perceived centerlines.
        agent_traj: (B, A, K, T, 2) agent positions in the ego frame.
        agent_logits: (B, A, K) agent mode logits.
        agent_scores: (B, A, K) agent mode probabilities (softmax over K).
        map_features: (B, L, D) map queries (after the map self-attention).
    """

    ego_traj: Tensor
    ego_modes: Tensor
    lane_logits: Tensor
    lanes: RelevantLanes
    agent_traj: Tensor
    agent_logits: Tensor
    agent_scores: Tensor
    map_features: Tensor


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(d_in, d_hidden), nn.LayerNorm(d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out)
    )


def _finite(x: Tensor) -> tuple[Tensor, Tensor]:
    """Replace non-finite entries by 0; return ``(clean, finite_over_last_dim)``."""
    ok = torch.isfinite(x)
    return torch.where(ok, x, torch.zeros_like(x)), ok.all(-1)


def _masked_max(x: Tensor, mask: Tensor, dim: int) -> Tensor:
    """Max over ``dim`` of the entries where ``mask``; 0 where none is valid."""
    neg = torch.finfo(x.dtype).min
    filled = x.masked_fill(~mask.unsqueeze(-1), neg)
    pooled = filled.max(dim=dim).values
    any_valid = mask.any(dim=dim).unsqueeze(-1)
    return torch.where(any_valid, pooled, torch.zeros_like(pooled))


def _attention(mha: nn.MultiheadAttention, x: Tensor, kv: Tensor, pad: Tensor) -> Tensor:
    """``mha(x, kv, kv, key_padding_mask=pad)`` for the planner's short sequences.

    The same parameters and result as a default :class:`torch.nn.MultiheadAttention`
    (batch first, in-projection bias, no ``add_bias_kv``, ``need_weights=False``), written
    as two batched matrix products. PyTorch's fused CPU kernel has a fixed cost per
    (sample, head) that dominates at 7-31 tokens: at the study's shapes (batch 128, 31
    queries, 4 heads) this form takes about a quarter less time forward + backward.
    ``pad`` is True for padding; every row keeps at least one key.

    Shape:
        - x: (B, Q, D); kv: (B, K, D); pad: (B, K) bool
        - output: (B, Q, D)
    """
    b, q, d = x.shape
    k, h = kv.shape[1], mha.num_heads
    dh = d // h
    w, bias = mha.in_proj_weight, mha.in_proj_bias
    if kv is x:
        qh, kh, vh = F.linear(x, w, bias).view(b, q, 3, h, dh).permute(2, 0, 3, 1, 4).unbind(0)
    else:
        qh = F.linear(x, w[:d], bias[:d]).view(b, q, h, dh).transpose(1, 2)
        kh, vh = F.linear(kv, w[d:], bias[d:]).view(b, k, 2, h, dh).permute(2, 0, 3, 1, 4).unbind(0)
    scores = torch.matmul(qh * (1.0 / math.sqrt(dh)), kh.transpose(-1, -2))  # (B, H, Q, K)
    scores = scores.masked_fill(pad[:, None, None, :], float("-inf"))
    attn = scores.softmax(dim=-1)
    if mha.training and mha.dropout > 0:
        attn = F.dropout(attn, p=mha.dropout)
    out = torch.matmul(attn, vh).transpose(1, 2).reshape(b, q, d)
    return mha.out_proj(out)


class _Block(nn.Module):
    """Pre-norm transformer block: self-attention, optional cross-attention, MLP."""

    def __init__(self, d: int, heads: int, dropout: float, cross: bool) -> None:
        super().__init__()
        self.norm_sa = nn.LayerNorm(d)
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.cross = cross
        if cross:
            self.norm_ca = nn.LayerNorm(d)
            self.norm_kv = nn.LayerNorm(d)
            self.cross_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = nn.Sequential(
            nn.Linear(d, 2 * d), nn.ReLU(), nn.Dropout(dropout), nn.Linear(2 * d, d)
        )

    def forward(
        self,
        x: Tensor,
        pad: Tensor,
        memory: Tensor | None = None,
        memory_pad: Tensor | None = None,
    ) -> Tensor:
        # ``pad`` / ``memory_pad``: True = padding (PyTorch's key_padding_mask convention).
        # Every call site keeps at least one unpadded key per row, so no softmax is empty.
        h = self.norm_sa(x)
        x = x + _attention(self.self_attn, h, h, pad)
        if self.cross and memory is not None:
            kv = self.norm_kv(memory)
            h = self.norm_ca(x)
            x = x + _attention(self.cross_attn, h, kv, memory_pad)
        return x + self.ff(self.norm_ff(x))


class PolylineEncoder(nn.Module):
    """PointNet/VectorNet polyline encoder with masked max-pooling.

    Point features are the normalised position and the direction to the next valid point.
    Masked or non-finite points are ignored; a lane without a valid point encodes to
    zeros and is reported invalid.

    On CPU (eager) only the lanes with a valid point are encoded: a batch is padded to
    its widest sample, and in the study's data about a quarter of the padded lanes are
    real, so encoding them all was most of a training step. Elsewhere (CUDA, or under
    ``torch.compile``) every lane slot is encoded, which needs no host synchronisation;
    the two give the same features (``tests/examples`` checks it).

    Args:
        d: feature width.
        coord_scale: metres per unit of the normalised coordinates.
        pack: ``"auto"`` (pack valid lanes on CPU in eager mode), ``True`` or ``False``.
    """

    def __init__(self, d: int, coord_scale: float, pack: bool | str = "auto") -> None:
        super().__init__()
        if pack not in ("auto", True, False):
            raise ValueError(f"`pack` must be 'auto', True or False, got {pack!r}")
        self.coord_scale = coord_scale
        self.pack = pack
        self.point_mlp = _mlp(4, d, d)
        self.point_mlp2 = _mlp(2 * d, d, d)
        self.out = _mlp(d, d, d)

    def _packs(self, x: Tensor) -> bool:
        if self.pack == "auto":
            return x.device.type == "cpu" and not torch.compiler.is_compiling()
        return bool(self.pack)

    def _encode(self, pts: Tensor, valid: Tensor) -> Tensor:
        """Features of polylines ``pts`` (N, P, 2) with valid points ``valid`` (N, P)."""
        pts = torch.where(valid.unsqueeze(-1), pts, torch.zeros_like(pts)) / self.coord_scale
        nxt = torch.cat([pts[:, 1:], pts[:, -1:]], dim=1)
        nxt_valid = torch.cat([valid[:, 1:], valid[:, -1:]], dim=1)
        prev = torch.cat([pts[:, :1], pts[:, :-1]], dim=1)
        direction = torch.where(
            (nxt_valid & valid).unsqueeze(-1), nxt - pts, pts - prev
        ) * valid.unsqueeze(-1)
        h = self.point_mlp(torch.cat([pts, direction * 10.0], dim=-1))  # (N, P, D)
        pooled = _masked_max(h, valid, dim=1)  # (N, D)
        # point_mlp2 on (h (+) pooled), its first layer split so that the pooled half is
        # computed once per lane instead of once per point.
        first = self.point_mlp2[0]
        d = h.shape[-1]
        h = F.linear(h, first.weight[:, :d], first.bias) + F.linear(
            pooled, first.weight[:, d:]
        ).unsqueeze(1)
        h = self.point_mlp2[3](self.point_mlp2[2](self.point_mlp2[1](h)))
        return self.out(_masked_max(h, valid, dim=1))

    def forward(
        self, centerlines: Tensor, lane_mask: Tensor, point_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Encode lanes.

        Shape:
            - centerlines: (B, L, P, 2); lane_mask: (B, L); point_mask: (B, L, P)
            - output: features (B, L, D), lane validity (B, L)
        """
        b, num_lanes, p, _ = centerlines.shape
        pts, finite = _finite(centerlines)
        valid = point_mask & finite & lane_mask.unsqueeze(-1)
        lane_valid = valid.any(-1)
        d = self.out[-1].out_features
        if self._packs(centerlines):
            rows, cols = lane_valid.nonzero(as_tuple=True)
            packed = self._encode(pts[rows, cols], valid[rows, cols])
            feats = packed.new_zeros(b, num_lanes, d).index_put((rows, cols), packed)
            return feats, lane_valid
        feats = self._encode(pts.reshape(b * num_lanes, p, 2), valid.reshape(b * num_lanes, p))
        return feats.reshape(b, num_lanes, d) * lane_valid.unsqueeze(-1), lane_valid


class VADLikePlanner(nn.Module):
    """Unified ego-planning / agent-motion decoder on perceived vector inputs.

    See the module docstring for the architecture. Call it with the keys of
    :data:`MODEL_INPUTS` (``model(**model_inputs(batch))``).

    Args:
        config: a :class:`PlannerConfig`.
    """

    def __init__(self, config: PlannerConfig | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else PlannerConfig()
        self.config = cfg
        d, k, t = cfg.d_model, cfg.num_modes, cfg.horizon
        self.map_encoder = PolylineEncoder(d, cfg.coord_scale)
        self.map_null = nn.Parameter(torch.zeros(1, 1, d))
        self.map_blocks = nn.ModuleList(
            [_Block(d, cfg.num_heads, cfg.dropout, cross=False) for _ in range(cfg.map_layers)]
        )
        # Object queries from the perceived agent states and K intent embeddings.
        self.agent_encoder = _mlp(8, d, d)
        self.mode_embed = nn.Parameter(torch.randn(k, d) * 0.02)
        self.agent_query = _mlp(2 * d, d, d)
        # Ego query: learned embedding (+) goal (+) command (+) ego state.
        self.ego_embed = nn.Parameter(torch.randn(d) * 0.02)
        self.goal_encoder = _mlp(3, d, d)
        self.command_embed = nn.Embedding(cfg.num_commands, d)
        self.state_encoder = _mlp(4, d, d)
        self.ego_query = _mlp(4 * d, d, d)
        self.decoder = nn.ModuleList(
            [_Block(d, cfg.num_heads, cfg.dropout, cross=True) for _ in range(cfg.num_layers)]
        )
        self.agent_traj_head = _mlp(d, d, t * 2)
        self.agent_mode_head = _mlp(d, d, 1)
        if cfg.head == "single":
            self.ego_traj_head = _mlp(d, d, t * 2)
        else:
            self.slot_embed = nn.Parameter(torch.randn(3, d) * 0.02)
            self.slot_score_head = _mlp(2 * d, d, 1)
            self.slot_traj_head = _mlp(2 * d, d, t * 2)

    # ------------------------------------------------------------------ encoders

    def _encode_agents(self, agent_states: Tensor, agent_mask: Tensor) -> tuple[Tensor, Tensor]:
        s, finite = _finite(agent_states)
        valid = agent_mask & finite
        scale = self.config.coord_scale
        feats = torch.stack(
            [
                s[..., 0] / scale,
                s[..., 1] / scale,
                torch.cos(s[..., 2]),
                torch.sin(s[..., 2]),
                s[..., 3] / 5.0,
                s[..., 4] / 2.0,
                s[..., 5] / 10.0,
                s[..., 6] / 10.0,
            ],
            dim=-1,
        ).clamp(-20.0, 20.0)
        return self.agent_encoder(feats) * valid.unsqueeze(-1), valid

    def _ego_query(self, ego_state: Tensor, command: Tensor, goal: Tensor) -> Tensor:
        state, _ = _finite(ego_state)
        if self.config.mask_ego_dynamics:
            state = state * state.new_tensor([1.0, 0.0, 0.0, 1.0])
        state = (state / state.new_tensor([10.0, 0.5, 2.0, 4.0])).clamp(-20.0, 20.0)
        g, _ = _finite(goal)
        dist = torch.linalg.vector_norm(g, dim=-1, keepdim=True)
        goal_feat = torch.cat(
            [g / dist.clamp(min=1.0), torch.log1p(dist) / math.log(100.0)], dim=-1
        )
        cmd = command.clamp(0, self.config.num_commands - 1)
        base = self.ego_embed.expand(goal.shape[0], -1)
        return self.ego_query(
            torch.cat(
                [
                    base,
                    self.goal_encoder(goal_feat),
                    self.command_embed(cmd),
                    self.state_encoder(state),
                ],
                dim=-1,
            )
        )

    # ------------------------------------------------------------------ forward

    def forward(
        self,
        centerlines: Tensor,
        lane_mask: Tensor,
        point_mask: Tensor,
        agent_states: Tensor,
        agent_mask: Tensor,
        ego_state: Tensor,
        command: Tensor,
        goal: Tensor,
    ) -> PlannerOutput:
        """Plan the ego trajectory and predict the agents' motion.

        Args:
            centerlines: (B, L, P, 2) perceived lane centerlines, ego frame, metres.
            lane_mask: (B, L) bool, True for real lanes.
            point_mask: (B, L, P) bool, True for valid points.
            agent_states: (B, A, 7) perceived agents (x, y, heading, length, width, vx, vy).
            agent_mask: (B, A) bool, True for real agents.
            ego_state: (B, 4) (speed, yaw rate, acceleration, lane width).
            command: (B,) long high-level command index.
            goal: (B, 2) goal point, ego frame, metres.

        Returns:
            :class:`PlannerOutput`.

        Shape:
            - ego_traj: (B, T, 2); ego_modes: (B, M, T, 2); lane_logits: (B, 3)
            - agent_traj: (B, A, K, T, 2); agent_logits, agent_scores: (B, A, K)
        """
        cfg = self.config
        batch, num_agents = agent_states.shape[:2]
        k, t = cfg.num_modes, cfg.horizon

        # Map queries, with an always-valid null token so no attention row is empty.
        map_feats, lane_valid = self.map_encoder(centerlines, lane_mask, point_mask)
        null = self.map_null.expand(batch, -1, -1)
        memory = torch.cat([null, map_feats], dim=1)
        memory_pad = torch.cat([lane_valid.new_zeros(batch, 1), ~lane_valid], dim=1)
        for block in self.map_blocks:
            memory = block(memory, memory_pad)
        map_feats = memory[:, 1:] * lane_valid.unsqueeze(-1)

        # Motion queries: ego first, then A x K agent-mode queries.
        agent_feats, agent_valid = self._encode_agents(agent_states, agent_mask)
        modes = self.mode_embed.expand(batch, num_agents, -1, -1)
        agent_q = self.agent_query(
            torch.cat([agent_feats.unsqueeze(2).expand(-1, -1, k, -1), modes], dim=-1)
        ).reshape(batch, num_agents * k, cfg.d_model)
        q_ego = self._ego_query(ego_state, command, goal)
        queries = torch.cat([q_ego.unsqueeze(1), agent_q], dim=1)
        pad = torch.cat(
            [
                agent_valid.new_zeros(batch, 1),
                ~agent_valid.unsqueeze(-1).expand(-1, -1, k).reshape(batch, num_agents * k),
            ],
            dim=1,
        )
        for block in self.decoder:
            queries = block(queries, pad, memory, memory_pad)
        q_ego = queries[:, 0]
        q_agents = queries[:, 1:].reshape(batch, num_agents, k, cfg.d_model)

        # Agent motion head: centre + cumulative offsets, ego frame.
        start, _ = _finite(agent_states[..., :2])
        steps = self.agent_traj_head(q_agents).reshape(batch, num_agents, k, t, 2)
        agent_traj = start[:, :, None, None, :] + cfg.step_scale * steps.cumsum(dim=3)
        agent_logits = self.agent_mode_head(q_agents).squeeze(-1)
        agent_logits = agent_logits.masked_fill(~agent_valid.unsqueeze(-1), 0.0)
        agent_scores = agent_logits.softmax(dim=-1)

        # Relevant lanes of the perceived centerlines (a label: no gradient).
        lanes = relevant_lanes(
            centerlines,
            lane_mask,
            point_mask,
            ego_state,
            default_lane_width=cfg.default_lane_width,
            max_heading_diff=cfg.max_heading_diff,
        )

        if cfg.head == "single":
            ego_steps = self.ego_traj_head(q_ego).reshape(batch, 1, t, 2)
            ego_modes = cfg.step_scale * ego_steps.cumsum(dim=2)
            ego_traj = ego_modes[:, 0]
            lane_logits = q_ego.new_zeros(batch, 3).detach()
        else:
            slot_feats = gather_lane_features(map_feats, lanes)  # (B, 3, D)
            h = torch.cat(
                [q_ego.unsqueeze(1).expand(-1, 3, -1), slot_feats + self.slot_embed], dim=-1
            )
            logits = self.slot_score_head(h).squeeze(-1)
            lane_logits = logits.masked_fill(~lanes.valid, torch.finfo(logits.dtype).min)
            ego_steps = self.slot_traj_head(h).reshape(batch, 3, t, 2)
            ego_modes = cfg.step_scale * ego_steps.cumsum(dim=2)
            best = lane_logits.argmax(dim=-1)  # CURRENT when every slot is empty
            ego_traj = ego_modes.gather(1, best[:, None, None, None].expand(-1, 1, t, 2))[:, 0]
        return PlannerOutput(
            ego_traj=ego_traj,
            ego_modes=ego_modes,
            lane_logits=lane_logits,
            lanes=lanes,
            agent_traj=agent_traj,
            agent_logits=agent_logits,
            agent_scores=agent_scores,
            map_features=map_feats,
        )


def relevant_lanes(
    centerlines: Tensor,
    lane_mask: Tensor,
    point_mask: Tensor,
    ego_state: Tensor,
    *,
    default_lane_width: float = 3.5,
    max_heading_diff: float | None = None,
) -> RelevantLanes:
    """The ego's CURRENT / LEFT / RIGHT lanes among the perceived centerlines.

    :func:`pgs_supervision.filter_relevant_lanes` with the ego at the origin, heading 0,
    and the lane width ``ego_state[:, 3]`` (``default_lane_width`` where that is not a
    positive finite number).

    Shape:
        - centerlines: (B, L, P, 2); lane_mask: (B, L); point_mask: (B, L, P)
        - ego_state: (B, 4)
    """
    width = ego_state[:, 3]
    ok = torch.isfinite(width) & (width > 0)
    width = torch.where(ok, width, torch.full_like(width, default_lane_width))
    return filter_relevant_lanes(
        centerlines,
        lane_width=width,
        lane_mask=lane_mask,
        point_mask=point_mask,
        max_heading_diff=max_heading_diff,
    )


def model_inputs(batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The planner's inputs from a batch dict (labels and metadata left out)."""
    return {key: batch[key] for key in MODEL_INPUTS}


def load_checkpoint(path: str | os.PathLike[str]) -> tuple[VADLikePlanner, dict[str, Any]]:
    """Rebuild a trained planner (in eval mode) and return it with the checkpoint dict.

    The checkpoint is the one :func:`examples.vad_like.train.train` writes: the state dict
    (``model``), the :class:`PlannerConfig` (``config``) and the training configuration.
    """
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    model = VADLikePlanner(PlannerConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, ckpt


class AgentMotionLoss(NamedTuple):
    """Agent motion losses: ``regression`` (winner-takes-all L1) and ``classification``."""

    regression: Tensor
    classification: Tensor
    winner: Tensor


def agent_motion_loss(
    agent_traj: Tensor,
    agent_logits: Tensor,
    agent_future: Tensor,
    agent_future_mask: Tensor,
    agent_mask: Tensor,
) -> AgentMotionLoss:
    """Winner-takes-all motion loss of VAD-like multi-modal agent prediction.

    The winner mode of each agent is the one with the smallest mean L1 error over its
    valid future steps; its error is the regression loss and the mode logits are trained
    with cross-entropy towards it. Means are over agents with at least one valid step and
    are exactly zero (with a gradient path) when there is none.

    Args:
        agent_traj: (B, A, K, T, 2) predicted positions.
        agent_logits: (B, A, K) mode logits.
        agent_future: (B, A, T, 2) true future positions.
        agent_future_mask: (B, A, T) bool valid future steps.
        agent_mask: (B, A) bool real agents.

    Returns:
        :class:`AgentMotionLoss` with scalar losses and the (B, A) winner index.
    """
    target, finite = _finite(agent_future)
    step_valid = agent_future_mask.bool() & finite & agent_mask.unsqueeze(-1)  # (B, A, T)
    err = (agent_traj - target.unsqueeze(2)).abs().sum(-1)  # (B, A, K, T)
    w = step_valid.unsqueeze(2).to(err.dtype)
    count = step_valid.sum(-1).to(err.dtype)  # (B, A)
    per_mode = (err * w).sum(-1) / count.clamp(min=1.0).unsqueeze(-1)  # (B, A, K)
    best, winner = per_mode.detach().min(dim=-1)
    del best
    agent_ok = (count > 0).to(err.dtype)
    n = agent_ok.sum().clamp(min=1.0)
    regression = (per_mode.gather(-1, winner.unsqueeze(-1)).squeeze(-1) * agent_ok).sum() / n
    ce = F.cross_entropy(
        agent_logits.reshape(-1, agent_logits.shape[-1]), winner.reshape(-1), reduction="none"
    ).reshape(winner.shape)
    classification = (ce * agent_ok).sum() / n
    return AgentMotionLoss(regression, classification, winner)


def synthetic_batch(
    batch_size: int = 4,
    *,
    num_lanes: int = 16,
    num_points: int = 20,
    num_agents: int = 16,
    horizon: int = 6,
    dt: float = 0.5,
    seed: int = 0,
) -> dict[str, Tensor]:
    """A batch of straight multi-lane highway scenes in the dataset's format.

    For shape tests and smoke runs only (no simulator): 2-4 parallel lanes 4 m wide with
    perception noise and padded lanes, agents driving along lanes at constant speed, an
    ego that keeps its lane or changes to a neighbour (command and goal consistent with
    it), and an expert trajectory with lateral noise.

    Returns:
        The dict of stacked tensors described in ``examples/vad_like/samples.py``.
    """
    g = torch.Generator().manual_seed(seed)
    b, lmax, p, a, t = batch_size, num_lanes, num_points, num_agents, horizon

    def rand(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=g)

    width = 4.0
    n_real = torch.randint(2, 5, (b,), generator=g)  # lanes per road
    ego_lane = (rand(b) * n_real).floor()  # index from the right-most lane
    lane_ids = torch.arange(lmax, dtype=torch.float32)
    lane_y = (lane_ids[None] - ego_lane[:, None]) * width  # lane 0 is right-most
    lane_mask = lane_ids[None] < n_real[:, None]
    xs = torch.linspace(-30.0, 70.0, p)
    centerlines = torch.stack(
        [xs.expand(b, lmax, p), lane_y[..., None].expand(b, lmax, p)], dim=-1
    ).clone()
    centerlines = centerlines + 0.15 * torch.randn(b, lmax, p, 2, generator=g)
    point_mask = lane_mask[..., None].expand(b, lmax, p) & (rand(b, lmax, p) > 0.05)
    centerlines = torch.where(lane_mask[..., None, None], centerlines, torch.zeros(()))

    speed = 20.0 + 10.0 * rand(b)
    # Command: 0 follow, 1 left, 2 right (only where that lane exists).
    want = torch.randint(0, 3, (b,), generator=g)
    can_left = ego_lane + 1 < n_real
    can_right = ego_lane > 0
    command = torch.where(
        (want == 1) & can_left, 1, torch.where((want == 2) & can_right, 2, 0)
    ).long()
    shift = torch.where(command == 1, width, torch.where(command == 2, -width, 0.0))
    steps = torch.arange(1, t + 1, dtype=torch.float32) * dt
    progress = (steps / steps[-1]).clamp(max=1.0)
    lateral = shift[:, None] * (3 * progress**2 - 2 * progress**3)
    clean = torch.stack([speed[:, None] * steps, lateral], dim=-1)
    noisy = clean + 0.3 * torch.randn(b, t, 2, generator=g) * steps[None, :, None] / steps[-1]
    goal = torch.stack([speed * 8.0, shift], dim=-1)

    agent_lane = torch.floor(rand(b, a) * n_real[:, None].float())
    ay = (agent_lane - ego_lane[:, None]) * width
    ax = -40.0 + 120.0 * rand(b, a)
    aspeed = 18.0 + 12.0 * rand(b, a)
    n_agents = torch.randint(0, a + 1, (b,), generator=g)
    agent_mask = torch.arange(a)[None] < n_agents[:, None]
    agent_states = torch.stack(
        [
            ax,
            ay,
            0.02 * torch.randn(b, a, generator=g),
            torch.full((b, a), 5.0),
            torch.full((b, a), 2.0),
            aspeed,
            torch.zeros(b, a),
        ],
        dim=-1,
    )
    agent_future = torch.stack(
        [ax[..., None] + aspeed[..., None] * steps, ay[..., None].expand(b, a, t)], dim=-1
    )
    agent_states = agent_states * agent_mask[..., None]
    agent_future = agent_future * agent_mask[..., None, None]
    agent_future_mask = agent_mask[..., None].expand(b, a, t).clone()
    return {
        "centerlines": centerlines,
        "lane_mask": lane_mask,
        "point_mask": point_mask,
        "agent_states": agent_states,
        "agent_mask": agent_mask,
        "agent_future": agent_future,
        "agent_future_mask": agent_future_mask,
        "ego_future": noisy,
        "ego_future_clean": clean,
        "ego_future_mask": torch.ones(b, t, dtype=torch.bool),
        "ego_state": torch.stack(
            [speed, torch.zeros(b), torch.zeros(b), torch.full((b,), width)], dim=-1
        ),
        "ego_size": torch.tensor([5.0, 2.0]).expand(b, 2).clone(),
        "command": command,
        "goal": goal,
        "scenario": torch.zeros(b, dtype=torch.long),
        "seed": torch.full((b,), seed, dtype=torch.long),
        "frame": torch.arange(b, dtype=torch.long),
    }
