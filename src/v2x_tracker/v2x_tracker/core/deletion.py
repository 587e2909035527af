"""Re-initialisation policy: when a track is dropped (docs/tracker.md, "Track initiation").

:class:`MissCounter` counts the exchanges in a row without an update because no pair was in the
gate or the EECLB was ill-posed, or with an update from an aliased pair (the signs of a lost
track, or of a track on the mirror side of the array; a skipped update for a missing link or in
dead reckoning does not count) and drops the track after ``after_misses`` of them
(0 = never), so that initiation starts again from the fixes. A safety net: the gate's LoS-first
selection and an honest R are what keep the lock (docs/tracker.md, "Lock").
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MissCounter:
    """Drop the track after ``after_misses`` consecutive counted misses (0: never)."""

    after_misses: int = 0

    def review(self, misses: int, *, updated: bool, missed: bool) -> tuple[int, bool]:
        """(consecutive misses after this exchange, drop the track now)."""
        if updated:
            return 0, False
        if not missed:
            return misses, False
        misses += 1
        return misses, 0 < self.after_misses <= misses
