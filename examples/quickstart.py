"""Build PGS targets for a small hand-made scene and print them (no simulator needed).

Run: ``python examples/quickstart.py``.

The scene is a straight three-lane road in the ego frame (x forward, y left), an expert
trajectory that drifts into the left lane, and one oncoming car that the plan collides
with. It prints the relevant-lane slots, the target lane, the STPS target and every PGS
loss term.
"""

from __future__ import annotations

import torch

from pgs_supervision import LaneSlot, PGSLoss, filter_relevant_lanes


def sample_scene() -> dict[str, torch.Tensor]:
    xs = torch.linspace(-10.0, 50.0, 25)
    centerlines = torch.stack(
        [torch.stack([xs, torch.full_like(xs, y)], -1) for y in (-3.5, 0.0, 3.5, 30.0)]
    )[None]  # (B=1, L=4, P=25, 2); the lane at y = 30 is not relevant
    steps = torch.arange(1, 7, dtype=torch.float32)
    expert = torch.stack([4.0 * steps, 3.3 * torch.sigmoid(steps - 3.0)], -1)[None]  # (1, 6, 2)
    oncoming = torch.stack([30.0 - 4.0 * steps, torch.full_like(steps, 3.5)], -1)
    return {
        "centerlines": centerlines,
        "expert": expert,
        "agent_traj": oncoming[None, None],  # (B=1, A=1, T=6, 2)
        "agent_size": torch.tensor([[[4.5, 1.9]]]),
    }


def main() -> None:
    scene = sample_scene()
    lanes = filter_relevant_lanes(scene["centerlines"], lane_width=3.5)
    names = [s.name for s in LaneSlot]
    print("relevant lanes (slot -> input lane, distance m):")
    for slot, name in enumerate(names):
        lane, dist = int(lanes.index[0, slot]), float(lanes.distance[0, slot])
        print(f"  {name:<8} lane {lane:>2}  d = {dist:.2f}")

    # A planner with one trajectory per slot; here it copies the expert for every slot.
    plan = scene["expert"][:, None].repeat(1, 3, 1, 1).requires_grad_()
    logits = torch.zeros(1, 3, requires_grad=True)
    loss = PGSLoss(w_imitation=1.0, label_horizon=4)
    out = loss(
        logits,
        plan,
        lanes,
        scene["expert"],
        agent_traj=scene["agent_traj"],
        agent_size=scene["agent_size"],
    )
    out.total.backward()
    print(f"target lane: {names[int(out.target_lane[0])]}")
    print("expert -> STPS target (snapped):")
    for t in range(out.stps_target.shape[1]):
        e, s = scene["expert"][0, t].tolist(), out.stps_target[0, t].tolist()
        flag = "snapped" if out.stps_snapped[0, t] else ""
        print(f"  t={t}: ({e[0]:5.1f}, {e[1]:5.2f}) -> ({s[0]:5.1f}, {s[1]:5.2f}) {flag}")
    steps = out.collisions[0, 0].nonzero().flatten().tolist()
    print(f"collisions with the oncoming car at steps: {steps}")
    print(
        f"losses: total {out.total.item():.3f} = MTPS {out.mtps.item():.3f} + 0.3 x STPS "
        f"{out.stps.item():.3f} + NTPS {out.ntps.item():.3f} + imitation {out.imitation.item():.3f}"
    )


if __name__ == "__main__":
    main()
