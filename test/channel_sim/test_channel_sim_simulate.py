"""OFDM round-trip observations: noise variance, link budget, reciprocity, bias signs,
determinism (docs/conventions.md, "Propagation and signals")."""

from __future__ import annotations

import math

import numpy as np
import pytest
from v2x_channel_sim.core.antenna import tr38901_gain_db
from v2x_channel_sim.core.raytrace import trace
from v2x_channel_sim.core.scene import default_scene
from v2x_channel_sim.core.simulate import RunSimulator, trace_trajectory
from v2x_channel_sim.errors import ChannelSimError
from v2x_msgs_py.core.geometry import los_channel_parameters
from v2x_msgs_py.core.model import mu
from v2x_msgs_py.types import Link

SCENE = default_scene()
TRACED = trace_trajectory(SCENE)


def _sim(seed: int = 7, **kw: float) -> RunSimulator:
    return RunSimulator(SCENE, seed=seed, traced=TRACED, **kw)  # type: ignore[arg-type]


def test_trace_trajectory_matches_trace() -> None:
    traj = SCENE.build_trajectory()
    assert len(TRACED) == 101
    for k in (0, 37, 100):
        ref = trace(SCENE, SCENE.rsu_position, traj.positions_m[k])
        assert [p.length_m for p in TRACED[k]] == [p.length_m for p in ref]


def test_noise_variance_matches_n0_df_nf_over_nsym() -> None:
    sim = _sim()
    sigma2 = (10 ** ((-174.0 - 30) / 10)) * 60e3 * 10 ** (8 / 10) / 12  # N0 df NF / N_sym [W]
    assert sim.cfg.noise_variance_w == pytest.approx(sigma2, rel=1e-12)
    resid = []
    for k in range(0, 101, 2):
        ex = sim.exchange(k)
        for obs, ps, link in ((ex.dl, ex.dl_paths, Link.DL), (ex.ul, ex.ul_paths, Link.UL)):
            m = mu(ps.delay_s, ps.azimuth_rad, ps.elevation_rad, ps.gain, sim.cfg, link)
            resid.append((obs.data - m).ravel())
    r = np.concatenate(resid)
    assert np.mean(np.abs(r) ** 2) == pytest.approx(sigma2, rel=0.02)
    # circular: real and imaginary parts each carry half the variance, uncorrelated
    assert np.var(r.real) == pytest.approx(sigma2 / 2, rel=0.02)
    assert abs(np.mean(r.real * r.imag)) < 0.02 * sigma2


@pytest.mark.parametrize("k", [0, 50, 100])
def test_los_gain_and_snr_match_the_link_budget(k: int) -> None:
    sim = _sim()
    dl, ul = sim.true_paths(k)
    pos = sim.truth(k).position_m
    dist = float(np.linalg.norm(pos - SCENE.rsu_position))
    los = int(np.argmin(dl.delay_s))
    # link budget in dB: P_T/S + free space + RSU element gain at the LoS angles, CRU 0 dBi
    _, _, az, el = los_channel_parameters(pos, SCENE.rsu_position, SCENE.rotation, 0.0)
    lam = 299_792_458.0 / 5.9e9
    p_rx_dbm = 10.0 - 10 * math.log10(288) + 20 * math.log10(lam / (4 * math.pi * dist)) + tr38901_gain_db(az, el)
    noise_dbm = -174.0 + 10 * math.log10(60e3) + 8.0 - 10 * math.log10(12)
    snr_los_db = p_rx_dbm - noise_dbm
    assert 10 * math.log10(abs(dl.gain[los]) ** 2 / sim.cfg.noise_variance_w) == pytest.approx(snr_los_db, abs=1e-9)
    assert ul.azimuth_rad[los] == pytest.approx(az, abs=1e-12) and ul.elevation_rad[los] == pytest.approx(el, abs=1e-12)
    # empirical SNR of the observations (E|Y|^2 = |mu|^2 + sigma^2), per link, vs the noise-free figure
    snr_dl, snr_ul = sim.snr_db(k)
    assert sim.exchange(k).snr_db == (snr_dl, snr_ul)  # the exchange carries the same numbers
    for link, snr in ((0, snr_dl), (1, snr_ul)):
        pw = []
        for seed in range(30):
            ex = RunSimulator(SCENE, seed=seed, traced=TRACED).exchange(k)
            obs = ex.dl if link == 0 else ex.ul
            pw.append(np.mean(np.abs(obs.data) ** 2))
        measured = 10 * math.log10(np.mean(pw) / sim.cfg.noise_variance_w - 1.0)
        assert measured == pytest.approx(snr, abs=0.1)
    # at 8.6 m the free-space SNR is about 48 dB (docs/conventions.md, "Measured facts"); minus the element's -10 dBi
    if k == 50:
        assert 36.0 < snr_los_db < 40.0


