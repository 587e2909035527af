"""Reciprocity of the two links: the joint UL/DL path model (docs/conventions.md, "Propagation and
signals"; docs/estimator.md, "Joint DL").

Both links see the same physical paths. With the CRU clock bias b and the clock's drift delta
over the reply time (tau_DL = L / c + b, tau_UL = L / c - b - delta),

    tau_DL,i = tau_UL,i + s,   s = 2 b + delta   (one offset per exchange),
    rho_DL,i = c rho_UL,i                        (one complex factor per exchange),

c standing for the links' transmit and receive chains (1 in the simulator, whose links share the
path gains exactly). A DL path set estimated with the same exchange's UL paths as side
information (the joint DL model of v2x_estimator.core.joint) therefore holds, for every UL path
i, one DL path at tau_UL,i + s with the gain c rho_UL,i (a *tied* path), and possibly DL-only
paths with free delays and gains (*extras*: paths the UL did not report).

:func:`tied_paths` builds such a DL path set; :func:`find_tie` recognises one: the tracker's EECLB
then takes the joint model's Fisher information, in which the DL's paths are the UL's and the DL
contributes one offset and one complex factor instead of a free delay and gain per path. A
tied set is recognised by its numbers alone (no message field): every UL path has a DL path
whose delay differs from it by one common s and whose gain is one common c times it, to
TIE_DELAY_CELLS of a delay cell and a relative TIE_GAIN_TOLERANCE. A DL estimate made without
the UL meets that by chance only with a single UL path, where the joint model's information
equals the per-link one (a free DL delay and gain), so the two readings agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..types import Link, PathSet

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]
IntArray = npt.NDArray[np.intp]

#: A DL delay within this fraction of a delay cell 1/W of tau_UL,i + s is the tied path i
#: (5.8e-17 s at W = 17.28 MHz: rounding of a sum of delays is about 1e-21 s).
TIE_DELAY_CELLS = 1.0e-9
#: A DL gain within this relative distance of c rho_UL,i is tied (rounding of one product: 1e-16).
TIE_GAIN_TOLERANCE = 1.0e-9


def wrap_delay(delay_s: npt.ArrayLike, period_s: float) -> FloatArray:
    """Delays reduced modulo ``period_s`` (1/df: the delay response is periodic) into
    [-period/2, period/2), the representative the estimator reports."""
    d = np.asarray(delay_s, dtype=np.float64)
    return np.asarray((d + 0.5 * period_s) % period_s - 0.5 * period_s)


@dataclass(frozen=True)
class Tie:
    """The joint model's structure of a DL path set (module docstring): offset_s (s) [s], scale
    (c) [1], dl_of_ul [P_UL] (the DL path tied to each UL path), extras (the DL paths tied to
    none, ascending)."""

    offset_s: float
    scale: complex
    dl_of_ul: IntArray
    extras: IntArray


def tied_paths(ul: PathSet, offset_s: float, scale: complex, extra_delay_s: npt.ArrayLike, extra_gain: npt.ArrayLike,
               period_s: float) -> PathSet:
    """The DL path set of the joint model (module docstring), sorted by delay (stable): each UL
    path at wrap(tau_UL,i + offset_s) with the gain scale * rho_UL,i, then the extras (delays
    wrapped the same way); angles 0.0 (the DL convention); the UL's stamp. ``ul`` must hold finite
    paths only."""
    if ul.link is not Link.UL:
        raise ValueError(f"tied_paths needs the UL paths, got link {ul.link.value!r}")
    ed = np.atleast_1d(np.asarray(extra_delay_s, dtype=np.float64))
    eg = np.atleast_1d(np.asarray(extra_gain, dtype=np.complex128))
    if ed.shape != eg.shape or ed.ndim != 1:
        raise ValueError(f"extra_delay_s {ed.shape} and extra_gain {eg.shape} must be equal 1-D shapes")
    delay = wrap_delay(np.concatenate([ul.delay_s + float(offset_s), ed]), period_s)
    gain = np.concatenate([complex(scale) * ul.gain, eg])
    order = np.argsort(delay, kind="stable")
    zeros = np.zeros(delay.shape[0])
    return PathSet(Link.DL, ul.stamp_ns, delay[order], zeros, zeros, gain[order])


def find_tie(dl: PathSet, ul: PathSet, period_s: float, bandwidth_hz: float) -> Tie | None:
    """The joint model's structure of ``dl`` against ``ul`` (module docstring), or None when ``dl``
    is not tied to ``ul`` (or either has no finite path). Every finite UL path must have its own
    DL path (duplicates in the UL each take one); the anchor is the strongest UL path, and every
    DL path is tried as its partner (s and c from that pair)."""
    if dl.link is not Link.DL or ul.link is not Link.UL:
        raise ValueError(f"find_tie(dl, ul) got links {dl.link.value!r}, {ul.link.value!r}")
    ul_ok = np.flatnonzero(ul.finite_mask())
    dl_ok = np.flatnonzero(dl.finite_mask())
    if ul_ok.shape[0] == 0 or dl_ok.shape[0] < ul_ok.shape[0]:
        return None
    anchor = int(ul_ok[np.argmax(np.abs(ul.gain[ul_ok]))])
    rho_a = complex(ul.gain[anchor])
    if rho_a == 0:
        return None
    tol_s = TIE_DELAY_CELLS / bandwidth_hz
    tau_ul, rho_ul = ul.delay_s, ul.gain
    tau_dl, g_dl = dl.delay_s, dl.gain
    for j in dl_ok:
        s = float(wrap_delay(tau_dl[j] - tau_ul[anchor], period_s))
        c = complex(g_dl[j]) / rho_a
        free = set(int(v) for v in dl_ok)
        dl_of_ul = np.full(len(ul), -1, dtype=np.intp)
        ok = True
        for i in ul_ok:
            want = complex(c * rho_ul[i])
            cand = [k for k in free
                    if abs(float(wrap_delay(tau_dl[k] - tau_ul[i] - s, period_s))) <= tol_s
                    and abs(complex(g_dl[k]) - want) <= TIE_GAIN_TOLERANCE * max(abs(want), 1e-300)]
            if not cand:
                ok = False
                break
            dl_of_ul[i] = cand[0]
            free.discard(cand[0])
        if ok:
            return Tie(s, c, dl_of_ul, np.array(sorted(free), dtype=np.intp))
    return None


__all__ = ["TIE_DELAY_CELLS", "TIE_GAIN_TOLERANCE", "Tie", "find_tie", "tied_paths", "wrap_delay"]
