"""The run's random streams: every draw of a run comes from ``seed(run seed, stream, ...)``.

A stream is a function of the run's seed and of where the draw happens (the round, the
episode, the client), never of a generator carried from round to round: a resumed run, a run
with more environment copies, and a run whose clients sit in other processes (the Flower
engine) draw the same numbers.
"""

from __future__ import annotations

import numpy as np

(STREAM_EPISODE, STREAM_ACTION, STREAM_MINIBATCH, STREAM_SERVER, STREAM_INIT, STREAM_MTD,
 STREAM_DP, STREAM_TIES) = range(8)


def seed(*parts: int) -> int:
    """A 63-bit seed from integers (numpy's SeedSequence: independent streams)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(2, np.uint64)[0]
               >> np.uint64(1))
