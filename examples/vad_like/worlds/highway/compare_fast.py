"""CPU time of the clean expert's episodes with and without :mod:`.fast_highway`.

::

    python -m examples.vad_like.worlds.highway.compare_fast

Three 20 s test episodes of highway, merge and overtake, stock highway-env against the
replacements, CPU seconds per episode (robust to a busy machine), and whether the
episodes are bit-identical.
"""

from __future__ import annotations

import time

from ...episodes import EpisodeConfig, split_seeds
from . import fast_highway
from .episode import run_expert


def compare(episodes: int = 3) -> None:
    """Print stock and fast CPU seconds per expert episode of three scenarios."""
    cfg = EpisodeConfig(duration=20.0, controller="pure_pursuit")
    seeds = split_seeds("test", episodes)
    run_expert("merge", seeds[0], cfg)  # warm-up
    for scenario in ("highway", "merge", "overtake"):
        times = {}
        logs = {}
        for mode in ("stock", "fast"):
            t0 = time.process_time()  # CPU seconds: robust to a busy machine
            if mode == "stock":
                with fast_highway.disabled():
                    logs[mode] = [
                        run_expert(scenario, s, cfg).log.position.tobytes() for s in seeds
                    ]
            else:
                fast_highway.install()
                logs[mode] = [run_expert(scenario, s, cfg).log.position.tobytes() for s in seeds]
            times[mode] = (time.process_time() - t0) / len(seeds)
        same = logs["stock"] == logs["fast"]
        print(
            f"{scenario:9s} stock {times['stock']:.3f} CPU s/episode  fast {times['fast']:.3f} "
            f"CPU s/episode  x{times['stock'] / times['fast']:.2f}  identical: {same}"
        )


if __name__ == "__main__":
    compare()
