"""A count of the work done by this process: the training loops tick it, the online-learning
service's heartbeat publishes it (``trainer/status`` ``progress``), and the twin tells a slow
trainer, whose count keeps growing, from a stuck or dead one, whose count stops.

A plain counter rather than a callback through every stage: ticking must cost nothing where no
service listens (the offline pipeline), and one process trains one request at a time.
"""

from __future__ import annotations

import itertools

_count = itertools.count(1)
_last = 0


def tick() -> None:
    """One unit of work done (an epoch, a sampler step, a free-run evaluation, a stage)."""
    global _last
    # itertools.count's next() is one C call, so concurrent tickers never lose a count.
    _last = next(_count)


def steps() -> int:
    """Units of work done so far by this process (it only grows)."""
    return _last
