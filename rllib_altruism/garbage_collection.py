"""Fewer passes of Python's cyclic garbage collector while sampling and training.

A vector-path ``sample()`` creates hundreds of thousands of small containers (every slot's
info dict, episode lists, connector items), and so does unpickling the sampled episodes on
the learner's side. CPython starts a young-generation pass every 700 net allocations and,
every hundred of those, may scan every tracked object of the process: measured with the
tuned examples (``benchmarks/sampling_gc.py``, ``benchmarks/results/sampling_gc.json``, env
v0), a process holding 1.7 million tracked objects spent 0.38 s of IPPO's 1.56 s ``sample()``
call in collector passes (0.15 s of AltruismPPO's 1.28 s), and unpickling one iteration's
episodes took 0.48 s with CPython's thresholds and 0.06 s under ours. Almost nothing these
calls allocate is cyclic garbage (reference counting frees it), so the passes find little.

`fewer_collections` raises the young generation's threshold for the duration of a call and
puts the process's own setting back afterwards, so a user's process (a local EnvRunner, the
driver) keeps its collector settings outside our calls. Collection still happens, less
often; nothing is disabled.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator

# Young-generation threshold while sampling or training: one pass per 50k net allocations
# instead of 700 (older generations follow at CPython's own ratios).
FEWER_COLLECTIONS_THRESHOLD = 50_000


@contextlib.contextmanager
def fewer_collections(threshold: int = FEWER_COLLECTIONS_THRESHOLD) -> Iterator[None]:
    """Within the block, the collector's young-generation threshold is at least ``threshold``
    (a larger setting of the process is kept, and so is 0, automatic collection off); the
    previous thresholds come back after."""
    previous = gc.get_threshold()
    # 0 means automatic collection is off in this process: leave it off
    young = previous[0] and max(threshold, previous[0])
    gc.set_threshold(young, *previous[1:])
    try:
        yield
    finally:
        gc.set_threshold(*previous)
