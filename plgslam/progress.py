"""Progress of a run's phases on stderr: one bar per phase with its count, rate and ETA.

    p = Phases(quiet=False)
    cb = p.callback("final global BA", "round")   # cb(done, total) after each round
"""
from __future__ import annotations

import sys

from tqdm import tqdm


class Phases:
    """Bars (tqdm, on ``stream``) for the phases of a run; nothing at all when ``quiet``."""

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet, self.stream = quiet, stream or sys.stderr

    def bar(self, desc: str, total: int, unit: str, initial: int = 0):
        """A tqdm bar (None when quiet)."""
        if self.quiet:
            return None
        return tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True, file=self.stream)

    def callback(self, desc: str, unit: str):
        """``fn(done, total)``: opens a bar at the first call, moves it to ``done``, closes it at
        ``total`` (None when quiet)."""
        if self.quiet:
            return None
        state = {}

        def fn(done: int, total: int, *_):
            b = state.get("bar")
            if b is None:
                b = state["bar"] = self.bar(desc, total, unit)
            b.total = total
            b.update(done - b.n)
            if done >= total:
                b.close()
        return fn
