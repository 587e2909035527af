"""Measurement-covariance sources: the R_k of a position fix, or its information Y_k (docs/tracker.md,
"Composition"; docs/conventions.md, "Position fix, EECLB and gating").

A source is a component with one method, ``measure(dl, ul, identification, at_position_m,
exchange_index) -> Measurement``: the covariance R_k [m^2] published with the fix (capped at
SINGULAR_COVARIANCE_M2 along a direction the fix does not observe), the information
Y_k = R_k^-1 [1/m^2] the filter uses, and whether the fix is usable at all. Sources:

- :class:`EeclbCovariance`: the EECLB of the identified pair (``los``, ``nlos``, ``joint``;
  v2x_tracker.core.eeclb), evaluated at ``at_position_m`` (the prediction, or the fix itself
  without one, or the posterior of a re-linearised update); the angular derivatives at the
  estimate (the paper) or at that position (``angles_at``);
- :class:`GivenCovariance`: one given R (the paper's BM2, stationary MSE) or a given R_k per
  exchange index (BM1, non-stationary MSE).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Protocol

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.types import PathSet, SystemConfig

from .eeclb import AnglesAt, EeclbMode, EeclbResult, EeclbTerms, eeclb_at, eeclb_terms
from .identify import Identification

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Measurement:
    """What a covariance source says about one fix: covariance_m2 [2, 2] (published; capped
    in information form), information_m2inv [2, 2] (Y, what the filter uses), information_form
    (R_k is ill-conditioned: update with Y), usable (False: skip the update, ``reason`` says
    why), label (the fix's covariance_mode), eeclb (the EECLB details or None), at_position
    (the same source's Measurement of the same pair at another position [3], for the iterated
    update; None when it does not depend on the position)."""

    covariance_m2: FloatArray
    information_m2inv: FloatArray
    information_form: bool
    usable: bool
    reason: str
    label: str
    eeclb: EeclbResult | None = None
    at_position: Callable[[FloatArray], Measurement] | None = None


class CovarianceSource(Protocol):
    """R_k of a fix: ``measure(dl, ul, identification, at_position_m [3], exchange_index)``."""

    @property
    def label(self) -> str: ...

    def measure(self, dl: PathSet, ul: PathSet, ident: Identification, at_position_m: FloatArray,
                exchange_index: int) -> Measurement: ...


def _given(r_m2: FloatArray, label: str) -> Measurement:
    """The Measurement of a given SPD R [2, 2] (validated by TrackerParams): Y = R^-1."""
    r = np.array(r_m2)
    (a, b), (c, d) = r.tolist()
    det = a * d - b * c
    return Measurement(r, np.array([[d / det, -b / det], [-c / det, a / det]]), False, True, "", label)


@dataclass(frozen=True, eq=False)
class EeclbCovariance:
    """The EECLB of the identified pair (v2x_tracker.core.eeclb.eeclb_detail), its angular
    derivatives at the estimate or at ``at_position_m`` (``angles_at``)."""

    cfg: SystemConfig
    mode: EeclbMode = "los"
    noise_variance_w: float | None = None
    angles_at: AnglesAt = "estimate"

    @property
    def label(self) -> str:
        return f"eeclb-{self.mode}"

    def measure(self, dl: PathSet, ul: PathSet, ident: Identification, at_position_m: FloatArray,
                exchange_index: int) -> Measurement:
        assert ident.dl_index is not None and ident.ul_index is not None
        terms = eeclb_terms(dl, ul, ident.dl_index, ident.ul_index, self.cfg, mode=self.mode,
                            noise_variance_w=self.noise_variance_w, aliased_axes=(ident.aliased_x, ident.aliased_z),
                            angles_at=self.angles_at)
        return self._at(terms, at_position_m)

    def _at(self, terms: EeclbTerms, at_position_m: FloatArray) -> Measurement:
        """The Measurement of eeclb_at(terms, at_position_m), able to re-evaluate itself elsewhere."""
        res = eeclb_at(terms, at_position_m)
        reason = "" if res.well_posed else f"EECLB ill-posed: {res.reason}"
        return Measurement(np.array(res.covariance_m2), np.array(res.information_m2inv), res.information_form,
                           res.well_posed, reason, self.label, res, partial(self._at, terms))


@dataclass(frozen=True, eq=False)
class GivenCovariance:
    """A given R: one [2, 2] for every fix (``fixed``, BM2) or R_k [K, 2, 2] indexed by the
    exchange index (``per-exchange``, BM1)."""

    covariance_m2: FloatArray
    label: str = "fixed"

    def measure(self, dl: PathSet, ul: PathSet, ident: Identification, at_position_m: FloatArray,
                exchange_index: int) -> Measurement:
        r = self.covariance_m2 if self.covariance_m2.ndim == 2 else self.covariance_m2[exchange_index]
        return _given(r, self.label)
