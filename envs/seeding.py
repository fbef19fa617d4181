"""Episode seeds: one stream per purpose, so evaluation never replays a training variation."""

from __future__ import annotations

import numpy as np

COLLECT_STREAM = 0
EVAL_STREAM = 1


def episode_seed(base_seed: int, index: int, stream: int = COLLECT_STREAM) -> int:
    """A 31-bit seed for episode `index` of run `base_seed`, independent across streams."""
    return int(np.random.SeedSequence([int(base_seed), int(stream), int(index)]).generate_state(1)[0] & 0x7FFFFFFF)
