"""Which DL estimate gives the better round-trip range: the joint fit or the DL alone
(docs/estimator.md, "Joint DL", "The range test").

The tracker takes the range of the earliest pair, r = c (tau_DL + tau_UL) / 2 (LoS first). With
delta_U the UL's LoS delay error:

- DL alone: r_P - r = c (delta_U + delta_P) / 2, delta_P its LoS delay error, so
  MSE_P = c^2 / 4 (v_U + b^2 + v_P): b the bias of a one-path DL fit that merges the ground bounce
  (when the DL has one path in its LoS delay cell; 0 when it resolved more), v_P the plain LoS
  delay's bound with the other DL paths unknown;
- joint: tau_DL = tau_UL,0 + s carries the UL's error into the DL, r_J - r = c (2 delta_U +
  delta_s) / 2, so MSE_J = c^2 / 4 (4 v_U + v_s), v_s the one-path DL delay bound (s takes the
  DL's whole energy).

The joint fit is kept when MSE_J < MSE_P, i.e. 3 v_U + v_s < b^2 + v_P.

v_U is the UL LoS delay's bound with every other UL path unknown, the larger of two: at the
estimated paths, and with the in-cell path nearest the LoS's ground image (the image method,
v2x_estimator.core.glrt.ground_image) moved onto that image. The template is no better than
either picture of the UL. At the array's endfire lane ends the UL splits the merged LoS + bounce
into two components 0.03-0.3 cells apart whose split is degenerate: the bound at the estimated
split said 0.06-0.14 m where the joint range's RMS error was 0.6-1.0 m, while the bound at the
geometric bounce (0.035 cells, the same vertical beam) is metres or infinite; where the estimated
split is the worse determined (a partner far from the image that the UL cannot tell from the
LoS), the bound at the estimates is the larger. Near the RSU the estimated partner is the bounce
and the two bounds agree. b is the one-path pseudo-true offset of the LoS
and that bounce (the partner's gain), argmax_t |d(t)^H (rho_0 d(tau_0) + rho_b d(tau_b))|^2 - tau_0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar
from v2x_msgs_py.core import model
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS
from v2x_msgs_py.types import Link, PathSet, SystemConfig

from .glrt import GroundModel, ground_image
from .separable import Geometry, from_azel, to_azel


@dataclass(frozen=True)
class RangeTest:
    """Predicted RTT-range MSE of the joint fit and of the DL alone [m^2] and their parts:
    ul_delay_std_m (c sqrt(v_U), the larger of ul_image_std_m, the bound with the partner at the
    ground image, and ul_estimate_std_m, the bound at the estimated paths), merge_bias_m (c b / 2),
    plain_delay_std_m (c sqrt(v_P) / 2)."""

    joint_mse_m2: float
    plain_mse_m2: float
    ul_delay_std_m: float
    merge_bias_m: float
    plain_delay_std_m: float
    ul_image_std_m: float
    ul_estimate_std_m: float

    @property
    def keep_joint(self) -> bool:
        return self.joint_mse_m2 < self.plain_mse_m2

    def summary(self) -> str:
        return (f"RTT range RMS joint {math.sqrt(self.joint_mse_m2):.3g} m vs DL alone "
                f"{math.sqrt(self.plain_mse_m2):.3g} m (UL LoS delay {self.ul_delay_std_m:.3g} m, "
                f"merge bias {self.merge_bias_m:.3g} m)")


def merge_bias_s(tau0_s: float, gain0: complex, tau_b_s: float, gain_b: complex, cfg: SystemConfig) -> float:
    """One-path pseudo-true delay offset of two DL paths [s] (module docstring), searched within
    half a delay cell 1/W of tau0."""
    m = np.array([gain0, gain_b]) @ model.delay_response([tau0_s, tau_b_s], cfg)
    half = 0.5 / cfg.bandwidth_hz

    def neg_power(t: float) -> float:
        return -float(abs(np.vdot(model.delay_response(t, cfg)[0], m)) ** 2)

    res = minimize_scalar(neg_power, bounds=(tau0_s - half, tau0_s + half), method="bounded",
                          options={"xatol": 1e-6 / cfg.bandwidth_hz})
    return float(res.x) - tau0_s


def range_test(ul: PathSet, plain_dl: PathSet, cfg: SystemConfig, noise_variance_w: float,
               ground: GroundModel) -> RangeTest | None:
    """The test of the module docstring for the earliest UL and DL paths; None when either set
    is empty (nothing to compare)."""
    if len(ul) == 0 or len(plain_dl) == 0:
        return None
    geom = Geometry.from_config(cfg, Link.UL)
    theta = from_azel(ul.delay_s, ul.azimuth_rad, ul.elevation_rad, geom)  # (tau, u_x, u_z) per path
    i0 = int(np.argmin(ul.delay_s))
    cell = model.resolution_cell(ul, i0, cfg)
    image = ground_image(theta[i0], ground)
    sub, bias_s = ul, 0.0
    if image is not None and cell.shape[0] > 1:
        others = theta[cell[1:]]
        dist = np.hypot((others[:, 0] - image[0]) * cfg.bandwidth_hz,
                        np.hypot((others[:, 1] - image[1]) * cfg.n_x / 2.0, (others[:, 2] - image[2]) * cfg.n_z / 2.0))
        jb = int(cell[1:][int(np.argmin(dist))])
        tau_b, az_b, el_b = to_azel(image[None, :], geom)
        tau, az, el = (np.array(a, dtype=np.float64) for a in (ul.delay_s, ul.azimuth_rad, ul.elevation_rad))
        tau[jb], az[jb], el[jb] = tau_b[0], az_b[0], el_b[0]
        sub = PathSet(Link.UL, ul.stamp_ns, tau, az, el, ul.gain)
        if int(np.sum(np.abs(plain_dl.delay_s - np.min(plain_dl.delay_s)) < 1.0 / cfg.bandwidth_hz)) == 1:
            bias_s = merge_bias_s(float(ul.delay_s[i0]), complex(ul.gain[i0]), float(image[0]), complex(ul.gain[jb]),
                                  cfg)
    v_image = model.delay_variance_s2(sub, i0, cfg, noise_variance_w)
    v_estimate = v_image if sub is ul else model.delay_variance_s2(ul, i0, cfg, noise_variance_w)
    v_u = max(v_image, v_estimate)
    j0 = int(np.argmin(plain_dl.delay_s))
    v_s = 1.0 / float(model.single_path_information(float(plain_dl.delay_s[j0]), 0.0, 0.0, complex(plain_dl.gain[j0]),
                                                     cfg, Link.DL, noise_variance_w)[0, 0])
    v_p = model.delay_variance_s2(plain_dl, j0, cfg, noise_variance_w)
    c2 = SPEED_OF_LIGHT_MPS ** 2 / 4.0
    return RangeTest(
        joint_mse_m2=c2 * (4.0 * v_u + v_s),
        plain_mse_m2=c2 * (v_u + bias_s * bias_s + v_p),
        ul_delay_std_m=SPEED_OF_LIGHT_MPS * math.sqrt(v_u),
        merge_bias_m=SPEED_OF_LIGHT_MPS * abs(bias_s) / 2.0,
        plain_delay_std_m=SPEED_OF_LIGHT_MPS * math.sqrt(v_p) / 2.0,
        ul_image_std_m=SPEED_OF_LIGHT_MPS * math.sqrt(v_image),
        ul_estimate_std_m=SPEED_OF_LIGHT_MPS * math.sqrt(v_estimate),
    )
