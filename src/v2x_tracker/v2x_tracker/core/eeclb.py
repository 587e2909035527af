"""Estimated error covariance lower bounds EECLB-LOS and EECLB-NLOS (paper Sec. III-B;
docs/conventions.md, "Position fix, EECLB and gating"): the measurement covariance R_k of the
position fix, or its information Y_k = R_k^-1.

Chain, per exchange:

1. Per link l, the Fisher information of the observation, Xi_l = 2 / sigma^2 Re{J_l^H J_l}
   (v2x_msgs_py.core.model.fisher_information), evaluated at the ESTIMATED path parameters (the
   set G_k in place of the unknown truth). Parameters per path: (tau, az, el, Re rho, Im rho) on
   the UL, (tau, Re rho, Im rho) on the DL.
2. Nuisance removal by Schur complement (:mod:`.nuisance`): the gains (and, in ``nlos`` mode,
   every parameter of the other paths in the LoS resolution cell) are nuisance; what is kept is
   the equivalent FIM of the LoS (tau_UL, az, el) on the UL and of tau_DL on the DL. In
   ``joint`` mode the DL's nuisance also holds the UL's in-cell paths the DL estimate merged
   (:func:`.nuisance.joint_dl_paths`: both links see the same paths, shifted by twice the clock
   bias).
3. The links are independent, so the FIM of eta = [tau_DL, tau_UL, az, el] is
   block-diagonal: F_eta = diag(J_DL, J_UL).
4. Map to the position: with T = d eta / d[x, y, z, b] (geometry.los_channel_jacobian at
   the PREDICTED position m_{k|k-1}, antenna height as z), the position FIM is
   T^T F_eta T [4, 4] in (x, y, z, b).
5. R_k = [(T^T F_eta T)^{-1}]_{0:2, 0:2}: the clock bias b AND the height z are
   marginalised (full 4 x 4 inverse, then the x-y block), the paper's ECLB of a block of
   the inverse. Why not treat z as known: the fix of :mod:`.fix` does not use the known
   height (it is x_RSU + r R u from (r, az, el) alone), and T is square and invertible, so
   this inverse is exactly the first-order covariance of the horizontal part of the fix
   that the filter receives, T^{-1} F_eta^{-1} T^{-T}. Conditioning on z would describe a
   different (height-constrained) estimator and understate the fix's error.

Paths outside the LoS resolution cell (v2x_msgs_py.core.model.resolution_cell, direction cosines
compared modulo their period) are omitted (paper).

Steps 1-2 do not depend on the position (with ``angles_at='position'`` the UL LoS information is
kept in (tau, u_x, u_z) and mapped with G at the position's angles): :func:`eeclb_terms` computes
them once and :func:`eeclb_at` does the rest at a position, so the tracker's iterated update
re-evaluates the bound at the posterior cheaply; :func:`eeclb_detail` is the two in one call.

Ill-conditioned information (near the array's endfire). With the array's horizontal axis
along the lane, a CRU far down the lane arrives close to |az| = 90 deg, where the lateral
position has almost no first-order information while the range is excellent. R_k is then
(near-)singular in one direction; instead of discarding the fix, :func:`eeclb_detail` computes
the position information Y = R_k^-1 in information form (:func:`position_information`, Schur
complements of the well-conditioned z and b pivots, no ill-conditioned inverse) and flags
``information_form``: the filter updates with Y (exact where Y is singular), the published R_k
has the unobserved variance capped at SINGULAR_COVARIANCE_M2. An azimuth estimate on the model's
boundary |az| = pi/2 (:func:`on_endfire_boundary`, which includes the estimator's projection onto the
visible disk) has its angular derivatives evaluated at the predicted angles
(``angles_from_prediction``); the criterion and the reasons are in :func:`eeclb_detail`.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core import geometry, model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.core.reciprocity import Tie, find_tie
from v2x_msgs_py.types import Link, PathSet, SystemConfig

from ..errors import TrackerError
from .fix import rsu_rotation
from .nuisance import joint_dl_paths, joint_los_covariance, los_information, spd_inverse

FloatArray = npt.NDArray[np.float64]

#: ``los``: the LoS path alone per link; ``nlos``: the LoS and every estimated path in its
#: resolution cell (all their parameters nuisance); ``joint``: ``nlos`` with the DL's cell
#: completed by the UL's in-cell paths (module docstring, step 2), and for a DL tied to the UL
#: (the joint DL estimate, v2x_msgs_py.core.reciprocity) the two-step covariance of the joint
#: model; ``joint-cell``: ``joint`` with the completed cell for a tied DL as well (the tie ignored).
EeclbMode = Literal["los", "nlos", "joint", "joint-cell"]
EECLB_MODES: tuple[str, ...] = ("los", "nlos", "joint", "joint-cell")
#: Where the FIM's angular derivatives are taken (:func:`eeclb_detail`, "Linearisation point of
#: the angles"): ``estimate`` (the plug-in, the paper; the position's angles only on the endfire
#: boundary) or ``position`` (always the angles of the position the EECLB is evaluated at).
AnglesAt = Literal["estimate", "position"]
ANGLES_AT: tuple[str, ...] = ("estimate", "position")

#: [m^2] (1 km)^2: the variance cap of an unobserved direction in the published R_k
#: (information form), the largest variance R_k may have to be used in covariance form, and the
#: covariance (per axis) returned when the information is unusable (ill-posed).
SINGULAR_COVARIANCE_M2 = 1.0e6
#: Largest condition number of R_k kept in covariance form (eeclb_detail: the switch criterion).
CONDITION_MAX = 1.0e8
#: An UL direction with 1 - |(u_x, u_z)| <= this is on the edge of the visible region, the endfire
#: boundary |az| = pi/2 of the model (:func:`on_endfire_boundary`); the estimator puts a direction
#: that noise carried outside the visible disk on the radius 1 - 1e-12 (v2x_estimator.core.alias,
#: |az| = pi/2 - 1.4e-6 rad), and 1e-9 is cos(el) |cos(az)| <= 4.5e-5. Negative: never.
ENDFIRE_EDGE_TOL = 1.0e-9

@dataclass(frozen=True)
class EeclbResult:
    """R_k, the position information and the intermediate quantities.

    covariance_m2 [2, 2]: R_k (x-y block) [m^2]; when ``information_form`` it is the capped
    covariance V diag(min(1 / lambda_i, SINGULAR_COVARIANCE_M2)) V^T of the information
    Y = V diag(lambda) V^T (finite, for the published fix), and SINGULAR_COVARIANCE_M2 I when
    not ``well_posed``. fix_covariance_m2 [3, 3]: the bound on the 3-D fix (x, y, z), capped the
    same way in information form (NaN when not well posed); channel_fim [4, 4]: the channel
    information of [L_DL, L_UL, az, el] with the delays as path lengths L = c tau [m]
    (F_eta of eta = [tau_DL, tau_UL, az, el] scaled by d tau / d L = 1/c; block diagonal;
    :func:`channel_fim_in_length_units`); well_posed: the information is usable by
    the filter (False: zero gain / no delay information, a predicted position straight below the
    RSU, a singular nuisance block, non-finite or indefinite information, or no direction with
    variance below the cap; ``reason`` says why and the tracker skips the update);
    n_dl_in_cell / n_ul_in_cell: paths used per link (1 in ``los`` mode);
    information_m2inv [2, 2] [1/m^2]: Y, the Fisher information of the horizontal position with
    z and b marginalised (R_k^-1 when R_k is well conditioned; zeros when not well posed);
    information_form: R_k is ill-conditioned (criterion in :func:`eeclb_detail`): the filter must
    use Y (information-form update), not R_k; angles_from_prediction: the angular derivatives
    were evaluated at the angles of the given (predicted) position, because the UL azimuth
    estimate was on the endfire boundary or because ``angles_at='position'``
    (:func:`eeclb_detail`). ``reason`` also carries a note in these two cases ("" otherwise).
    fix_information_m2inv [3, 3] [1/m^2]: in information form the information Y_3 of the 3-D fix
    (b marginalised; :func:`position_information`), the quantity the capped
    ``fix_covariance_m2`` is made from; None in covariance form (it is fix_covariance_m2^-1).
    """

    covariance_m2: FloatArray
    fix_covariance_m2: FloatArray
    channel_fim: FloatArray
    well_posed: bool
    reason: str
    n_dl_in_cell: int
    n_ul_in_cell: int
    information_m2inv: FloatArray = field(default_factory=lambda: np.zeros((2, 2)))
    information_form: bool = False
    angles_from_prediction: bool = False
    fix_information_m2inv: FloatArray | None = None


#: d tau / d L of eta = [tau_DL, tau_UL, az, el] against [L_DL, L_UL, az, el] (L = c tau).
_TAU_PER_LENGTH = np.array([1.0 / SPEED_OF_LIGHT_MPS, 1.0 / SPEED_OF_LIGHT_MPS, 1.0, 1.0])
_TAU_PER_LENGTH.setflags(write=False)


def channel_fim_in_length_units(f_eta_s: FloatArray) -> FloatArray:
    """F of [L_DL, L_UL, az, el] [4, 4] (L = c tau [m]) from F_eta of [tau_DL, tau_UL, az, el]
    (delays in s): F_L = D F_eta D, D = diag(1/c, 1/c, 1, 1). Path lengths keep the entries
    O(1..1e6) (a delay information is O(1e18..1e20) s^-2)."""
    return np.asarray(f_eta_s * np.outer(_TAU_PER_LENGTH, _TAU_PER_LENGTH))


def on_endfire_boundary(azimuth_rad: float, elevation_rad: float, tol: float | None = None) -> bool:
    """The UL direction (az, el) lies on the edge of the visible region, u_x^2 + u_z^2 = 1 with
    u_x = cos(el) sin(az), u_z = sin(el) (|az| = pi/2), to within ``tol`` in the radius
    (None: ENDFIRE_EDGE_TOL as it is at the call): 1 - hypot(u_x, u_z) <= tol. This holds for an
    estimate the estimator projected onto the disk (radius 1 - 1e-12) as well as for |az| = pi/2."""
    radius = math.hypot(math.cos(elevation_rad) * math.sin(azimuth_rad), math.sin(elevation_rad))
    return 1.0 - radius <= (ENDFIRE_EDGE_TOL if tol is None else tol)


def _without_axes(j_ul: FloatArray, aliased_axes: tuple[bool, bool], first: int = 1) -> FloatArray:
    """The information of (..., az, el) with az (x aliased) and/or el (z aliased) unknown, az at
    index ``first`` (1 in the UL's (tau, az, el) [3, 3], 2 in the joint model's eta [4, 4]): each
    removed by a Schur complement, its row and column then zero."""
    out = np.array(j_ul, dtype=np.float64)
    for axis, aliased in ((first, aliased_axes[0]), (first + 1, aliased_axes[1])):
        if aliased and out[axis, axis] > 0.0:
            out = out - np.outer(out[:, axis], out[axis, :]) / out[axis, axis]
            out[axis, :] = out[:, axis] = 0.0
    return out


def _ill_posed(reason: str, n_dl: int, n_ul: int, f_eta: FloatArray | None = None) -> EeclbResult:
    cov = SINGULAR_COVARIANCE_M2 * np.eye(2)
    fim = np.full((4, 4), np.nan) if f_eta is None else channel_fim_in_length_units(f_eta)
    return EeclbResult(cov, np.full((3, 3), np.nan), fim, False, reason, n_dl, n_ul)


def _eig2(a: float, b: float, d: float) -> tuple[float, float]:
    """(lambda_min, lambda_max) of the symmetric [[a, b], [b, d]] (closed form)."""
    half_tr = 0.5 * (a + d)
    rad = math.hypot(0.5 * (a - d), b)
    return half_tr - rad, half_tr + rad


def _well_conditioned(a: float, b: float, d: float) -> bool:
    """The switch criterion of :func:`eeclb_detail`: R = [[a, b], [b, d]] [m^2] is finite,
    positive definite, lambda_max(R) <= SINGULAR_COVARIANCE_M2 and
    cond(R) = lambda_max / lambda_min <= CONDITION_MAX."""
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(d)):
        return False
    lo, hi = _eig2(a, b, d)
    return lo > 0.0 and hi <= SINGULAR_COVARIANCE_M2 and hi <= CONDITION_MAX * lo


def capped_covariance(information: FloatArray, cap_m2: float = SINGULAR_COVARIANCE_M2) -> FloatArray:
    """V diag(min(1 / lambda_i, cap)) V^T for the PSD information V diag(lambda) V^T [n, n]:
    the covariance with every direction of variance above ``cap_m2`` (or of no information)
    capped at ``cap_m2`` [m^2]. Finite, symmetric positive definite."""
    lam, vec = np.linalg.eigh(0.5 * (information + information.T))
    var = np.full_like(lam, cap_m2)
    seen = lam > 1.0 / cap_m2
    var[seen] = 1.0 / lam[seen]
    out = (vec * var) @ vec.T
    return np.asarray(0.5 * (out + out.T))


def position_information(channel_fim: FloatArray, predicted_position_m: FloatArray, cfg: SystemConfig
                         ) -> tuple[FloatArray, FloatArray]:
    """(Y [2, 2], Y_3 [3, 3]) [1/m^2]: the Fisher information of the horizontal position (z and
    b marginalised) and of the 3-D position (b marginalised), in information form.

    ``channel_fim`` is the channel information of [L_DL, L_UL, az, el] in path-length units
    (:func:`channel_fim_in_length_units`, as in ``EeclbResult.channel_fim``).
    F = T^T F_L T [4, 4] in (x, y, z, b) with T = d[L_DL, L_UL, az, el] / d[x, y, z, b]
    (geometry.los_channel_jacobian at the predicted position, delay rows times c);
    Y_3 = F_xyz - F_xyz,b F_bb^-1 F_b,xyz and Y = Y_3,xy - Y_3,xy,z Y_3,zz^-1 Y_3,z,xy (Schur
    complements). Only the scalars F_bb = J_DL + J_UL,tau (the clock
    bias is seen with opposite signs on the two links) and Y_3,zz (the height, seen by the range
    and the elevation) are divided by; neither degenerates when the azimuth information does, so
    Y is accurate even when it is (near-)singular, which R_k = Y^-1 cannot be. Y = R_k^-1
    whenever R_k exists (module docstring, step 5; tested). Raises TrackerError when F_bb or
    Y_3,zz is not positive.
    """
    t = geometry.los_channel_jacobian(predicted_position_m, cfg.rsu_position, rsu_rotation(cfg))
    t = t / _TAU_PER_LENGTH[:, None]  # d[L_DL, L_UL, az, el] / d[x, y, z, b]
    f = t.T @ channel_fim @ t
    f = 0.5 * (f + f.T)
    f_bb = float(f[3, 3])
    if not (f_bb > 0.0 and math.isfinite(f_bb)):
        raise TrackerError(f"no clock-bias information (F_bb = {f_bb!r})")
    y3 = f[:3, :3] - np.outer(f[:3, 3], f[3, :3]) / f_bb
    y3 = 0.5 * (y3 + y3.T)
    f_zz = float(y3[2, 2])
    if not (f_zz > 1e-12 * float(np.max(np.abs(y3))) and math.isfinite(f_zz)):
        raise TrackerError(f"no height information to marginalise (Y_zz = {f_zz!r})")
    y2 = y3[:2, :2] - np.outer(y3[:2, 2], y3[2, :2]) / f_zz
    return np.asarray(0.5 * (y2 + y2.T)), np.asarray(y3)


def fix_jacobian(predicted_position_m: FloatArray, cfg: SystemConfig) -> FloatArray:
    """D = d x / d[r, az, el] [3, 3] of the fix x = x_RSU + r R u(az, el) at the predicted
    position: D = R [u, r du/daz, r du/del]. D = M^{-1} with M = geometry.range_azel_jacobian,
    so D Sigma_q D^T equals the x-y-z block of (T^T F_eta T)^{-1} (T = los_channel_jacobian)
    when b is marginalised (module docstring, step 5)."""
    rot = rsu_rotation(cfg)
    # geometry.range_azel, unrolled: v = R^T (x - x_RSU), u = v / r.
    vx, vy, vz = (rot.T @ (np.asarray(predicted_position_m, dtype=np.float64) - cfg.rsu_position)).tolist()
    rho = math.hypot(vx, vy)
    r = math.hypot(rho, vz)
    ce, se = rho / r, vz / r
    sa, ca = (vx / rho, vy / rho) if rho > 0.0 else (0.0, 1.0)
    local = np.array([[ce * sa, r * ce * ca, -r * se * sa], [ce * ca, -r * ce * sa, -r * se * ca], [se, 0.0, r * ce]])
    return rot @ local


def eeclb_detail(
    dl: PathSet,
    ul: PathSet,
    dl_index: int,
    ul_index: int,
    predicted_position_m: npt.ArrayLike,
    cfg: SystemConfig,
    *,
    mode: EeclbMode = "los",
    noise_variance_w: float | None = None,
    aliased_axes: tuple[bool, bool] = (False, False),
    angles_at: AnglesAt = "estimate",
) -> EeclbResult:
    """EECLB with diagnostics (module docstring); see :func:`eeclb`.

    ``aliased_axes`` (x, z): the UL path is an alias of the LoS on that axis of the array
    (v2x_tracker.core.identify, "Aliases"): its azimuth (x) or elevation (z) information is
    removed (Schur complement: the direction cosine of that axis unknown), so the fix informs its
    range and the other axis only (information form).

    Covariance route (the common case): R_k = [D Sigma_q D^T]_{0:2, 0:2}, Sigma_q = L F_eta^{-1}
    L^T the bound on q = [r, az, el] (L = d q / d eta, r = c (tau_DL + tau_UL) / 2) and
    D = :func:`fix_jacobian`: the same number as the x-y block of (T^T F_eta T)^{-1} with T from
    geometry.los_channel_jacobian (tested against the literal chain, test/support/eeclb_oracle.py),
    at a fraction of the cost.

    Ill-conditioned R_k, the switch criterion. R_k is used as is (``information_form`` False,
    Joseph update) iff it is finite, positive definite, lambda_max(R_k) <= SINGULAR_COVARIANCE_M2
    (1e6 m^2) and cond(R_k) = lambda_max / lambda_min <= CONDITION_MAX (1e8), i.e. iff the
    information Y = R_k^-1 has lambda_min(Y) >= 1e-6 m^-2 and cond(Y) <= 1e8
    (:func:`_well_conditioned`). Otherwise (typically the CRU near the array's endfire, where
    the lateral position has almost no first-order information) Y is computed in information form
    (:func:`position_information`, no inversion of an ill-conditioned matrix); if Y is finite and
    positive semidefinite (eigenvalues >= -1e-10 lambda_max, then clipped at 0) with at least one
    direction of variance <= the cap, the result is well posed with ``information_form`` True,
    ``information_m2inv`` = Y and ``covariance_m2`` = :func:`capped_covariance` of Y (the
    unobserved direction's variance capped at SINGULAR_COVARIANCE_M2). The filter then updates in
    information form with Y (:func:`v2x_tracker.core.kalman.update_information`), which is exact
    where Y is singular.

    Azimuth estimate on the endfire boundary (``angles_from_prediction``). The model's direction
    u_x = cos(el) sin(az) cannot exceed cos(el), so an ML estimate of a CRU near endfire often sits
    on |az| = pi/2: the estimator projects a direction outside the visible disk onto the radius
    1 - 1e-12, i.e. |az| = pi/2 - 1.4e-6 rad (:func:`on_endfire_boundary`: within
    ENDFIRE_EDGE_TOL = 1e-9 of the disk's edge in the radius). The array measures
    the spatial frequencies (u_x, u_z); their information does not depend on the angles (the
    one-path FIM is G^T J_u G with J_u constant and G = d(u_x, u_z)/d(az, el) =
    :func:`angle_jacobian_at`), and all the angular degeneracy at |az| = pi/2 sits in G
    (d u_x / d az = cos(el) cos(az) = 0). That zero is a property of the constrained
    parametrisation at the boundary point, not of the data: the plug-in at the boundary claims zero
    lateral information for a CRU whose true azimuth (e.g. 88.5 deg at y = -60 m) carries plenty.
    The EECLB already evaluates the geometry (T) at the predicted position m_{k|k-1}; on the
    boundary we evaluate G there too, i.e. the FIM's angular derivatives at the angles predicted
    from m_{k|k-1} (the gains, the delays and the phases of the atoms stay the estimates), which
    makes the chain "information of u at the estimate, mapped to the position at the prediction"
    consistent. When the prediction is itself on the array axis (or is the fix, as in snapshot
    mode and for a first-fix start), G stays singular and the information form takes over. Off
    the boundary (1 - hypot(u_x, u_z) > 1e-9, e.g. 1e-3 rad below it) the plug-in is kept, as the
    paper defines the EECLB; a near-singular plug-in then goes through the information form. (Before
    the criterion was taken in the radius, it was |az| within 1e-9 rad of pi/2, which the projected
    estimates at pi/2 - 1.4e-6 rad never met: on the real chain the rule did not fire.) The alternative, the plug-in at
    the boundary (zero lateral information, handled exactly by the information form; it is
    continuous in the estimate, which this choice is not at |az| = pi/2), was measured and
    rejected (bench/tracker.py ``endfire_lane``, CRB-distributed errors in (u_x, u_z), azimuth
    clipped, gated EECLB-LOS, 40 runs): at 0.5 m lateral offset (16 % of the estimates on the
    boundary) it gives RMSE_x 0.28 m and mean NEES 3.2 against 0.17 m and 2.4 here (2 is
    consistent). Dropping the lateral information of exactly the clipped estimates leaves the
    filter the others, whose u_x errors mostly point away from the boundary: a truncated sample,
    biased laterally. Keeping them with the information of the predicted geometry treats a
    clipped estimate like a winsorised one. In ``nlos`` mode the other in-cell (nuisance) paths are parametrised
    by (u_x, u_z) anyway (:func:`.nuisance.los_information`), so a bounce on the boundary cannot make the
    nuisance block singular.

    Linearisation point of the angles (``angles_at``; docs/tracker.md, "Linearisation point").
    ``estimate`` is the paper's plug-in: G = d(u_x, u_z)/d(az, el) at the estimated angles, except on
    the boundary (above). ``position`` takes G at the angles of ``predicted_position_m`` always, so
    the LoS information of the position is Y = (d u / d p)^T J_u (d u / d p) with J_u the
    information of the spatial frequencies at the estimate (gains, delays, the other paths) and
    d u / d p = G(az(p), el(p)) d(az, el)/d p taken at ONE point p. With the plug-in, near endfire
    the lateral information is proportional to cos^2(az_hat): it depends on the estimate's own
    lateral error (an estimate nearer the axis claims less), so the filter weights the fixes by
    their error and averages a biased sample (docs/tracker.md). ``angles_from_prediction`` is
    then True for every result evaluated at a position other than the estimate.
    """
    terms = eeclb_terms(dl, ul, dl_index, ul_index, cfg, mode=mode, noise_variance_w=noise_variance_w,
                        aliased_axes=aliased_axes, angles_at=angles_at)
    return eeclb_at(terms, predicted_position_m)


@dataclass(frozen=True, eq=False)
class EeclbTerms:
    """What :func:`eeclb_detail` takes from the paths alone, independent of the position it is
    evaluated at (:func:`eeclb_terms`), so that an iterated update re-evaluates the bound at
    another position without recomputing them (:func:`eeclb_at`): the validated inputs, the
    reciprocity tie, the resolution cells (the DL's completed in ``joint`` mode), the DL's LoS
    delay information, and with ``angles_at='position'`` the UL LoS information in the native
    parameters (tau, u_x, u_z) with every nuisance removed (its angles enter only through G,
    :func:`eeclb_detail`, "Linearisation point of the angles")."""

    dl: PathSet
    dl_given: PathSet
    ul: PathSet
    dl_index: int
    ul_index: int
    cfg: SystemConfig
    sigma2: float
    aliased_axes: tuple[bool, bool]
    angles_at: AnglesAt
    tie: Tie | None
    idx_ul: npt.NDArray[np.intp] | None
    n_dl: int
    n_ul: int
    j_dl: FloatArray | None = None
    j_ul_native: FloatArray | None = None
    failure: str = ""


def eeclb_terms(
    dl: PathSet,
    ul: PathSet,
    dl_index: int,
    ul_index: int,
    cfg: SystemConfig,
    *,
    mode: EeclbMode = "los",
    noise_variance_w: float | None = None,
    aliased_axes: tuple[bool, bool] = (False, False),
    angles_at: AnglesAt = "estimate",
) -> EeclbTerms:
    """The position-independent part of :func:`eeclb_detail` (:class:`EeclbTerms`); raises
    TrackerError naming the bad argument."""
    if angles_at not in ANGLES_AT:
        raise TrackerError(f"angles_at={angles_at!r} must be one of {list(ANGLES_AT)}")
    if mode not in EECLB_MODES:
        raise TrackerError(f"mode={mode!r} must be one of {list(EECLB_MODES)}")
    if dl.link is not Link.DL or ul.link is not Link.UL:
        raise TrackerError(f"dl.link={dl.link.value!r}, ul.link={ul.link.value!r}: expected 'dl' and 'ul'")
    if not 0 <= dl_index < len(dl):
        raise TrackerError(f"dl_index={dl_index!r} outside the {len(dl)} paths of the DL")
    if not 0 <= ul_index < len(ul):
        raise TrackerError(f"ul_index={ul_index!r} outside the {len(ul)} paths of the UL")
    sigma2 = cfg.noise_variance_w if noise_variance_w is None else float(noise_variance_w)
    if not (sigma2 > 0 and math.isfinite(sigma2)):
        raise TrackerError(f"noise_variance_w={noise_variance_w!r} must be positive and finite")
    if not (math.isfinite(dl.delay_s[dl_index]) and math.isfinite(ul.delay_s[ul_index])
            and math.isfinite(ul.azimuth_rad[ul_index]) and math.isfinite(ul.elevation_rad[ul_index])
            and cmath.isfinite(dl.gain[dl_index]) and cmath.isfinite(ul.gain[ul_index])):
        raise TrackerError(f"non-finite parameters in the LoS pair (dl_index={dl_index}, ul_index={ul_index})")

    tie, dl_given = None, dl
    if mode == "joint":
        tie = find_tie(dl, ul, 1.0 / cfg.subcarrier_spacing_hz, cfg.bandwidth_hz)
    if mode == "los":
        idx_dl = idx_ul = None
        n_dl = n_ul = 1
    else:
        idx_ul = model.resolution_cell(ul, ul_index, cfg)
        if mode in ("joint", "joint-cell"):
            dl, _ = joint_dl_paths(dl, dl_index, ul, ul_index, cfg, idx_ul)
        idx_dl = model.resolution_cell(dl, dl_index, cfg)
        n_dl, n_ul = int(idx_dl.shape[0]), int(idx_ul.shape[0])
    j_dl = j_ul_native = None
    failure = ""
    if not (n_dl == 1 and n_ul == 1):
        assert idx_dl is not None and idx_ul is not None
        try:
            j_dl = los_information(dl, idx_dl, cfg, sigma2)
            if angles_at == "position" and n_ul > 1:
                j_ul_native = los_information(ul, idx_ul, cfg, sigma2, native=True)
        except np.linalg.LinAlgError as exc:
            failure = f"singular nuisance information ({exc})"
    return EeclbTerms(dl, dl_given, ul, dl_index, ul_index, cfg, sigma2, aliased_axes, angles_at, tie, idx_ul,
                      n_dl, n_ul, j_dl, j_ul_native, failure)


def _native_to_angles(j_native: FloatArray, az: float, el: float) -> FloatArray:
    """The (tau, az, el) information M^T J M of the native (tau, u_x, u_z) one, M = d(tau, u_x, u_z) /
    d(tau, az, el) = [[1, 0, 0], [0, g0, g1], [0, 0, g2]] with (g0, g1, g2) =
    v2x_msgs_py.core.model.angle_jacobian_at(az, el) (d u_z / d az = 0)."""
    g0, g1, g2 = model.angle_jacobian_at(az, el)[0].tolist()
    m = np.array([[1.0, 0.0, 0.0], [0.0, g0, g1], [0.0, 0.0, g2]])
    return np.asarray(m.T @ j_native @ m)


def eeclb_at(terms: EeclbTerms, predicted_position_m: npt.ArrayLike) -> EeclbResult:
    """:func:`eeclb_detail` from its position-independent terms, at ``predicted_position_m`` [3]."""
    pos = np.asarray(predicted_position_m, dtype=np.float64)
    if pos.shape != (3,) or not (math.isfinite(pos[0]) and math.isfinite(pos[1]) and math.isfinite(pos[2])):
        raise TrackerError(f"predicted_position_m={pos!r} must be 3 finite numbers")
    dl, ul, dl_index, ul_index, cfg = terms.dl, terms.ul, terms.dl_index, terms.ul_index, terms.cfg
    sigma2, aliased_axes, n_dl, n_ul = terms.sigma2, terms.aliased_axes, terms.n_dl, terms.n_ul
    rsu = cfg.rsu_position
    if math.hypot(float(pos[0] - rsu[0]), float(pos[1] - rsu[1])) < 1e-6:
        return _ill_posed("predicted position straight below the RSU (azimuth undefined)", n_dl, n_ul)
    az_hat, el_hat = float(ul.azimuth_rad[ul_index]), float(ul.elevation_rad[ul_index])
    on_boundary = on_endfire_boundary(az_hat, el_hat)
    note = ""
    at_position = on_boundary or terms.angles_at == "position"
    if at_position:
        _, az_g, el_g = geometry.range_azel(pos, rsu, rsu_rotation(cfg)).tolist()
        if on_boundary:
            note = (f"azimuth estimate {az_hat:.6f} rad on the endfire boundary: angular derivatives at the "
                    f"predicted angles (az {az_g:.6f}, el {el_g:.6f} rad)")
    else:
        az_g, el_g = az_hat, el_hat
    if terms.tie is not None:
        joint_res = _joint_eeclb(terms.dl_given, ul, dl_index, ul_index, terms.tie, pos, cfg, sigma2, aliased_axes,
                                 (az_g, el_g), at_position, note)
        if joint_res is not None:
            return joint_res
    scalar = n_dl == 1 and n_ul == 1
    if scalar:
        # LoS alone: the closed form, the delay decoupled from the angles.
        f_dl = float(model.single_path_information(0.0, 0.0, 0.0, complex(dl.gain[dl_index]), cfg, Link.DL,
                                                   sigma2)[0, 0])
        j_ul = model.single_path_information(float(ul.delay_s[ul_index]), az_g, el_g, complex(ul.gain[ul_index]),
                                             cfg, Link.UL, sigma2)
        j_ul = _without_axes(j_ul, aliased_axes)
        f_tau, a_, b_, c_ = float(j_ul[0, 0]), float(j_ul[1, 1]), float(j_ul[1, 2]), float(j_ul[2, 2])
    else:
        if terms.failure:
            return _ill_posed(terms.failure, n_dl, n_ul)
        assert terms.j_dl is not None and terms.idx_ul is not None
        if terms.j_ul_native is not None:
            j_ul = _native_to_angles(terms.j_ul_native, az_g, el_g)
        else:
            try:
                j_ul = los_information(ul, terms.idx_ul, cfg, sigma2, (az_g, el_g))
            except np.linalg.LinAlgError as exc:
                return _ill_posed(f"singular nuisance information ({exc})", n_dl, n_ul)
        f_dl = float(terms.j_dl[0, 0])
        j_ul = _without_axes(0.5 * (j_ul + j_ul.T), aliased_axes)
        f_tau = float(j_ul[0, 0])
    if not (f_dl > 0.0 and f_tau > 0.0 and math.isfinite(f_dl) and math.isfinite(f_tau)):
        return _ill_posed(f"no delay information (DL {f_dl!r}, UL {f_tau!r})", n_dl, n_ul)
    f_eta = np.zeros((4, 4))
    f_eta[0, 0] = f_dl
    f_eta[1:, 1:] = j_ul
    if not (math.isfinite(a_) and math.isfinite(b_) and math.isfinite(c_) if scalar else np.all(np.isfinite(j_ul))):
        return _ill_posed(f"non-finite UL information {j_ul.tolist()}", n_dl, n_ul, f_eta)

    # Covariance route; kept only when R_k is well conditioned (docstring).
    half_c = 0.5 * SPEED_OF_LIGHT_MPS
    cov_q: FloatArray | None = None
    if scalar:
        det2 = a_ * c_ - b_ * b_
        if det2 > 0.0 and math.isfinite(det2):
            var_r = half_c * half_c * (1.0 / f_dl + 1.0 / f_tau)
            cov_q = np.array([[var_r, 0.0, 0.0], [0.0, c_ / det2, -b_ / det2], [0.0, -b_ / det2, a_ / det2]])
    else:
        det_ul = float(np.linalg.det(j_ul))
        if math.isfinite(det_ul) and det_ul > 1e-12 * f_tau * abs(j_ul[1, 1] * j_ul[2, 2]) and det_ul > 0.0:
            cov_ul = np.linalg.inv(j_ul)
            cov_q = np.empty((3, 3))
            cov_q[0, 0] = half_c * half_c * (1.0 / f_dl + cov_ul[0, 0])
            cov_q[0, 1:] = cov_q[1:, 0] = half_c * cov_ul[0, 1:]
            cov_q[1:, 1:] = cov_ul[1:, 1:]
    res = None if cov_q is None else _covariance_route(cov_q, f_eta, pos, cfg, note, at_position, n_dl, n_ul)
    if res is not None:
        return res
    return _information_route(f_eta, pos, cfg, note, at_position, n_dl, n_ul)


def _covariance_route(cov_q: FloatArray, f_eta: FloatArray, pos: FloatArray, cfg: SystemConfig, note: str,
                      at_position: bool, n_dl: int, n_ul: int) -> EeclbResult | None:
    """:func:`eeclb_detail`'s covariance route: R_k = [D Sigma_q D^T]_{0:2, 0:2} (D =
    :func:`fix_jacobian`, symmetrised), None when R_k is not well conditioned (the caller then
    takes the information route)."""
    d = fix_jacobian(pos, cfg)
    cov3 = d @ cov_q @ d.T
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = cov3.tolist()
    r01 = 0.5 * (r01 + r10)
    cov3 = np.array([[r00, r01, 0.5 * (r02 + r20)], [r01, r11, 0.5 * (r12 + r21)],
                     [0.5 * (r02 + r20), 0.5 * (r12 + r21), r22]])
    if not _well_conditioned(r00, r01, r11):
        return None
    cov = np.array([[r00, r01], [r01, r11]])
    det = r00 * r11 - r01 * r01
    info = np.array([[r11 / det, -r01 / det], [-r01 / det, r00 / det]])
    return EeclbResult(cov, cov3, channel_fim_in_length_units(f_eta), True, note, n_dl, n_ul, info, False,
                       at_position, None)


def _joint_eeclb(dl: PathSet, ul: PathSet, dl_index: int, ul_index: int, tie: Tie, pos: FloatArray,
                 cfg: SystemConfig, sigma2: float, aliased_axes: tuple[bool, bool], angles: tuple[float, float],
                 at_position: bool, note: str) -> EeclbResult | None:
    """:func:`eeclb_detail` in the joint UL/DL model (``joint`` mode with a DL tied to the UL):
    Sigma_eta [4, 4] of the two-step estimator from :func:`.nuisance.joint_los_covariance` (the
    links coupled), F_eta = Sigma_eta^-1, then the same covariance route, Sigma_q = L Sigma_eta L^T
    with L = d[r, az, el] / d eta (r = c (tau_DL + tau_UL) / 2), and the same switch to the
    information route. None when the UL's information of all its paths is singular (two
    components the UL alone cannot tell apart): the caller then takes the resolution cell."""
    n_dl, n_ul = int(np.count_nonzero(dl.finite_mask())), int(np.count_nonzero(ul.finite_mask()))
    try:
        f_eta = spd_inverse(joint_los_covariance(dl, dl_index, ul, ul_index, tie, cfg, sigma2, angles))
    except np.linalg.LinAlgError:
        return None
    f_eta = _without_axes(f_eta, aliased_axes, first=2)
    if not np.all(np.isfinite(f_eta)):
        return _ill_posed(f"non-finite joint information {f_eta.tolist()}", n_dl, n_ul)
    f_tau = float(f_eta[0, 0]), float(f_eta[1, 1])
    if not (f_tau[0] > 0.0 and f_tau[1] > 0.0):
        return _ill_posed(f"no delay information (DL {f_tau[0]!r}, UL {f_tau[1]!r})", n_dl, n_ul, f_eta)
    half_c = 0.5 * SPEED_OF_LIGHT_MPS
    lmat = np.array([[half_c, half_c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    diag = np.diag(f_eta)
    scale = 1.0 / np.sqrt(np.where(diag > 0.0, diag, 1.0))
    f_scaled = f_eta * np.outer(scale, scale)
    if np.all(diag > 0.0) and (lam := np.linalg.eigvalsh(f_scaled))[0] > 1e-12 * lam[-1]:
        cov_eta = np.linalg.inv(f_scaled) * np.outer(scale, scale)
        res = _covariance_route(lmat @ cov_eta @ lmat.T, f_eta, pos, cfg, note, at_position, n_dl, n_ul)
        if res is not None:
            return res
    return _information_route(f_eta, pos, cfg, note, at_position, n_dl, n_ul)


def _information_route(f_eta: FloatArray, pos: FloatArray, cfg: SystemConfig, note: str, at_position: bool,
                       n_dl: int, n_ul: int) -> EeclbResult:
    """:func:`eeclb_detail`'s information route (its docstring): Y without inverting an
    ill-conditioned matrix."""
    f_len = channel_fim_in_length_units(f_eta)
    try:
        y2, y3 = position_information(f_len, pos, cfg)
    except TrackerError as exc:
        return _ill_posed(f"ill-conditioned position information: {exc}", n_dl, n_ul, f_eta)
    if not (np.all(np.isfinite(y2)) and np.all(np.isfinite(y3))):
        return _ill_posed(f"non-finite position information (Y = {y2.tolist()})", n_dl, n_ul, f_eta)
    lo, hi = _eig2(float(y2[0, 0]), float(y2[0, 1]), float(y2[1, 1]))
    if lo < -1e-10 * max(hi, 0.0) or hi <= 0.0:
        return _ill_posed(f"position information is not positive semidefinite (eigenvalues {lo!r}, {hi!r})",
                          n_dl, n_ul, f_eta)
    if hi <= 1.0 / SINGULAR_COVARIANCE_M2:
        return _ill_posed(f"no position information (largest eigenvalue of Y {hi!r} m^-2 <= "
                          f"1 / {SINGULAR_COVARIANCE_M2:g} m^2)", n_dl, n_ul, f_eta)
    if lo < 0.0:  # rounding below zero: clip the eigenvalue (Y = V diag(max(lambda, 0)) V^T)
        lam, vec = np.linalg.eigh(y2)
        y2 = (vec * np.maximum(lam, 0.0)) @ vec.T
        y2 = 0.5 * (y2 + y2.T)
        lo = 0.0
    cond = hi / lo if lo > 0.0 else math.inf
    why = (f"ill-conditioned R_k (cond(Y) = {cond:.3g}, largest variance {1.0 / lo if lo > 0 else math.inf:.3g} m^2): "
           f"information form, unobserved variance capped at {SINGULAR_COVARIANCE_M2:g} m^2")
    reason = f"{note}; {why}" if note else why
    return EeclbResult(capped_covariance(y2), capped_covariance(y3), f_len, True, reason, n_dl, n_ul, y2, True,
                       at_position, y3)


def eeclb(
    dl: PathSet,
    ul: PathSet,
    dl_index: int,
    ul_index: int,
    predicted_position_m: npt.ArrayLike,
    cfg: SystemConfig,
    *,
    mode: EeclbMode = "los",
    noise_variance_w: float | None = None,
) -> FloatArray:
    """R_k [2, 2] [m^2]: EECLB-LOS (``mode="los"``), EECLB-NLOS (``"nlos"``) or EECLB-NLOS with
    the joint UL/DL in-cell paths (``"joint"``, ``"joint-cell"``: :data:`EeclbMode`).

    dl, ul: estimated paths of the two links; dl_index, ul_index: the identified LoS pair;
    predicted_position_m [3]: m_{k|k-1} (x, y, antenna height) [m]; noise_variance_w: the
    per-entry noise variance [W] (default cfg.noise_variance_w). A singular information
    returns SINGULAR_COVARIANCE_M2 I (see :func:`eeclb_detail` for the flag).
    """
    return eeclb_detail(dl, ul, dl_index, ul_index, predicted_position_m, cfg, mode=mode,
                        noise_variance_w=noise_variance_w).covariance_m2
