"""The literal EECLB chain (docs/conventions.md, "Position fix, EECLB and gating"), the oracle of
v2x_tracker.core.eeclb: the Jacobian-form Fisher information of each link
(:func:`support.fisher_oracle.jacobian_fisher_information`), the Schur complement of the gains
(and of the in-cell paths), F_eta = diag(J_DL, J_UL), T = geometry.los_channel_jacobian at the
predicted position, R = [(T^T F_eta T)^-1]_{0:2, 0:2}. Slow; no singular handling."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core import geometry
from v2x_msgs_py.types import PathSet, SystemConfig
from v2x_tracker.core.fix import rsu_rotation
from v2x_tracker.core.nuisance import joint_dl_paths, resolution_cell

from .fisher_oracle import jacobian_fisher_information, schur

FloatArray = npt.NDArray[np.float64]


def eeclb_reference(
    dl: PathSet, ul: PathSet, dl_index: int, ul_index: int, predicted_position_m: npt.ArrayLike, cfg: SystemConfig,
    *, mode: str = "los", noise_variance_w: float | None = None,
) -> FloatArray:
    """R_k [2, 2] [m^2] by the literal chain (module docstring)."""
    sigma2 = cfg.noise_variance_w if noise_variance_w is None else float(noise_variance_w)
    if mode == "los":
        idx_dl = np.array([dl_index], dtype=np.intp)
        idx_ul = np.array([ul_index], dtype=np.intp)
    else:
        idx_ul = resolution_cell(ul, ul_index, cfg)
        if mode == "joint":
            dl, _ = joint_dl_paths(dl, dl_index, ul, ul_index, cfg, idx_ul)
        idx_dl = resolution_cell(dl, dl_index, cfg)
    fims = []
    for paths, idx, n_keep in ((dl, idx_dl, 1), (ul, idx_ul, 3)):
        fim = jacobian_fisher_information(paths.delay_s[idx], paths.azimuth_rad[idx], paths.elevation_rad[idx],
                                          paths.gain[idx], cfg, paths.link, sigma2)
        fims.append(schur(fim, n_keep))
    f_eta = np.zeros((4, 4))
    f_eta[0, 0] = fims[0][0, 0]
    f_eta[1:, 1:] = fims[1]
    t = geometry.los_channel_jacobian(np.asarray(predicted_position_m, dtype=np.float64), cfg.rsu_position,
                                      rsu_rotation(cfg))
    crb = np.linalg.inv(t.T @ f_eta @ t)
    return np.asarray(crb[:2, :2])
