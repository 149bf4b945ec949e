"""viz: headless PNGs, non-blank, every optional input may be missing."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pgs_supervision import IGNORE_INDEX, Snapped, filter_relevant_lanes, label_target_lane

pytest.importorskip("matplotlib")
from matplotlib.image import imread

from pgs_supervision.viz import plot_scene, save_scene_png

T = 6


def _scene() -> dict:
    x = torch.linspace(-10.0, 30.0, 21)
    lanes = [torch.stack((x, torch.full_like(x, y)), -1) for y in (0.0, 3.5, -3.5, 7.0)]
    centerlines = torch.stack(lanes)[None].repeat(2, 1, 1, 1)
    lane_mask = torch.tensor([[True, True, True, False], [True, True, True, True]])
    t = torch.arange(1, T + 1, dtype=torch.float32)
    gt = torch.stack((3.0 * t, 0.55 * t), -1)[None].repeat(2, 1, 1)
    rel = filter_relevant_lanes(centerlines, lane_mask=lane_mask)
    target = label_target_lane(rel, gt)
    snapped = torch.zeros(2, T, dtype=torch.bool)
    snapped[:, 4:] = True
    stps = gt.clone()
    stps[:, 4:, 1] = 3.5
    ego = torch.stack((3.0 * t, 0.5 * t), -1)[None].repeat(2, 1, 1)
    agents = torch.stack(
        (
            torch.stack((8.0 + 1.5 * t, torch.full_like(t, 3.5)), -1),
            torch.stack((30.0 - t, torch.full_like(t, -3.5)), -1),
        )
    )[None].repeat(2, 1, 1, 1)
    collisions = torch.zeros(2, 2, T, dtype=torch.bool)
    collisions[:, 0, 3:5] = True
    return {
        "centerlines": centerlines,
        "lane_mask": lane_mask,
        "lanes": rel,
        "target_lane": target,
        "gt_traj": gt,
        "stps_target": Snapped(stps, snapped),
        "ego_traj": ego,
        "ego_size": (4.89, 1.84),
        "agent_traj": agents,
        "agent_size": torch.tensor([[4.5, 1.8], [4.0, 1.8]]).expand(2, 2, 2),
        "agent_mask": torch.tensor([[True, True], [True, False]]),
        "collisions": collisions,
    }


def _variance(path: Path) -> float:
    img = imread(path)
    return float(np.asarray(img, dtype=np.float64)[..., :3].var())


def test_png_full_scene(tmp_path: Path) -> None:
    out = save_scene_png(tmp_path / "sub" / "scene.png", **_scene(), title="full")
    assert out.exists() and out.stat().st_size > 1000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert _variance(out) > 1e-3


def test_png_minimal_scene(tmp_path: Path) -> None:
    out = save_scene_png(tmp_path / "min.png", centerlines=_scene()["centerlines"])
    assert _variance(out) > 1e-3


def test_full_scene_draws_more_than_minimal(tmp_path: Path) -> None:
    # Every layer adds ink: the full scene differs from the lanes-only plot.
    full = imread(save_scene_png(tmp_path / "a.png", **_scene()))
    scene = _scene()
    minimal = imread(save_scene_png(tmp_path / "b.png", centerlines=scene["centerlines"]))
    assert full.shape == minimal.shape
    assert np.abs(full - minimal).mean() > 1e-3


@pytest.mark.parametrize(
    "drop",
    [
        "lane_mask",
        "lanes",
        "target_lane",
        "gt_traj",
        "stps_target",
        "ego_traj",
        "ego_size",
        "agent_traj",
        "agent_size",
        "agent_mask",
        "collisions",
    ],
)
def test_each_optional_input_may_be_missing(drop: str) -> None:
    kwargs = _scene()
    del kwargs[drop]
    ax = plot_scene(**kwargs, sample=1)
    assert ax.get_aspect() == 1.0
    assert ax.get_ylabel().startswith("x: forward")


def test_axes_content_and_orientation() -> None:
    ax = plot_scene(**_scene())
    labels = set(ax.get_legend_handles_labels()[1])
    assert {"CURRENT", "RIGHT", "expert", "STPS target", "snapped points", "ego plan"} <= labels
    assert "LEFT (target)" in labels  # the expert ends in the left lane
    assert "overlap" in labels
    # x forward is drawn upwards, left to the left: the left lane (y = +3.5) is at -3.5.
    left = next(line for line in ax.get_lines() if line.get_label() == "LEFT (target)")
    np.testing.assert_allclose(left.get_xdata(), -3.5)
    assert np.ptp(left.get_ydata()) == pytest.approx(40.0)


def test_tensors_requiring_grad_and_tensor_stps(tmp_path: Path) -> None:
    kwargs = _scene()
    kwargs["ego_traj"] = kwargs["ego_traj"].clone().requires_grad_(True)
    kwargs["stps_target"] = kwargs["stps_target"].points  # plain tensor: snapped = changed
    ax = plot_scene(**kwargs)
    assert "snapped points" in ax.get_legend_handles_labels()[1]


def test_per_slot_ego_modes_and_agent_modes() -> None:
    kwargs = _scene()
    ego = kwargs["ego_traj"]
    kwargs["ego_traj"] = torch.stack((ego, ego + 1.0, ego - 1.0), dim=1)  # (B, 3, T, 2)
    agents = kwargs["agent_traj"]
    kwargs["agent_traj"] = torch.stack((agents, agents + 0.5), dim=2)  # (B, A, K, T, 2)
    kwargs["agent_scores"] = torch.tensor([[0.2, 0.8], [0.9, 0.1]]).expand(2, 2, 2)
    ax = plot_scene(**kwargs)
    assert ax.get_legend_handles_labels()[1].count("ego plan") == 1


def test_ignore_label_title_and_errors() -> None:
    kwargs = _scene()
    kwargs["target_lane"] = torch.full((2,), IGNORE_INDEX)
    ax = plot_scene(**kwargs)
    assert "IGNORE" in ax.get_title()
    with pytest.raises(ValueError, match="sample"):
        plot_scene(centerlines=kwargs["centerlines"], sample=5)
    with pytest.raises(ValueError, match="centerlines"):
        plot_scene(centerlines=torch.zeros(2, 3, 2))
    with pytest.raises(TypeError, match="ax"):
        save_scene_png("x.png", ax=ax, centerlines=kwargs["centerlines"])


def test_existing_axes_is_used() -> None:
    from matplotlib.figure import Figure

    fig = Figure()
    ax = fig.add_subplot(1, 1, 1)
    out = plot_scene(ax, centerlines=_scene()["centerlines"], title=f"{math.pi:.2f}")
    assert out is ax and ax.get_title() == "3.14"


# --------------------------------------------------------------------------- issue 14


def test_ego_boxes_start_from_the_given_state_with_the_loss_rule() -> None:
    from pgs_supervision.sat import trajectory_boxes
    from pgs_supervision.viz import ego_boxes

    # Creeping 2 cm a step sideways: shorter than sat's min_step, so every box keeps the
    # start heading (pi/2), as the loss's boxes do; a 1 mm rule would turn them by 90 deg.
    t = torch.arange(1, T + 1, dtype=torch.float64)
    traj = torch.stack((5.0 + 0.02 * t, torch.full_like(t, 2.0)), -1)[None]
    start_xy, start_h = torch.tensor([[5.0, 2.0]]), torch.tensor([math.pi / 2])
    got = ego_boxes(traj, (4.0, 2.0), ego_start_xy=start_xy, ego_start_heading=start_h)
    want = trajectory_boxes(traj, torch.tensor([[4.0, 2.0]], dtype=torch.float64), start_xy,
                            start_h)[0]  # fmt: skip
    np.testing.assert_allclose(got, want.numpy())
    np.testing.assert_allclose(got[:, 4], math.pi / 2)
    ax = plot_scene(centerlines=_scene()["centerlines"][:1], ego_traj=traj, ego_size=(4.0, 2.0),
                    ego_start_xy=start_xy, ego_start_heading=start_h)  # fmt: skip
    now = next(p for p in ax.patches if p.get_label() == "ego (now)")
    xy = now.get_xy()  # (-y, x) plot coordinates of the corners, drawn closed
    np.testing.assert_allclose(xy[:4].mean(0), [-2.0, 5.0], atol=1e-9)
    assert np.ptp(xy[:, 0]) == pytest.approx(4.0)  # heading pi/2: the length lies along y


def _red_box_centres(ax: object) -> list[tuple[float, float]]:
    from matplotlib.colors import to_rgba

    red = to_rgba("tab:red", 0.5)
    out = []
    for p in ax.patches:  # type: ignore[attr-defined]
        if p.get_fill() and np.allclose(p.get_facecolor(), red):
            hx, vy = p.get_xy()[:4].mean(0)
            out.append((float(vy), float(-hx)))  # back to library (x, y)
    return out


def test_agent_modes_all_marks_the_mode_that_collides() -> None:
    # Mode 0 (the likelier) stays 6 m to the left; mode 1 drives through the ego's path.
    t = torch.arange(1, T + 1, dtype=torch.float32)
    ego = torch.stack((2.0 * t, torch.zeros_like(t)), -1)[None]
    clear = torch.stack((2.0 * t, torch.full_like(t, 6.0)), -1)
    hit = torch.stack((2.0 * t, torch.full_like(t, 0.5)), -1)
    agents = torch.stack((clear, hit))[None, None]  # (1, 1, K=2, T, 2)
    size = torch.tensor([[[4.5, 1.8]]])
    scores = torch.tensor([[[2.0, 0.0]]])
    from pgs_supervision import pgs_loss

    out = pgs_loss(None, ego, None, ego, agent_traj=agents, agent_size=size,
                   agent_scores=scores, agent_modes="all", w_mtps=0, w_stps=0)  # fmt: skip
    assert out.collisions.any()
    kwargs = {"centerlines": torch.zeros(1, 1, 2, 2), "ego_traj": ego, "ego_size": (4.9, 1.8),
              "agent_traj": agents, "agent_size": size, "agent_scores": scores,
              "collisions": out.collisions}  # fmt: skip
    centres = _red_box_centres(plot_scene(**kwargs, agent_modes="all"))
    assert centres and all(abs(y - 0.5) < 1e-6 for _, y in centres)  # the colliding mode
    assert not _red_box_centres(plot_scene(**kwargs))  # top1 draws the clear mode only
