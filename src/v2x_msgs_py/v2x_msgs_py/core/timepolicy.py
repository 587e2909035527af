"""The time policy of every node that consumes stamped data (docs/reliability.md, "Time policy").

A node keeps a *reference*: the stamp of the last input it processed. An input stamp is

- rejected as ``future`` when it is more than ``future_horizon_s`` ahead of the node's clock
  (simulated time with ``use_sim_time``, else the wall clock; not judged before the node's
  simulated clock has started);
- rejected as ``duplicate`` when it equals the reference, and as ``backwards`` when it is older;
- accepted otherwise. Only an input the node then processes becomes the reference
  (:meth:`StampGate.accept`), so a rejected stamp never does.

A source that starts again (a bag replayed without /clock, a restarted simulator) sends stamps
that are all older than the reference: after ``resync_after`` consecutive backwards stamps that
increase among themselves the gate answers ``resync`` and the node resets its sequence state
and takes that stamp as the first of a new sequence, so that no input can stall a node for
good. A /clock jump backwards resets the sequence state at once (the node's ROS shell calls
:meth:`StampGate.reset`), as ROS time-jump handling does.

Pairing buffers (the tracker pairs the two links of an exchange, the joint DL estimator waits
for the UL paths of its exchange) give up waiting by :func:`expired_stamps`.

Pure logic, no clock of its own: the node passes its clock reading in (time is an argument).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum

from .schema import setting

NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class StampPolicy:
    """Settings of the time policy (module docstring)."""

    future_horizon_s: float = setting(
        1.0, "reject a stamp more than this far ahead of the node's clock", unit="s", lo=0.0, hi=1e6, group="time"
    )
    resync_after: int = setting(
        3,
        "after this many consecutive backwards (increasing) stamps the source is taken to have started "
        "again: the sequence state is reset and the stamp accepted",
        unit="1",
        lo=1,
        hi=1000,
        group="time",
    )


class Verdict(StrEnum):
    ACCEPT = "accept"
    FUTURE = "future"
    DUPLICATE = "duplicate"
    BACKWARDS = "backwards"
    RESYNC = "resync"


@dataclass(frozen=True)
class StampCheck:
    """The gate's answer for one stamp: verdict and a one-line reason naming the stamp."""

    verdict: Verdict
    stamp_ns: int
    reason: str = ""

    @property
    def rejected(self) -> bool:
        return self.verdict in (Verdict.FUTURE, Verdict.DUPLICATE, Verdict.BACKWARDS)


@dataclass
class StampGate:
    """The time policy's state for one input sequence (module docstring)."""

    policy: StampPolicy = field(default_factory=StampPolicy)
    reference_ns: int | None = None
    _candidates: list[int] = field(default_factory=list)

    @property
    def horizon_ns(self) -> int:
        return round(self.policy.future_horizon_s * NS_PER_S)

    def check(self, stamp_ns: int, now_ns: int | None) -> StampCheck:
        """Judge ``stamp_ns`` against the node clock reading ``now_ns`` (None: the clock has
        not started, e.g. simulated time before the first /clock) and the reference. Does not
        change the reference (see :meth:`accept`)."""
        if now_ns is not None and stamp_ns - now_ns > self.horizon_ns:
            return StampCheck(
                Verdict.FUTURE,
                stamp_ns,
                f"stamp_ns={stamp_ns} is {(stamp_ns - now_ns) / NS_PER_S:.6g} s ahead of the node clock "
                f"({now_ns} ns; horizon {self.policy.future_horizon_s:g} s)",
            )
        ref = self.reference_ns
        if ref is None or stamp_ns > ref:
            return StampCheck(Verdict.ACCEPT, stamp_ns)
        if stamp_ns == ref:
            return StampCheck(Verdict.DUPLICATE, stamp_ns, f"stamp_ns={stamp_ns} duplicates the last processed stamp")
        cand = self._candidates
        if cand and stamp_ns == cand[-1]:
            pass  # the other half of the same exchange, or a repeated message
        elif cand and stamp_ns > cand[-1]:
            cand.append(stamp_ns)
        else:
            cand[:] = [stamp_ns]
        if len(cand) >= self.policy.resync_after:
            return StampCheck(
                Verdict.RESYNC,
                stamp_ns,
                f"stamp_ns={stamp_ns}: {len(cand)} consecutive stamps up to {(ref - stamp_ns) / NS_PER_S:.6g} s "
                f"before the last processed stamp {ref}: the source started again; sequence state reset",
            )
        return StampCheck(
            Verdict.BACKWARDS,
            stamp_ns,
            f"stamp_ns={stamp_ns} is {(ref - stamp_ns) / NS_PER_S:.6g} s before the last processed stamp {ref}",
        )

    def accept(self, stamp_ns: int) -> None:
        """``stamp_ns`` was processed: it is the reference from now on."""
        self.reference_ns = int(stamp_ns)
        self._candidates.clear()

    def reset(self) -> None:
        """Forget the reference (a /clock jump backwards, a resync)."""
        self.reference_ns = None
        self._candidates.clear()


def expired_stamps(arrived_ns: Mapping[int, int], now_ns: int, timeout_s: float) -> list[int]:
    """The stamps of a pairing buffer to stop waiting for: with t_s the arrival time of stamp s
    (a steady clock [ns]), every s <= max{s : now - t_s > timeout}, in the buffer's order; so an
    older entry never waits on after a newer one has given up. Empty when none has expired."""
    limit_ns = int(timeout_s * NS_PER_S)
    expired = [s for s, t in arrived_ns.items() if now_ns - t > limit_ns]
    if not expired:
        return []
    newest = max(expired)
    return [s for s in arrived_ns if s <= newest]


__all__ = ["NS_PER_S", "StampCheck", "StampGate", "StampPolicy", "Verdict", "expired_stamps"]
