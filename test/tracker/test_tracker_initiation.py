"""Track initiation (observable R_k, constant-velocity confirmation) and re-initialisation after
a lost gate (v2x_tracker.core.initiation, Tracker; docs/tracker.md "Track initiation").

Geometry of the default scene: RSU at (0, 0, 10) m with the array axis along the lane (map y).
A CRU at (1.6, y, 1.5) moving at 14 m/s along +y; a mirrored (+-u_x endfire alias) fix is the
fix of (1.6, -y, 1.5) (same range, the other side of the RSU); an endfire fix has its UL azimuth
on the model's boundary pi/2 (the EECLB at the fix is then rank 1: information form).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2
from support import synthetic as syn
from v2x_msgs_py.types import Link, PathSet, SystemConfig
from v2x_tracker.core import eeclb as E
from v2x_tracker.core import initiation as I
from v2x_tracker.core.tracker import Tracker, TrackerParams, TrackStep
from v2x_tracker.errors import TrackerError

CFG = SystemConfig()
PERIOD_NS = 100_000_000
SPEED_MPS = 14.0
Y0_M = -40.0
INIT = dict(prior="first-fix", init_max_std_m=5.0, init_confirm_fixes=3, identification="gated",
            covariance_mode="eeclb-nlos")


def _truth(k: int) -> np.ndarray:
    return np.array([1.6, Y0_M + SPEED_MPS * 0.1 * k, 1.5])


def _paths(pos: np.ndarray, k: int, *, az: float | None = None, gain_scale: float = 1.0) -> tuple[PathSet, PathSet]:
    """(DL, UL) of a CRU at ``pos`` with its ground bounce; ``az`` overrides the UL LoS azimuth,
    ``gain_scale`` scales every gain (lower SNR)."""
    stamp = (k + 1) * PERIOD_NS
    dl, ul = syn.path_sets(pos, CFG, stamp_ns=stamp, clock_bias_s=2e-7,
                           extra=[syn.ExtraPath(syn.ground_image(pos), -0.5)])
    a = np.array(ul.azimuth_rad)
    if az is not None:
        a[0] = az
    dl = PathSet(Link.DL, stamp, dl.delay_s, dl.azimuth_rad, dl.elevation_rad, dl.gain * gain_scale)
    ul = PathSet(Link.UL, stamp, ul.delay_s, a, ul.elevation_rad, ul.gain * gain_scale)
    return dl, ul


def _mirror(pos: np.ndarray) -> np.ndarray:
    return np.array([pos[0], -pos[1], pos[2]])


def _run(tracker: Tracker, inputs: list[tuple[PathSet | None, PathSet | None]], k0: int = 0) -> list[TrackStep]:
    """inputs[i] is exchange k0 + i (stamp (k0 + i + 1) T)."""
    return [tracker.step((k0 + k + 1) * PERIOD_NS, dl, ul, exchange_index=k0 + k) for k, (dl, ul) in enumerate(inputs)]


# ---------------------------------------------------------------------------- parameters
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(init_max_std_m=0.0), "init_max_std_m"),
        (dict(init_max_std_m=-1.0), "init_max_std_m"),
        (dict(init_max_std_m=float("nan")), "init_max_std_m"),
        (dict(init_max_std_m="5"), "init_max_std_m"),
        (dict(init_confirm_fixes=0), "init_confirm_fixes"),
        (dict(init_confirm_fixes=2.0), "init_confirm_fixes"),
        (dict(init_confirm_fixes=True), "init_confirm_fixes"),
        (dict(reinit_after_misses=-1), "reinit_after_misses"),
        (dict(reinit_after_misses=1.5), "reinit_after_misses"),
    ],
)
def test_bad_initiation_parameters_name_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(TrackerError, match=field):
        TrackerParams(prior="first-fix", **kwargs)  # type: ignore[arg-type]


def test_defaults_switch_initiation_off() -> None:
    prm = TrackerParams(prior="first-fix")
    assert prm.init_max_std_m is None and prm.init_confirm_fixes == 1 and prm.reinit_after_misses == 0
    assert not prm.initiation_tests
    assert TrackerParams(prior="first-fix", init_confirm_fixes=2).initiation_tests


# ---------------------------------------------------------------------------- pure functions
def test_largest_std_is_the_square_root_of_the_largest_eigenvalue() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        a = rng.normal(size=(2, 2))
        r = a @ a.T * float(rng.uniform(1e-6, 1e4))
        assert math.isclose(I.largest_std_m(r), math.sqrt(np.linalg.eigvalsh(r)[-1]), rel_tol=1e-12)


def test_two_fixes_with_a_diffuse_velocity_prior_give_the_snapshot_formulas() -> None:
    # V -> inf, sigma_a -> 0: position z_2 with R_2, velocity (z_2 - z_1)/dt with covariance
    # (R_1 + R_2)/dt^2 and cross term R_2/dt (the tracker's snapshot mode).
    rng = np.random.default_rng(11)
    dt = 0.1
    for _ in range(10):
        r1, r2 = (b @ b.T + 0.1 * np.eye(2) for b in rng.normal(size=(2, 2, 2)))
        z1, z2 = rng.normal(size=2) * 20, rng.normal(size=2) * 20
        z2 = z1 + rng.normal(size=2) * 0.3  # consistent with the huge velocity prior anyway
        v = 1e10 * np.eye(2)
        kw = dict(sigma_a_mps2=1e-9, predict_step_s=0.01, gate_probability=0.99)
        first = I.confirm(None, 0, z1, r1, None, v, **kw)
        res = I.confirm(first.tentative, int(dt * 1e9), z2, r2, None, v, **kw)
        assert first.tentative.n_fixes == 1 and res.tentative.n_fixes == 2 and not res.restarted
        m, p = res.tentative.mean, res.tentative.covariance
        # (the finite V leaves relative terms of order R / (dt^2 V) ~ 1e-7)
        np.testing.assert_allclose(m[:2], z2, atol=1e-6)
        np.testing.assert_allclose(m[2:], (z2 - z1) / dt, atol=1e-5)
        np.testing.assert_allclose(p[:2, :2], r2, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(p[:2, 2:], r2 / dt, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(p[2:, 2:], (r1 + r2) / dt**2, rtol=1e-6, atol=1e-4)


def test_three_fixes_give_the_weighted_least_squares_constant_velocity_fit() -> None:
    # Independent reference: z_i = p + v (t_i - t_3) + e_i, e_i ~ N(0, R_i), solved by WLS.
    rng = np.random.default_rng(12)
    t = np.array([0.0, 0.1, 0.25])
    rs = [b @ b.T + 0.05 * np.eye(2) for b in rng.normal(size=(3, 2, 2))]
    p_true, v_true = np.array([3.0, -20.0]), np.array([0.5, 14.0])
    zs = [p_true + v_true * (ti - t[-1]) + rng.multivariate_normal(np.zeros(2), ri)
          for ti, ri in zip(t, rs, strict=True)]
    kw = dict(sigma_a_mps2=1e-9, predict_step_s=0.01, gate_probability=0.999999)
    v = 1e10 * np.eye(2)
    res = None
    for ti, zi, ri in zip(t, zs, rs, strict=True):
        res = I.confirm(res.tentative if res else None, round(ti * 1e9), zi, ri, None, v, **kw)
    assert res is not None and res.tentative.n_fixes == 3
    info = np.zeros((4, 4))
    vec = np.zeros(4)
    for ti, zi, ri in zip(t, zs, rs, strict=True):
        a = np.hstack([np.eye(2), (ti - t[-1]) * np.eye(2)])
        w = np.linalg.inv(ri)
        info += a.T @ w @ a
        vec += a.T @ w @ zi
    cov = np.linalg.inv(info)
    np.testing.assert_allclose(res.tentative.mean, cov @ vec, atol=1e-6)
    np.testing.assert_allclose(res.tentative.covariance, cov, rtol=1e-5, atol=1e-8)


def test_an_inconsistent_fix_restarts_the_tentative_track() -> None:
    kw = dict(sigma_a_mps2=0.1, predict_step_s=0.01, gate_probability=0.99)
    v = 400.0 * np.eye(2)
    r = 0.25 * np.eye(2)
    first = I.confirm(None, 0, np.array([1.6, -60.0]), r, None, v, **kw)
    res = I.confirm(first.tentative, PERIOD_NS, np.array([1.6, 61.4]), r, None, v, **kw)
    assert res.restarted and res.tentative.n_fixes == 1
    np.testing.assert_array_equal(res.tentative.mean, [1.6, 61.4, 0.0, 0.0])
    # NIS of a 121.4 m jump against S = 2 R + dt^2 V (+ process noise) and the 2-dof bound
    s = 2 * r + 0.01 * v
    assert res.nis is not None and math.isclose(res.nis, 121.4**2 / s[1, 1], rel_tol=1e-4)
    assert math.isclose(res.threshold, chi2.ppf(0.99, 2), rel_tol=1e-12) and res.nis_dof == 2


# ---------------------------------------------------------------------------- tracker: start
def test_endfire_and_weak_fixes_do_not_start_the_track() -> None:
    tracker = Tracker(CFG, TrackerParams(**INIT))  # type: ignore[arg-type]
    inputs = [_paths(_truth(0), 0, az=np.pi / 2),  # endfire: information form
              _paths(_truth(1), 1, gain_scale=0.01)]  # SNR -40 dB: std ~ 100x larger
    inputs += [_paths(_truth(k), k) for k in range(2, 8)]
    steps = _run(tracker, inputs)
    assert steps[0].track is None and steps[0].eeclb is not None and steps[0].eeclb.information_form
    assert "not observable" in steps[0].skipped_reason and "information form" in steps[0].skipped_reason
    assert steps[1].track is None and steps[1].fix is not None
    std1 = I.largest_std_m(np.array(steps[1].fix.covariance_m2))
    assert std1 > 5.0 and f"largest std {std1:.3g} m > init_max_std_m=5 m" in steps[1].skipped_reason
    assert [s.init_fixes for s in steps[:5]] == [0, 0, 1, 2, 0]
    assert "1 of 3 consistent fixes" in steps[2].skipped_reason and "2 of 3" in steps[3].skipped_reason
    assert steps[4].track is not None and steps[4].update_form == "first-fix" and steps[4].updated
    assert steps[4].nis is not None and steps[4].nis_dof == 2
    assert all(s.track is not None and s.updated for s in steps[4:])


def test_a_start_after_endfire_is_within_the_start_covariance_of_the_truth() -> None:
    # Fixes with errors drawn from their R_k (the paths of truth + chol(R) n): the start state
    # is the tentative filter's posterior, P_pos <= R_k of the last fix, errors consistent.
    rng = np.random.default_rng(2026)
    r_true = {}
    nees, worst = [], 0.0
    n_trials = 150
    for trial in range(n_trials):
        tracker = Tracker(CFG, TrackerParams(**INIT))  # type: ignore[arg-type]
        steps: list[TrackStep] = [tracker.step(PERIOD_NS, *_paths(_truth(0), 0, az=np.pi / 2))]
        k = 1
        while steps[-1].track is None and k < 12:
            pos = _truth(k)
            if k not in r_true:
                dl, ul = _paths(pos, k)
                r_true[k] = E.eeclb_detail(dl, ul, 0, 0, pos, CFG, mode="nlos").covariance_m2
            z = pos + np.append(np.linalg.cholesky(r_true[k]) @ rng.standard_normal(2), 0.0)
            steps.append(tracker.step((k + 1) * PERIOD_NS, *_paths(z, k)))
            k += 1
        start = steps[-1]
        assert start.track is not None and start.update_form == "first-fix", (trial, start.skipped_reason)
        m, p = start.track.state, start.track.covariance
        truth = np.array([*_truth(k - 1)[:2], 0.0, SPEED_MPS])
        e = m - truth
        nees.append(float(e @ np.linalg.solve(p, e)))
        assert start.fix is not None
        # posterior position no worse than the last fix alone (Loewner order, rounding aside)
        assert np.linalg.eigvalsh(np.array(start.fix.covariance_m2) - p[:2, :2])[0] > -1e-12
        lam, vec = np.linalg.eigh(p[:2, :2])
        worst = max(worst, float(np.max(np.abs(vec.T @ e[:2]) / np.sqrt(lam))))
    # 4-dof NEES averaged over the trials: E = 4, std of the mean sqrt(8 / n) = 0.23
    assert 4.0 - 3 * math.sqrt(8 / n_trials) < np.mean(nees) < 4.0 + 3 * math.sqrt(8 / n_trials), np.mean(nees)
    assert worst < 5.0  # every start within 5 sigma of its covariance along each principal axis


def test_isolated_mirrored_fixes_never_start_a_track() -> None:
    pattern = "MGGMGGG"  # M: mirrored (+-u_x alias) fix, G: good fix
    inputs = [_paths(_mirror(_truth(k)) if c == "M" else _truth(k), k) for k, c in enumerate(pattern)]
    steps = _run(Tracker(CFG, TrackerParams(**INIT)), inputs)  # type: ignore[arg-type]
    assert [s.init_fixes for s in steps[:-1]] == [1, 1, 2, 1, 1, 2]
    assert "inconsistent with the tentative track" in steps[1].skipped_reason
    assert "inconsistent" in steps[3].skipped_reason and "restarted from this fix" in steps[3].skipped_reason
    assert all(s.track is None for s in steps[:-1])
    last = steps[-1]
    assert last.track is not None and last.update_form == "first-fix"
    # noise-free fixes; the zero-mean velocity prior (20 m/s std) pulls the start by ~2 mm
    assert np.hypot(*(last.track.state[:2] - _truth(6)[:2])) < 1e-2
    # velocity from the three fixes, shrunk by the zero-mean prior: far inside its own std
    dv = last.track.state[2:] - [0.0, SPEED_MPS]
    assert np.all(np.abs(dv) < 0.1 * np.sqrt(np.diag(last.track.covariance)[2:])), dv
    # the plain first-fix start (initiation off) takes the mirrored fix: 2 |y| = 80 m off
    plain = _run(Tracker(CFG, TrackerParams(prior="first-fix", identification="gated",
                                             covariance_mode="eeclb-nlos")), inputs[:1])
    assert plain[0].track is not None
    assert math.isclose(np.hypot(*(plain[0].track.state[:2] - _truth(0)[:2])), 2 * abs(Y0_M), rel_tol=1e-6)


def test_one_observable_fix_suffices_with_init_confirm_fixes_1() -> None:
    prm = dict(INIT, init_confirm_fixes=1)
    inputs = [_paths(_truth(0), 0, az=np.pi / 2), _paths(_truth(1), 1)]
    steps = _run(Tracker(CFG, TrackerParams(**prm)), inputs)  # type: ignore[arg-type]
    assert steps[0].track is None and steps[1].update_form == "first-fix"
    # the same state as the plain first-fix start from that fix: [z, 0, 0], diag(R_k, V)
    assert steps[1].fix is not None and steps[1].track is not None
    np.testing.assert_array_equal(steps[1].track.state, [*steps[1].fix.position_m[:2], 0.0, 0.0])
    np.testing.assert_array_equal(steps[1].track.covariance[:2, :2], steps[1].fix.covariance_m2)
    np.testing.assert_array_equal(steps[1].track.covariance[2:, 2:], 400.0 * np.eye(2))


def test_fixed_covariance_above_the_bound_never_starts() -> None:
    prm = TrackerParams(prior="first-fix", covariance_mode="fixed", fixed_covariance_m2=np.diag([36.0, 1.0]),
                        init_max_std_m=5.0)
    steps = _run(Tracker(CFG, prm), [_paths(_truth(k), k) for k in range(3)])
    assert all(s.track is None and "largest std 6 m > init_max_std_m=5 m" in s.skipped_reason for s in steps)


# ---------------------------------------------------------------------------- re-initialisation
def _converged(reinit: int) -> Tracker:
    prm = TrackerParams(**dict(INIT, prior="parameters", prior_mean=[1.6, Y0_M, 0.0, SPEED_MPS],
                               prior_covariance=np.diag([0.1, 0.1, 0.01, 0.01]), prior_stamp_ns=PERIOD_NS,
                               reinit_after_misses=reinit))  # type: ignore[arg-type]
    tracker = Tracker(CFG, prm)
    steps = _run(tracker, [_paths(_truth(k), k) for k in range(1, 6)], k0=1)
    assert all(s.updated for s in steps)
    return tracker


def _off(k: int) -> tuple[PathSet, PathSet]:
    """A fix 30 m off the track (a lost lock seen from the track): no pair in the gate."""
    return _paths(_truth(k) + np.array([0.0, 30.0, 0.0]), k)


@pytest.mark.parametrize("n_miss", [1, 4])
def test_lost_gate_drops_the_track_after_exactly_reinit_after_misses_and_reconverges(n_miss: int) -> None:
    tracker = _converged(n_miss)
    k0 = 6
    off = _run(tracker, [_off(k) for k in range(k0, k0 + n_miss)], k0=k0)
    assert [s.consecutive_misses for s in off] == list(range(1, n_miss + 1))
    assert [s.reinitialised for s in off] == [False] * (n_miss - 1) + [True]
    assert all(not s.identification.found and "no pair in gate" in s.skipped_reason for s in off[:-1])
    assert all(s.track is not None and not s.track.updated for s in off[:-1])  # predictions
    drop = off[-1]
    assert drop.track is None and tracker.state is None
    assert f"track dropped after {n_miss} consecutive exchanges" in drop.skipped_reason
    assert f"reinit_after_misses={n_miss}" in drop.skipped_reason
    k1 = k0 + n_miss
    back = _run(tracker, [_paths(_truth(k), k) for k in range(k1, k1 + 6)], k0=k1)
    assert [s.track is None for s in back[:3]] == [True, True, False]  # 3 consistent fixes
    assert "re-initialising" in back[0].skipped_reason and back[2].update_form == "first-fix"
    assert all(s.updated and s.consecutive_misses == 0 for s in back[2:])
    assert np.hypot(*(back[-1].track.state[:2] - _truth(k1 + 5)[:2])) < 0.1  # type: ignore[union-attr]


def test_no_reinitialisation_when_off_and_missing_links_do_not_count() -> None:
    tracker = _converged(0)
    steps = _run(tracker, [_off(k) for k in range(6, 26)], k0=6)
    assert not any(s.reinitialised for s in steps) and all(s.track is not None for s in steps)
    assert steps[-1].consecutive_misses == 20
    tracker = _converged(3)
    steps = _run(tracker, [_off(6), _off(7), (None, None), _off(9)], k0=6)
    assert [s.consecutive_misses for s in steps] == [1, 2, 2, 3] and steps[-1].reinitialised


def test_a_track_started_on_consecutive_aliases_is_dropped_and_restarted_on_the_truth() -> None:
    # The limit of the confirmation: three consecutive, mutually consistent mirrored fixes DO
    # start a track (on the mirror, moving the other way); the true fixes are then outside the
    # gate and re-initialisation starts the track again on the truth.
    prm = TrackerParams(**dict(INIT, reinit_after_misses=3))  # type: ignore[arg-type]
    tracker = Tracker(CFG, prm)
    inputs = [_paths(_mirror(_truth(k)), k) for k in range(3)] + [_paths(_truth(k), k) for k in range(3, 12)]
    steps = _run(tracker, inputs)
    assert steps[2].track is not None
    assert abs(steps[2].track.state[1] + _truth(2)[1]) < 1e-2  # on the mirror
    assert steps[2].track.state[3] < 0.0
    assert [s.consecutive_misses for s in steps[3:6]] == [1, 2, 3] and steps[5].reinitialised
    assert steps[8].update_form == "first-fix" and steps[8].track is not None
    assert all(np.hypot(*(s.track.state[:2] - _truth(k)[:2])) < 1e-2  # type: ignore[union-attr]
               for k, s in enumerate(steps) if k >= 8)


def test_initiation_and_reinitialisation_are_bit_identical() -> None:
    pattern = "MGGMGGGOOOOGGGG"  # O: off by 30 m (lost lock)
    prm = TrackerParams(**dict(INIT, reinit_after_misses=3))  # type: ignore[arg-type]

    def make(k: int, c: str) -> tuple[PathSet, PathSet]:
        if c == "M":
            return _paths(_mirror(_truth(k)), k)
        return _off(k) if c == "O" else _paths(_truth(k), k)

    inputs = [make(k, c) for k, c in enumerate(pattern)]
    a = _run(Tracker(CFG, prm), inputs)
    b = _run(Tracker(CFG, prm), inputs)
    assert any(s.reinitialised for s in a)
    for sa, sb in zip(a, b, strict=True):
        assert sa.track == sb.track and sa.fix == sb.fix
        assert (sa.skipped_reason, sa.nis, sa.init_fixes, sa.consecutive_misses, sa.reinitialised) == (
            sb.skipped_reason, sb.nis, sb.init_fixes, sb.consecutive_misses, sb.reinitialised)
