"""OFDM round-trip observations of both links (docs/conventions.md, "Propagation and signals").

Per exchange k at the CRU position x_k (trajectory) the ray tracer gives paths i with
length L_i, isotropic complex amplitude g_i and directions. Both links share the geometry
(reciprocity); the CRU clock bias b_k enters with opposite signs:

    tau_DL,i = L_i / c + b_k,         tau_UL,i = L_i / c - b_k - delta,
    delta = clock_drift_ppm 1e-6 reply_time_s   (the CRU clock's drift between receiving the
                                                 DL pilot and sending the UL reply; default 0)
    rho_i = sqrt(P_T / S) g_i sqrt(G_RSU(az_i, el_i) G_CRU)   [sqrt(W)]

with (az_i, el_i) the path's direction at the RSU in the array frame (the DL departure =
the UL arrival direction, docs/conventions.md, "Frames and geometry") and G_CRU the CRU element gain towards the path's
arrival direction (boresight along the CRU's horizontal heading; 1 for "iso").
Observations: Y_l = mu_l(paths) + W_l with W_l ~ CN(0, sigma^2 I), sigma^2 = N0 df NF / N_sym
(SystemConfig.noise_variance_w); mu_l from v2x_msgs_py.core.model.mu.

Clock model (defaults, chosen for an unsynchronised sidelink UE that has acquired the RSU's
timing to within a cyclic prefix): b_0 ~ N(0, (100 ns)^2), b_k = b_{k-1} + N(0, (1 ns)^2),
i.e. a random walk of 1 ns per 100 ms exchange (a residual frequency error of order 0.01
ppm). Delays can therefore be negative; the delay response is periodic in 1 / df, so a
consumer should read delays in (-1 / (2 df), 1 / (2 df)].

Randomness: the noise of exchange k comes from np.random.default_rng([seed, 1, k]) and the
clock walk from np.random.default_rng([seed, 2]) (drawn whole at construction), so
exchange(k) is bit-identical whatever the call order and whichever process calls it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.core.geometry import azel_from_local, rotation_matrix
from v2x_msgs_py.core.model import mu
from v2x_msgs_py.types import ChannelObservation, GroundTruth, Link, PathSet

from ..errors import ChannelSimError
from .antenna import gain_lin
from .raytrace import RayPath, trace
from .scene import Scene
from .trajectory import Trajectory

STREAM_NOISE = 1
STREAM_CLOCK = 2

DEFAULT_START_STAMP_NS = 0
DEFAULT_CLOCK_BIAS_STD_S = 100e-9
DEFAULT_CLOCK_BIAS_WALK_STD_S = 1e-9
DEFAULT_REPLY_TIME_S = 1e-3
DEFAULT_CLOCK_DRIFT_PPM = 0.0


@dataclass(frozen=True, eq=False)
class Exchange:
    """Everything one RTT exchange produces: the truth, both observations, the true paths."""

    truth: GroundTruth
    dl: ChannelObservation
    ul: ChannelObservation
    dl_paths: PathSet
    ul_paths: PathSet
    #: Noise-free (DL, UL) SNR per entry [dB], as :meth:`RunSimulator.snr_db` (from the same mu).
    snr_db: tuple[float, float] = (math.nan, math.nan)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Exchange):
            return NotImplemented
        return (self.truth, self.dl, self.ul, self.dl_paths, self.ul_paths) == (
            other.truth, other.dl, other.ul, other.dl_paths, other.ul_paths,
        )  # fmt: skip

    __hash__ = None  # type: ignore[assignment]


def trace_trajectory(scene: Scene, *, max_order: int = 2) -> list[list[RayPath]]:
    """Paths from the RSU reference point to every trajectory position (deterministic, so a
    Monte Carlo study traces once and reuses the result via RunSimulator(traced=...))."""
    traj = scene.build_trajectory()
    tx = scene.rsu_position
    return [trace(scene, tx, traj.positions_m[k], max_order=max_order) for k in range(traj.n_exchanges)]


def path_sets(
    scene: Scene,
    paths: list[RayPath],
    stamp_ns: int,
    *,
    clock_bias_s: float = 0.0,
    drift_s: float = 0.0,
    cru_rotation: npt.NDArray[np.float64] | None = None,
) -> tuple[PathSet, PathSet]:
    """(DL, UL) channel parameters of traced paths in the estimator's convention (module doc):
    tau_DL = L / c + b, tau_UL = L / c - b - delta, the UL (= DL departure) direction in the
    array frame, rho with both antenna gains; ``cru_rotation`` is the CRU's frame (default:
    heading +y, the identity)."""
    if not paths:
        return PathSet.empty(Link.DL, stamp_ns), PathSet.empty(Link.UL, stamp_ns)
    length = np.array([p.length_m for p in paths])
    g = np.array([p.gain for p in paths], dtype=np.complex128)
    dep = np.array([p.departure_dir for p in paths])
    arr = np.array([p.arrival_dir for p in paths])
    az, el = azel_from_local(dep @ scene.rotation)  # rows: R^T d
    g_rsu = gain_lin(scene.rsu_pattern, az, el)
    az_c, el_c = azel_from_local(arr @ (np.eye(3) if cru_rotation is None else cru_rotation))
    g_cru = gain_lin(scene.cru_pattern, az_c, el_c)
    rho = math.sqrt(scene.system.tx_power_per_subcarrier_w) * g * np.sqrt(g_rsu * g_cru)
    tof = length / SPEED_OF_LIGHT_MPS
    zeros = np.zeros_like(tof)
    dl = PathSet(Link.DL, stamp_ns, tof + clock_bias_s, zeros, zeros, rho)
    ul = PathSet(Link.UL, stamp_ns, tof - clock_bias_s - drift_s, az, el, rho)
    return dl, ul


def _check_nonneg(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ChannelSimError(f"{name}={value!r} must be a finite number >= 0")
    return float(value)


class RunSimulator:
    """One Monte Carlo run over the scene's trajectory (module doc for the model)."""

    def __init__(
        self,
        scene: Scene,
        *,
        seed: int,
        traced: list[list[RayPath]] | None = None,
        start_stamp_ns: int = DEFAULT_START_STAMP_NS,
        clock_bias_std_s: float = DEFAULT_CLOCK_BIAS_STD_S,
        clock_bias_walk_std_s: float = DEFAULT_CLOCK_BIAS_WALK_STD_S,
        reply_time_s: float = DEFAULT_REPLY_TIME_S,
        clock_drift_ppm: float = DEFAULT_CLOCK_DRIFT_PPM,
        max_order: int = 2,
    ) -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ChannelSimError(f"seed={seed!r} must be an int >= 0")
        if isinstance(start_stamp_ns, bool) or not isinstance(start_stamp_ns, (int, np.integer)) or start_stamp_ns < 0:
            raise ChannelSimError(f"start_stamp_ns={start_stamp_ns!r} must be an int >= 0 [ns]")
        self.scene = scene
        self.cfg = scene.system
        self.seed = int(seed)
        self.start_stamp_ns = int(start_stamp_ns)
        self.clock_bias_std_s = _check_nonneg("clock_bias_std_s", clock_bias_std_s)
        self.clock_bias_walk_std_s = _check_nonneg("clock_bias_walk_std_s", clock_bias_walk_std_s)
        self.reply_time_s = _check_nonneg("reply_time_s", reply_time_s)
        if not math.isfinite(clock_drift_ppm):
            raise ChannelSimError(f"clock_drift_ppm={clock_drift_ppm!r} must be finite")
        self.clock_drift_ppm = float(clock_drift_ppm)
        self.trajectory: Trajectory = scene.build_trajectory()
        n = self.trajectory.n_exchanges
        self.traced = trace_trajectory(scene, max_order=max_order) if traced is None else list(traced)
        if len(self.traced) != n:
            raise ChannelSimError(f"traced has {len(self.traced)} entries, the trajectory {n} exchanges")
        clock_rng = np.random.default_rng([self.seed, STREAM_CLOCK])
        b0 = clock_rng.normal(0.0, self.clock_bias_std_s)
        steps = clock_rng.normal(0.0, self.clock_bias_walk_std_s, size=n - 1)
        self._bias_s = np.concatenate([[b0], b0 + np.cumsum(steps)])

    @property
    def n_exchanges(self) -> int:
        return self.trajectory.n_exchanges

    def _check_k(self, k: int) -> int:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < self.n_exchanges:
            raise IndexError(f"exchange index k={k!r} outside 0..{self.n_exchanges - 1}")
        return int(k)

    def stamp_ns(self, k: int) -> int:
        """start_stamp_ns + the trajectory's offset (k * 100 ms) [ns]."""
        return self.start_stamp_ns + self.trajectory.stamp_offset_ns(self._check_k(k))

    def clock_bias_s(self, k: int) -> float:
        """b_k [s] (module doc)."""
        return float(self._bias_s[self._check_k(k)])

    def truth(self, k: int) -> GroundTruth:
        k = self._check_k(k)
        return GroundTruth(
            self.stamp_ns(k), self.trajectory.positions_m[k], self.trajectory.velocities_mps[k], k, self.clock_bias_s(k)
        )

    def _cru_rotation(self, k: int) -> npt.NDArray[np.float64]:
        v = self.trajectory.velocities_mps[k]
        heading = math.atan2(v[1], v[0]) if math.hypot(v[0], v[1]) > 0 else math.pi / 2
        return rotation_matrix(0.0, 0.0, heading - math.pi / 2)

    def true_paths(self, k: int) -> tuple[PathSet, PathSet]:
        """(DL, UL) true channel parameters in the estimator's convention (module doc)."""
        k = self._check_k(k)
        drift_s = self.clock_drift_ppm * 1e-6 * self.reply_time_s
        return path_sets(
            self.scene, self.traced[k], self.stamp_ns(k), clock_bias_s=self.clock_bias_s(k), drift_s=drift_s,
            cru_rotation=self._cru_rotation(k),
        )  # fmt: skip

    def snr_db(self, k: int) -> tuple[float, float]:
        """Noise-free (DL, UL) SNR per entry [dB]: mean |mu|^2 / sigma^2 over the entries."""
        dl, ul = self.true_paths(k)
        out = []
        for ps, link in ((dl, Link.DL), (ul, Link.UL)):
            out.append(self._snr_db(mu(ps.delay_s, ps.azimuth_rad, ps.elevation_rad, ps.gain, self.cfg, link)))
        return out[0], out[1]

    def _snr_db(self, m: npt.NDArray[np.complex128]) -> float:
        p = float(np.mean(np.abs(m) ** 2)) / self.cfg.noise_variance_w
        return 10.0 * math.log10(p) if p > 0 else -math.inf

    def exchange(self, k: int) -> Exchange:
        """Truth, both noisy observations and the true paths of exchange k."""
        k = self._check_k(k)
        dl_paths, ul_paths = self.true_paths(k)
        stamp = self.stamp_ns(k)
        rng = np.random.default_rng([self.seed, STREAM_NOISE, k])
        sigma = math.sqrt(self.cfg.noise_variance_w / 2.0)
        obs = []
        snr = []
        for ps, link in ((dl_paths, Link.DL), (ul_paths, Link.UL)):
            m = mu(ps.delay_s, ps.azimuth_rad, ps.elevation_rad, ps.gain, self.cfg, link)
            snr.append(self._snr_db(m))
            noise = rng.standard_normal(m.shape) + 1j * rng.standard_normal(m.shape)
            obs.append(ChannelObservation(link, stamp, m + sigma * noise, k))
        return Exchange(self.truth(k), obs[0], obs[1], dl_paths, ul_paths, (snr[0], snr[1]))
