"""Channel-parameter estimator (docs/conventions.md, "Channel-parameter estimation").

The paper's section "Channel Parameter Estimation", and the modes that improve on it.

Three modes, per link:

* ``ml`` (default): start from the SA-CPD (UL; ESPRIT on the DL) or from the previous
  exchange's paths (warm start), polish every path jointly by maximum likelihood (variable
  projection of the gains + Levenberg-Marquardt, :mod:`.separable`), then choose the model
  order by the structured GLRT of :mod:`.glrt` (with the ground bounce seeded by the image
  method). A warm start whose final cost is implausible for white noise (above
  N + 8 sqrt(N) in sigma^2 units) is compared with a cold start and the GLRT-penalised better
  one is kept.
* ``sa-cpd``: the paper's estimator (:mod:`.cpd`): the spatially augmented tensor
  Yt = sum_i rho_i a~_z(theta_i, tau_i) o a~_x(theta_i, tau_i) o d~(tau_i), its CPD
  min ||Yh - Yt||_F^2 s.t. Yh = sum_i a_z,i o a_x,i o d_i, then per component the lag-1 delay
  tau = -angle((J_1 d_i)^H (J_2 d_i)) / (2 pi df), 1-D angle searches, LS gains; the rank from the noise edge
  of the augmented tensor's singular values, then GLRT pruning (no polish). On the DL: ESPRIT
  delays and LS gains.
* ``periodogram``: the baseline, greedy peaks of the zero-padded 3-D DFT of the residual with
  LS gains, while the cost drops by more than the GLRT threshold.

The observation is the pilot-wiped, symbol-averaged Y (docs/conventions.md, "Propagation and
signals") in sqrt(W); the noise variance per entry is the configuration's (or
``EstimatorParams.noise_variance_w``).
Everything is deterministic: the same input gives bit-identical output.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core.geometry import rotation_matrix
from v2x_msgs_py.core.reciprocity import tied_paths
from v2x_msgs_py.core.schema import setting
from v2x_msgs_py.types import ChannelObservation, Link, PathSet, SystemConfig

from ..errors import EstimatorError
from . import cpd, delay, joint, kernels, periodogram
from .alias import resolve_aliases
from .glrt import GroundModel, OrderSettings, cell_distance, grow, prune, reseed_bounces
from .noise import estimate_noise_variance
from .range_test import range_test
from .separable import Fit, Geometry, evaluate, from_azel, normalise_theta, polish, to_azel
from .warm import degenerate_pair, warm_fit_problem

FloatArray = npt.NDArray[np.float64]
ComplexArray = npt.NDArray[np.complex128]

MODES: tuple[str, ...] = ("ml", "sa-cpd", "periodogram")


@dataclass(frozen=True)
class EstimatorParams:
    """Estimator settings (validated at construction; errors name the field).

    mode: ``ml`` | ``sa-cpd`` | ``periodogram``; max_paths: cap on the model order;
    glrt_threshold: minimum cost drop per added path [units of sigma^2]; noise_variance_w:
    per-entry noise variance [W] (None: SystemConfig.noise_variance_w); n_z_aug / n_x_aug:
    spatial augmentation sizes n_z', n_x' (a~_z = a_z kron [d]_{1:n_z'+1}, a~_x = a_x kron
    [d]_{1:n_x'+1}, d~ = [d]_{1:V}, V = S - n_z' - n_x'; :mod:`.cpd`); als_max_iterations /
    als_tolerance: CPD cap and relative tolerance; lm_max_iterations / lm_tolerance: ML polish
    cap and tolerance on the predicted decrease [sigma^2]; lm_stall_tolerance: the polish also
    stops when three accepted steps together lowered the cost by less than this [sigma^2]
    (0: off; :func:`.separable.polish`); seed_ground_bounce: propose ground
    images (image method); rsu_height_m / cru_height_m: heights of the RSU reference point and
    of the CRU antenna above the ground plane [m]; ground_z_m: map z of the ground plane [m]
    (the image method only uses the heights relative to it); split_delay_s: offset of the DL
    split proposal [s]; cpd_rank_factor: noise-edge factor of the starting rank;
    endfire_mirror: also polish from the mirrored endfire side of near-endfire UL paths
    (``core.alias.mirror_candidates``; off: measured no gain on the lane, tens of ms).
    Safe warm start (``core.warm``; docs/estimator.md, "Safe warm start"): warm_max_gap_s:
    longest stamp gap after which the previous exchange still seeds the next [s];
    warm_gof_false_alarm: false-alarm probability of the chi-square goodness-of-fit test of a
    warm fit [1]; warm_max_los_jump_cells: largest move of the earliest path (delay and
    direction) from the warm start [resolution cells]; warm_cancellation_max: largest gain
    amplification of an in-cell pair (``core.warm.pair_amplification``) [1]. A warm fit
    failing a test is compared with the cold path on the same observation.
    warm_min_explained: a warm start whose paths (least-squares gains, before the polish)
    explain less than this share of the signal energy is not polished at all: the
    observation goes straight to the cold path [1].
    ml_start_als_iterations: ALS sweep cap of the ml mode's cold start (its CPD is only the
    polish's start; the sa-cpd mode, whose result it is, uses als_max_iterations). 0: the
    GEVD start alone (exact for noise-free data; from it the polish reaches the same RMSE/CRB
    as from 5 or 50 sweeps, docs/estimator.md, "Speed (issue 11): where the time went, what
    changed").
    joint_dl: the DL is estimated with the same exchange's UL paths as side information
    (``core.joint``, docs/estimator.md, "Joint DL"; ml mode, through :meth:`ChannelEstimator.estimate_joint`);
    off: the DL alone.
    joint_dl_range_test: the joint fit is kept only where the range test predicts it the better
    round-trip range (``core.range_test``; docs/estimator.md, "The range test"); off: the cost
    test alone.
    The field metadata (unit, range, description) is the schema of estimator_node's
    parameters and of the parameter file's estimator sections (docs/parameters.md); a
    noise_variance_w of 0.0 there stands for None.
    """

    mode: str = setting("ml", "estimator: ml (at the CRB) | sa-cpd (the paper) | periodogram", choices=MODES)
    max_paths: int = setting(6, "model-order cap", unit="paths", lo=1, hi=32)
    glrt_threshold: float = setting(25.0, "GLRT cost drop per added path", unit="sigma^2", lo=1e-3, hi=1e9)
    noise_variance_w: float | None = setting(
        None, "per-entry noise variance; 0 = the link budget's (SystemConfig)", unit="W", lo=0.0, lo_open=True,
        hi=1.0, none_as=0.0,
    )
    n_z_aug: int = setting(2, "SA-CPD vertical augmentation n_z'", unit="1", lo=0, hi=64, group="sa-cpd")
    n_x_aug: int = setting(1, "SA-CPD horizontal augmentation n_x'", unit="1", lo=0, hi=64, group="sa-cpd")
    als_max_iterations: int = setting(50, "CPD iteration cap", unit="1", lo=0, hi=100000, group="sa-cpd")
    als_tolerance: float = setting(1e-8, "CPD relative tolerance", unit="1", lo=0.0, lo_open=True, hi=1.0,
                                   group="sa-cpd")
    lm_max_iterations: int = setting(50, "ML polish iteration cap", unit="1", lo=0, hi=100000, group="ml")
    lm_tolerance: float = setting(1e-3, "ML polish: predicted-decrease convergence", unit="sigma^2", lo=1e-12,
                                  hi=1e6, group="ml")
    lm_stall_tolerance: float = setting(
        0.0, "ML polish: stop when 3 accepted steps lower the cost by less than this (0: off)", unit="sigma^2",
        lo=0.0, hi=1e6, group="ml",
    )
    seed_ground_bounce: bool = setting(True, "propose ground-bounce images (image method)", group="ml")
    rsu_height_m: float = setting(10.0, "RSU reference height above the ground plane", unit="m", lo=0.01,
                                  hi=1e3, group="geometry")
    cru_height_m: float = setting(1.5, "CRU antenna height above the ground plane", unit="m", lo=0.01, hi=1e3,
                                  group="geometry")
    ground_z_m: float = setting(0.0, "map z of the ground plane", unit="m", lo=-1e4, hi=1e4, group="geometry")
    split_delay_s: float = setting(10e-9, "offset of the DL split proposal", unit="s", lo=-1e-5, hi=1e-5,
                                   group="ml")
    cpd_rank_factor: float = setting(2.0, "noise-edge factor of the starting rank", unit="1", lo=0.0,
                                     lo_open=True, hi=100.0, group="sa-cpd")
    cell_merge: float = setting(0.7, "merge proposals closer than this many resolution cells", unit="1",
                                lo=0.0, lo_open=True, hi=10.0, group="ml")
    estimate_noise: bool = setting(
        False, "estimate the noise variance from each observation instead of the link budget"
    )
    endfire_mirror: bool = setting(
        False, "also polish from the mirrored endfire side of near-endfire UL paths", group="ml"
    )
    warm_max_gap_s: float = setting(
        0.5, "longest stamp gap after which the previous exchange still seeds the next", unit="s", lo=1e-6,
        hi=1e9, group="warm",
    )
    warm_gof_false_alarm: float = setting(
        1e-4, "false-alarm probability of the chi-square goodness-of-fit test of a warm fit", unit="1", lo=1e-300,
        hi=0.999999, group="warm",
    )
    warm_max_los_jump_cells: float = setting(
        0.5, "largest move of the earliest path from the warm start", unit="resolution cells", lo=1e-6,
        hi=1e6, group="warm",
    )
    warm_cancellation_max: float = setting(
        4.0, "largest gain amplification of an in-cell pair in a kept warm fit (core.warm.pair_amplification)",
        unit="1", lo=1.0, hi=1e12, group="warm",
    )
    ml_start_als_iterations: int = setting(
        0, "ml: ALS sweeps of the cold start's CPD (0: the GEVD start alone)", unit="1", lo=0, hi=100000, group="ml"
    )
    warm_min_explained: float = setting(
        0.5, "least share of the signal energy the warm start must explain to be polished", unit="1", lo=0.0,
        hi=1.0, group="warm",
    )
    joint_dl: bool = setting(
        False, "dl, ml: fit the DL with the same exchange's UL paths (one clock offset, reciprocal gains); off by "
        "default (the node then needs ul_paths); config/intersection.yaml turns it on with the range test "
        "(docs/estimator.md, Joint DL)",
        group="joint",
    )
    joint_dl_range_test: bool = setting(
        True, "dl, joint: keep the joint fit only where its predicted round-trip range MSE is below the DL "
        "alone's (the UL LoS delay bound at the estimates and with its partner at the ground image, the larger; "
        "docs/estimator.md, The range test)",
        group="joint",
    )

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise EstimatorError(f"mode={self.mode!r} is not one of {MODES}")
        for name, low in (
            ("max_paths", 1),
            ("n_z_aug", 0),
            ("n_x_aug", 0),
            ("als_max_iterations", 0),
            ("lm_max_iterations", 0),
            ("ml_start_als_iterations", 0),
        ):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < low:
                raise EstimatorError(f"{name}={value!r} must be an int >= {low}")
        for name in (
            "glrt_threshold",
            "als_tolerance",
            "lm_tolerance",
            "cpd_rank_factor",
            "cell_merge",
            "warm_max_gap_s",
            "warm_max_los_jump_cells",
            "warm_cancellation_max",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise EstimatorError(f"{name}={value!r} must be a positive finite number")
        stall = self.lm_stall_tolerance
        if isinstance(stall, bool) or not (isinstance(stall, (int, float)) and math.isfinite(stall) and stall >= 0):
            raise EstimatorError(f"lm_stall_tolerance={stall!r} must be a finite number >= 0 (0: off)")
        wme = self.warm_min_explained
        if isinstance(wme, bool) or not (isinstance(wme, (int, float)) and 0.0 <= wme <= 1.0):
            raise EstimatorError(f"warm_min_explained={wme!r} must be a fraction in [0, 1]")
        fa = self.warm_gof_false_alarm
        if isinstance(fa, bool) or not (isinstance(fa, (int, float)) and 0.0 < fa < 1.0):
            raise EstimatorError(f"warm_gof_false_alarm={fa!r} must be a probability in (0, 1)")
        if self.noise_variance_w is not None and not (
            math.isfinite(self.noise_variance_w) and self.noise_variance_w > 0
        ):
            raise EstimatorError(f"noise_variance_w={self.noise_variance_w!r} must be positive or None")
        for name in ("rsu_height_m", "cru_height_m", "ground_z_m", "split_delay_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise EstimatorError(f"{name}={value!r} must be a finite number")
        if self.rsu_height_m <= 0:
            raise EstimatorError(f"rsu_height_m={self.rsu_height_m!r} must be above the ground plane")
        if self.cru_height_m <= 0:
            raise EstimatorError(f"cru_height_m={self.cru_height_m!r} must be above the ground plane")
        for name in ("seed_ground_bounce", "estimate_noise", "endfire_mirror", "joint_dl", "joint_dl_range_test"):
            if not isinstance(getattr(self, name), bool):
                raise EstimatorError(f"{name}={getattr(self, name)!r} must be a bool")


@dataclass(frozen=True)
class EstimationResult:
    """paths: estimated PathSet (link and stamp of the observation, sorted by delay, DL angles
    0.0); model_order: len(paths); cost: final ||Y - mu||^2 / sigma^2; n_iterations: LM plus
    ALS iterations; converged: the last polish (or the CPD in ``sa-cpd``) converged;
    warm_started: the warm start was used (not replaced by a cold start); noise_variance_w:
    the per-entry noise variance used [W] (configured or estimated); start: which start the
    reported fit came from, ``warm`` or ``cold``; start_reason: why (e.g. ``warm fit
    passed``, ``stamp gap 0.800 s > warm_max_gap_s 0.5 s``, ``degenerate pair: ...; cold
    compared, cold kept``; ``core.warm`` module doc); joint: the DL paths are the joint UL/DL
    model's (tied to the same exchange's UL paths, v2x_msgs_py.core.reciprocity;
    :meth:`ChannelEstimator.estimate_joint`); joint_reason: why the joint fit was or was not kept
    ('' when no UL paths were given)."""

    paths: PathSet
    model_order: int
    cost: float
    n_iterations: int
    converged: bool
    warm_started: bool = False
    noise_variance_w: float = math.nan
    start: str = "cold"
    start_reason: str = "no warm start given"
    joint: bool = False
    joint_reason: str = ""


class ChannelEstimator:
    """Estimate the paths of one observation (either link) with the configured mode."""

    def __init__(self, cfg: SystemConfig, params: EstimatorParams | None = None) -> None:
        self.cfg = cfg
        self.params = params if params is not None else EstimatorParams()
        p = self.params
        self.noise_variance_w = float(cfg.noise_variance_w if p.noise_variance_w is None else p.noise_variance_w)
        self._geom = {link: Geometry.from_config(cfg, link) for link in Link}
        i_dim, j_dim = cfg.n_z * (p.n_z_aug + 1), cfg.n_x * (p.n_x_aug + 1)
        if cfg.n_subcarriers - p.n_z_aug - p.n_x_aug < 2:
            raise EstimatorError(
                f"n_z_aug={p.n_z_aug}, n_x_aug={p.n_x_aug} leave fewer than 2 subcarriers of "
                f"n_subcarriers={cfg.n_subcarriers}"
            )
        self._cpd_rank_cap = min(i_dim, j_dim, p.max_paths)
        kernels.warm_up()  # the compiled kernels loaded now, not on the first observation
        ground = GroundModel(rotation_matrix(*cfg.rsu_rpy_rad), p.rsu_height_m, p.cru_height_m)
        self._ground = ground
        self._settings = OrderSettings(
            threshold=p.glrt_threshold,
            max_paths=p.max_paths,
            lm_max_iterations=p.lm_max_iterations,
            lm_tolerance=p.lm_tolerance,
            ground=ground if p.seed_ground_bounce else None,
            split_delay_s=p.split_delay_s,
            lm_stall_tolerance=p.lm_stall_tolerance if p.lm_stall_tolerance > 0 else None,
        )

    # ------------------------------------------------------------------ helpers
    def _check(self, obs: ChannelObservation) -> Geometry:
        geom = self._geom[obs.link]
        expected = (geom.n_z, geom.n_x, geom.n_subcarriers)
        if obs.data.shape != expected:
            raise EstimatorError(f"data has shape {obs.data.shape} for link {obs.link.value!r}, expected {expected}")
        return geom

    def _result(
        self,
        obs: ChannelObservation,
        s2: float,
        fit: Fit,
        n_iter: int,
        converged: bool,
        warm: bool,
        reason: str = "no warm start given",
    ) -> EstimationResult:
        geom = self._geom[obs.link]
        if self.params.mode == "ml":  # endfire aliases of the final ML fit (core.alias)
            ymat = obs.data.reshape(geom.n_spatial, geom.n_subcarriers)
            fit, n_alias = resolve_aliases(ymat, fit, geom, s2, self._settings, mirror=self.params.endfire_mirror)
            n_iter += n_alias
        theta = normalise_theta(fit.theta, geom)
        order = np.argsort(theta[:, 0], kind="stable")
        theta, gains = theta[order], fit.gains[order]
        p = theta.shape[0]
        tau, az, el = to_azel(theta, geom)
        paths = PathSet(obs.link, obs.stamp_ns, tau, az, el, gains)
        return EstimationResult(
            paths, p, float(fit.cost), int(n_iter), bool(converged), warm, float(s2), "warm" if warm else "cold", reason
        )

    def _start(self, ymat: ComplexArray, data: ComplexArray, geom: Geometry, s2: float) -> tuple[FloatArray, int, bool]:
        """Cold start: SA-CPD components (UL) or ESPRIT delays (DL); (theta, ALS its, converged)."""
        p = self.params
        if geom.link is Link.DL:
            tau = delay.esprit_delays(
                ymat[0],
                geom.subcarrier_spacing_hz,
                s2,
                max_paths=p.max_paths,
                factor=p.cpd_rank_factor,
            )
            return tau[:, None], 0, True
        tensor = cpd.augment(data, p.n_z_aug, p.n_x_aug)
        eig = cpd.frequency_eig(tensor)
        rank = min(cpd.noise_rank(tensor, s2, factor=p.cpd_rank_factor, eig=eig), self._cpd_rank_cap)
        if rank == 0:
            return np.zeros((0, 3)), 0, True
        sweeps = p.als_max_iterations if p.mode == "sa-cpd" else min(p.als_max_iterations, p.ml_start_als_iterations)
        res = cpd.cpd_als(tensor, rank, max_iterations=sweeps, tolerance=p.als_tolerance, freq_eig=eig)
        tae = cpd.component_parameters(res, geom, p.n_z_aug, p.n_x_aug)
        return from_azel(tae[:, 0], tae[:, 1], tae[:, 2], geom), res.n_iterations, res.converged

    def _separated(self, ymat: ComplexArray, theta: FloatArray, geom: Geometry, s2: float) -> FloatArray:
        """The ML start keeps one CPD component per resolution cell (the strongest): with several
        paths in a cell the raw factors are far off (docs/conventions.md, "Measured facts") and splitting a cell from a
        bad start ends in poor local optima; the GLRT's image and residual proposals restore
        the in-cell paths from a sound one-path fit."""
        if theta.shape[0] < 2:
            return theta
        power = np.abs(evaluate(ymat, theta, geom, s2).gains)
        kept: list[int] = []
        for i in np.argsort(-power, kind="stable"):
            if all(cell_distance(theta[i], theta[j], geom) > self.params.cell_merge for j in kept):
                kept.append(int(i))
        return theta[np.sort(np.array(kept))]

    def _ml(
        self,
        ymat: ComplexArray,
        theta0: FloatArray,
        geom: Geometry,
        s2: float,
        *,
        cold: bool = False,
        reseed: bool = True,
    ) -> tuple[Fit, int]:
        """Polish, prune, grow. A cold start whose CPD components share resolution cells is run
        twice, from the raw components and from one component per cell, and the fit with the
        lower GLRT-penalised cost (cost + threshold x order) is kept."""
        if cold:
            merged = self._separated(ymat, theta0, geom, s2)
            if merged.shape[0] < theta0.shape[0]:
                fit_a, n_a = self._ml(ymat, theta0, geom, s2, reseed=reseed)
                fit_b, n_b = self._ml(ymat, merged, geom, s2, reseed=reseed)
                thr = self.params.glrt_threshold
                better_b = fit_b.cost + thr * fit_b.theta.shape[0] < fit_a.cost + thr * fit_a.theta.shape[0]
                return (fit_b if better_b else fit_a), n_a + n_b
        s = self._settings
        fit = polish(ymat, theta0, geom, s2, **s.lm_options())
        n_iter = fit.n_iterations
        if reseed:
            fit, n = reseed_bounces(ymat, fit, geom, s2, s)
            n_iter += n
        fit, n = prune(ymat, fit, geom, s2, s, repolish=True)
        n_iter += n
        order = fit.theta.shape[0]
        fit, n = grow(ymat, fit, geom, s2, s)
        n_iter += n
        if reseed and fit.theta.shape[0] != order:
            fit, n = reseed_bounces(ymat, fit, geom, s2, s)
            fit, n2 = prune(ymat, fit, geom, s2, s, repolish=True)
            n_iter += n + n2
        return fit, n_iter

    @staticmethod
    def _explained(ymat: ComplexArray, theta: FloatArray, geom: Geometry, s2: float) -> float:
        """Share of the signal energy (||Y||^2 / sigma^2 - N, the expected noise part removed)
        that the paths ``theta`` explain with least-squares gains, before any polish: near 1 for
        the previous exchange's paths on a smooth sequence, near 0 when the channel changed.
        1.0 when there is no signal above the noise to explain."""
        energy = float(np.vdot(ymat, ymat).real) / s2
        signal = energy - ymat.size
        if signal <= 3.0 * math.sqrt(ymat.size):
            return 1.0
        return (energy - evaluate(ymat, theta, geom, s2).cost) / signal

    def _warm_theta(self, warm: PathSet, link: Link) -> FloatArray:
        if Link(warm.link) is not link:
            raise EstimatorError(f"warm_start.link={warm.link.value!r} does not match the observation's {link.value!r}")
        keep = warm.subset(np.flatnonzero(warm.finite_mask()))
        geom = self._geom[link]
        return from_azel(keep.delay_s, keep.azimuth_rad, keep.elevation_rad, geom)[: self.params.max_paths]

    # ------------------------------------------------------------------ public
    def estimate(self, obs: ChannelObservation, *, warm_start: PathSet | None = None) -> EstimationResult:
        """Paths of ``obs`` (docs/conventions.md, "Channel-parameter estimation"); ``warm_start``:
        the previous exchange's paths of the same link (ml mode only; ignored by the other modes)."""
        geom = self._check(obs)
        ymat = obs.data.reshape(geom.n_spatial, geom.n_subcarriers)
        s2 = estimate_noise_variance(ymat) if self.params.estimate_noise else self.noise_variance_w
        if not s2 > 0:
            raise EstimatorError(f"estimated noise variance {s2!r} W is not positive (data all zero?)")
        mode = self.params.mode
        if mode == "periodogram":
            fit = self._periodogram(ymat, geom, s2)
            return self._result(obs, s2, fit, 0, True, False)
        if mode == "sa-cpd":
            theta0, n_als, conv = self._start(ymat, obs.data, geom, s2)
            ev = evaluate(ymat, theta0, geom, s2)
            fit = Fit(ev.theta, ev.gains, ev.cost, 0, conv, ev.residual)
            fit, _ = prune(ymat, fit, geom, s2, self._settings, repolish=False)
            return self._result(obs, s2, fit, n_als, conv, False)
        reason = "no warm start given"
        if warm_start is not None:
            theta_w = self._warm_theta(warm_start, obs.link)
            reason = "warm start has no finite path"
            explained = self._explained(ymat, theta_w, geom, s2) if theta_w.shape[0] else 0.0
            if theta_w.shape[0] and explained < self.params.warm_min_explained:
                reason = (
                    f"warm start explains {100 * explained:.0f} % of the signal energy"
                    f" (< warm_min_explained {self.params.warm_min_explained:g})"
                )
            elif theta_w.shape[0]:
                fit_w, n_w = self._ml(ymat, theta_w, geom, s2, reseed=False)
                problem = warm_fit_problem(fit_w, theta_w, geom, ymat.size, self.params)
                if not problem:
                    return self._result(obs, s2, fit_w, n_w, fit_w.converged, True, "warm fit passed")
                theta0, n_als, _ = self._start(ymat, obs.data, geom, s2)
                fit_c, n_c = self._ml(ymat, theta0, geom, s2, cold=True)
                thr = self.params.glrt_threshold
                # A degenerate warm fit must beat a non-degenerate cold one by a path's worth
                # (the GLRT threshold) to be kept; otherwise the lower penalised cost wins.
                margin = 0.0
                if problem.startswith("degenerate"):
                    if not degenerate_pair(fit_c, geom, self.params):
                        margin = thr
                pen_w = fit_w.cost + thr * fit_w.theta.shape[0] + margin
                pen_c = fit_c.cost + thr * fit_c.theta.shape[0]
                n_all = n_w + n_c + n_als
                keep = fit_w if pen_w <= pen_c else fit_c
                note = f"{problem}; cold compared, {'warm' if keep is fit_w else 'cold'} kept"
                return self._result(obs, s2, keep, n_all, keep.converged, keep is fit_w, note)
        theta0, n_als, _ = self._start(ymat, obs.data, geom, s2)
        fit, n = self._ml(ymat, theta0, geom, s2, cold=True)
        return self._result(obs, s2, fit, n + n_als, fit.converged, False, reason)

    def estimate_joint(self, obs: ChannelObservation, ul_paths: PathSet, plain: EstimationResult | None = None
                       ) -> EstimationResult:
        """The DL paths of ``obs`` with the same exchange's UL paths ``ul_paths`` as side
        information (``core.joint``; docs/estimator.md, "Joint DL"). ``plain``: the DL-alone
        estimate of ``obs`` (None: estimated here, cold), the fallback.

        The joint fit is kept when its GLRT-penalised cost, cost + threshold x (1 + extras) (the
        offset and the complex factor count as one path), is at most the plain fit's,
        cost + threshold x P, plus one threshold when the template explains the DL without
        extras: the plain fit must then explain the data better by more than one path's worth to
        replace UL paths that are known to exist (the UL's estimation errors make the template
        fit a few sigma^2 worse than free delays would). A fit that needs extras gets no such
        margin: side information from another exchange or geometry is fitted as a weak template
        plus extras that redo the DL-alone fit, at about its cost. A joint fit that passes is then
        kept only where it predicts the better round-trip range of the earliest pair
        (``joint_dl_range_test``, :func:`.range_test.range_test`: 3 v_U + v_s < b^2 + v_P). Otherwise, and
        when ``joint_dl`` is off, the mode is not ml or the UL paths carry nothing, the plain
        estimate is returned (``joint`` False, ``joint_reason`` says why). Raises EstimatorError
        when ``obs`` is not a DL observation, ``ul_paths`` not UL paths, or their stamps differ."""
        if obs.link is not Link.DL:
            raise EstimatorError(f"estimate_joint estimates the DL; got an observation of link {obs.link.value!r}")
        if Link(ul_paths.link) is not Link.UL:
            raise EstimatorError(f"ul_paths.link={ul_paths.link.value!r}: the side information must be UL paths")
        if int(ul_paths.stamp_ns) != int(obs.stamp_ns):
            raise EstimatorError(f"ul_paths.stamp_ns={ul_paths.stamp_ns} differs from the observation's "
                                 f"{obs.stamp_ns}: side information must be the same exchange's")
        if plain is None:
            plain = self.estimate(obs)
        p = self.params
        if not p.joint_dl:
            return dataclasses.replace(plain, joint_reason="joint_dl off")
        if p.mode != "ml":
            return dataclasses.replace(plain, joint_reason=f"joint DL needs mode ml (mode {p.mode})")
        geom = self._check(obs)
        ymat = obs.data.reshape(geom.n_spatial, geom.n_subcarriers)
        s2 = plain.noise_variance_w
        finite = ul_paths.finite_mask()
        keep = ul_paths if bool(np.all(finite)) else ul_paths.subset(np.flatnonzero(finite))
        fit = joint.fit_joint(ymat, keep, geom, s2, self._settings, p.max_paths)
        if fit is None:
            return dataclasses.replace(plain, joint_reason="UL paths carry no finite path with energy")
        thr = p.glrt_threshold
        pen_j = fit.cost + thr * (1 + fit.n_extras)
        pen_p = plain.cost + thr * plain.model_order + (thr if fit.n_extras == 0 else 0.0)
        summary = (f"joint cost {fit.cost:.1f} ({len(keep)} UL paths, {fit.n_extras} extra) vs plain "
                   f"{plain.cost:.1f} ({plain.model_order} paths)")
        if pen_j > pen_p:
            return dataclasses.replace(plain, joint_reason=f"plain kept: {summary}")
        if p.joint_dl_range_test:
            test = range_test(keep, plain.paths, self.cfg, self.noise_variance_w, self._ground)
            if test is not None and not test.keep_joint:
                reason = f"plain kept by the range test: {test.summary()}; {summary}"
                return dataclasses.replace(plain, joint_reason=reason)
            if test is not None:
                summary = f"{summary}; {test.summary()}"
        paths = tied_paths(keep, fit.offset_s, fit.scale, fit.extra_delay_s, fit.extra_gain, geom.delay_period_s)
        return dataclasses.replace(plain, paths=paths, model_order=len(paths), cost=fit.cost,
                                   n_iterations=plain.n_iterations + fit.n_iterations, converged=fit.converged,
                                   joint=True, joint_reason=f"joint kept: {summary}")

    def _periodogram(self, ymat: ComplexArray, geom: Geometry, s2: float) -> Fit:
        theta = np.zeros((0, geom.n_theta))
        ev = evaluate(ymat, theta, geom, s2)
        while theta.shape[0] < self.params.max_paths:
            row = normalise_theta(periodogram.peak_3d(ev.residual, geom)[None, :], geom)
            cand = evaluate(ymat, np.concatenate([theta, row], axis=0), geom, s2)
            if ev.cost - cand.cost <= self.params.glrt_threshold:
                break
            theta, ev = cand.theta, cand
        return Fit(ev.theta, ev.gains, ev.cost, 0, True, ev.residual)


__all__ = ["MODES", "ChannelEstimator", "EstimationResult", "EstimatorParams"]