def test_reciprocity_and_bias_signs() -> None:
    sim = _sim(clock_bias_std_s=200e-9)
    c = 299_792_458.0
    for k in (3, 60, 99):
        dl, ul = sim.true_paths(k)
        b = sim.clock_bias_s(k)
        assert b == sim.truth(k).clock_bias_s
        lengths = np.array([p.length_m for p in TRACED[k]])
        np.testing.assert_allclose(dl.delay_s, lengths / c + b, rtol=0, atol=1e-18)
        np.testing.assert_allclose(ul.delay_s, lengths / c - b, rtol=0, atol=1e-18)
        # RTT of the same path: bias cancels, range = L
        np.testing.assert_allclose(c * (dl.delay_s + ul.delay_s) / 2, lengths, rtol=1e-12)
        np.testing.assert_array_equal(dl.gain, ul.gain)  # reciprocal channel
        assert np.all(dl.azimuth_rad == 0.0) and np.all(dl.elevation_rad == 0.0)


def test_drift_over_reply_time() -> None:
    c = 299_792_458.0
    a = _sim(clock_drift_ppm=0.0)
    b = _sim(clock_drift_ppm=2.0, reply_time_s=5e-3)
    dl_a, ul_a = a.true_paths(10)
    dl_b, ul_b = b.true_paths(10)
    np.testing.assert_array_equal(dl_a.delay_s, dl_b.delay_s)
    np.testing.assert_allclose(ul_a.delay_s - ul_b.delay_s, 2e-6 * 5e-3, rtol=1e-6)
    assert c * (dl_b.delay_s[0] + ul_b.delay_s[0]) / 2 == pytest.approx(TRACED[10][0].length_m - c * 1e-8 / 2)


def test_clock_bias_random_walk_statistics() -> None:
    b0 = np.array([RunSimulator(SCENE, seed=s, traced=TRACED).clock_bias_s(0) for s in range(400)])
    assert np.std(b0) == pytest.approx(100e-9, rel=0.15)
    sim = _sim(clock_bias_walk_std_s=3e-9)
    steps = np.diff([sim.clock_bias_s(k) for k in range(101)])
    assert np.std(steps) == pytest.approx(3e-9, rel=0.25)
    frozen = _sim(clock_bias_walk_std_s=0.0)
    assert len({frozen.clock_bias_s(k) for k in range(101)}) == 1


def test_exchange_is_bit_identical_whatever_the_order() -> None:
    a, b = _sim(seed=11), _sim(seed=11)
    forward = [a.exchange(k) for k in range(0, 101, 10)]
    backward = [b.exchange(k) for k in reversed(range(0, 101, 10))][::-1]
    assert forward == backward
    c = RunSimulator(SCENE, seed=11)  # traces itself
    assert c.exchange(40) == forward[4]
    assert _sim(seed=12).exchange(40).ul != forward[4].ul


def test_stamps_and_truth() -> None:
    sim = _sim(start_stamp_ns=1_000_000_000)
    assert sim.n_exchanges == 101
    ex = sim.exchange(5)
    assert ex.truth.stamp_ns == ex.dl.stamp_ns == ex.ul.stamp_ns == ex.dl_paths.stamp_ns == 1_500_000_000
    assert ex.dl.exchange_index == ex.ul.exchange_index == ex.truth.exchange_index == 5
    np.testing.assert_allclose(ex.truth.position_m, [1.6, -63.0, 1.5], atol=1e-12)
    assert ex.ul.data.shape == (2, 4, 288) and ex.dl.data.shape == (1, 1, 288)


def test_bad_arguments() -> None:
    with pytest.raises(ChannelSimError, match="seed=-1"):
        RunSimulator(SCENE, seed=-1, traced=TRACED)
    with pytest.raises(ChannelSimError, match="clock_bias_std_s=-1"):
        RunSimulator(SCENE, seed=0, traced=TRACED, clock_bias_std_s=-1e-9)
    with pytest.raises(ChannelSimError, match="traced has 3 entries"):
        RunSimulator(SCENE, seed=0, traced=TRACED[:3])
    with pytest.raises(IndexError, match="k=101"):
        _sim().exchange(101)
