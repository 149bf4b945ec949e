"""The expert's unattributable noise and start perturbations, shared by every world.

The paper's point is that expert trajectories carry variation that perception does not
explain ("unattributable" noise), which plain imitation learns as if it were signal.
:class:`ExpertNoise` describes it, deterministically per seed; each world's expert
*executes* it: its lateral controller tracks the lane centre shifted by::

    offset(t) = amplitude * sin(2 pi t / period + phase(seed))   # lateral wobble, m
              - turn_drift * dheading(t)                         # swing wide on turns, m

(:func:`executed_offset`; positive = left of travel), where ``t`` is the episode time and
``dheading`` the lane's heading change (rad, counter-clockwise positive) over the next
``drift_lookahead`` seconds of travel. Because it is driven, the noise is in the inputs of
later frames (the ego's offset and heading relative to the perceived lanes), which is what
lets an imitator copy it. All parameters 0 gives the clean expert.
:func:`apply_expert_noise` is the older label-only form (the offset added to a logged
future), kept for tests and comparisons.

:class:`StartPerturbation` is the third kind: a seeded offset of the expert's start
(lateral, heading, speed), so the data hold recovery manoeuvres (DART-style). It only
draws the offsets; each world applies them to its own lanes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DEFAULT_NOISE",
    "ExpertNoise",
    "StartPerturbation",
    "apply_expert_noise",
    "executed_offset",
    "noise_phase",
]


@dataclass(frozen=True)
class ExpertNoise:
    """Unattributable noise the expert executes (see the module docstring).

    Attributes:
        amplitude: lateral oscillation amplitude around the logged path, metres (0 = none).
        period: oscillation period, seconds.
        turn_drift: lateral drift to the outside of turns per radian of heading change,
            metres/rad (negative cuts corners; 0 = none).
        drift_lookahead: seconds of travel over which the executed drift reads the lane's
            heading change.
    """

    amplitude: float = 0.0
    period: float = 4.0
    turn_drift: float = 0.0
    drift_lookahead: float = 1.0

    @property
    def clean(self) -> bool:
        """True when the noise leaves labels unchanged."""
        return self.amplitude == 0.0 and self.turn_drift == 0.0


DEFAULT_NOISE = ExpertNoise(amplitude=0.4, period=4.0, turn_drift=1.0)
"""The noise used by default when generating data: 0.4 m wobble, 1 m per rad on turns."""


def executed_offset(noise: ExpertNoise, time: float, phase: float, dheading: float) -> float:
    """The lateral offset (metres, positive = left) the noisy expert steers for at ``time``.

    Args:
        noise: the noise parameters.
        time: episode time, seconds.
        phase: oscillation phase (:func:`noise_phase` of the episode seed).
        dheading: the lane's counter-clockwise heading change ahead, rad.
    """
    if noise.clean:
        return 0.0
    wobble = noise.amplitude * math.sin(2.0 * math.pi * time / noise.period + phase)
    return float(wobble - noise.turn_drift * dheading)


def noise_phase(seed: int) -> float:
    """The seeded oscillation phase of episode ``seed``, radians in [0, 2 pi)."""
    return float(np.random.default_rng([int(seed), 0x5EED]).uniform(0.0, 2.0 * math.pi))


def apply_expert_noise(
    future: np.ndarray,
    heading_change: np.ndarray,
    times: np.ndarray,
    noise: ExpertNoise,
    phase: float,
) -> np.ndarray:
    """Adds :class:`ExpertNoise` to an expert future in the ego frame.

    Args:
        future: (T, 2) clean expert future, ego frame (x forward, y left), metres.
        heading_change: (T,) expert heading at each future point minus the heading at the
            sample time, radians, counter-clockwise positive.
        times: (T,) absolute episode time of each future point, seconds.
        noise: the noise parameters.
        phase: oscillation phase, radians (:func:`noise_phase` of the episode seed).

    Returns:
        (T, 2) noisy future (a new array; ``future`` itself when the noise is clean).

    Shape:
        future (T, 2), heading_change (T,), times (T,) -> (T, 2).
    """
    if noise.clean:
        return future
    offset = -noise.turn_drift * heading_change
    if noise.amplitude != 0.0:
        offset = offset + noise.amplitude * np.sin(2.0 * math.pi * times / noise.period + phase)
    normal = np.stack([-np.sin(heading_change), np.cos(heading_change)], axis=-1)
    return (future + offset[:, None] * normal).astype(future.dtype)


@dataclass(frozen=True)
class StartPerturbation:
    """A seeded start offset of the ego, so the data holds recovery manoeuvres (DART-style).

    The expert starts off the lane centre, turned and at another speed, and drives back;
    its future labels are those corrections, the states a learner drifts into in closed
    loop (an alternative to DAgger that needs no model in the loop).

    Attributes:
        lateral: (max abs) lateral offset from the lane centre, metres.
        heading: (max abs) heading offset, rad.
        speed: (min, max) speed factor.
    """

    lateral: float = 1.0
    heading: float = 0.08
    speed: tuple[float, float] = (0.85, 1.1)

    def draw(self, seed: int) -> tuple[float, float, float]:
        """The offsets of episode ``seed``: (lateral m, heading rad, speed factor).

        The lateral offset is in the world's own lateral convention (each world says
        which way is positive); the draws come in this order from one generator.
        """
        rng = np.random.default_rng([int(seed), 0xDA27])
        lateral = float(rng.uniform(-self.lateral, self.lateral))
        heading = float(rng.uniform(-self.heading, self.heading))
        factor = float(rng.uniform(*self.speed))
        return lateral, heading, factor
