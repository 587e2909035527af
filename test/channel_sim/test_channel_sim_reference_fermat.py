"""Independent reference: a brute-force tracer that finds every reflection point by minimising
the total path length (Fermat's principle) over the faces' coordinates with scipy.optimize,
checks blocking by sampling the segments, and computes the Fresnel coefficients from the
closed forms with the Table 3 numbers written out here. It shares nothing with the image
construction of v2x_channel_sim.core.raytrace; the two must agree to 1 mm in length,
0.01 deg in direction and 0.05 dB in power (issue 3, Done when) on a grid of receivers.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import numpy.typing as npt
import pytest
from scipy.optimize import minimize
from v2x_channel_sim.core.raytrace import trace
from v2x_channel_sim.core.scene import default_scene

C = 299_792_458.0
F_HZ = 5.9e9
LAM = C / F_HZ
EPS0 = 8.8541878128e-12


def _eta(a: float, c: float, d: float) -> complex:
    return complex(a, -c * (F_HZ / 1e9) ** d / (2 * math.pi * F_HZ * EPS0))


ETA_CONCRETE = _eta(5.24, 0.0462, 0.7822)
ETA_BRICK = _eta(3.91, 0.0238, 0.16)
BOXES = [((sx * 45.0, sy * 45.0, 15.0), (50.0, 50.0, 30.0)) for sx in (1, -1) for sy in (1, -1)]
TX = np.array([0.0, 0.0, 10.0])


def _faces() -> list[dict[str, object]]:
    """(axis, value, outward sign, bounds on the two other axes, eta, label)."""
    out: list[dict[str, object]] = [
        {
            "axis": 2,
            "value": 0.0,
            "sign": 1.0,
            "bounds": [(-1e4, 1e4), (-1e4, 1e4)],
            "eta": ETA_CONCRETE,
            "label": "ground",
        }
    ]
    for centre, size in BOXES:
        lo = [c - s / 2 for c, s in zip(centre, size, strict=True)]
        hi = [c + s / 2 for c, s in zip(centre, size, strict=True)]
        for axis in range(3):
            others = [a for a in range(3) if a != axis]
            for sign, value in ((1.0, hi[axis]), (-1.0, lo[axis])):
                if axis == 2 and sign < 0:
                    continue  # bottom on the ground
                name = "roof" if axis == 2 else "wall"
                out.append({
                    "axis": axis, "value": value, "sign": sign, "bounds": [(lo[a], hi[a]) for a in others],
                    "eta": ETA_BRICK, "label": f"{name}({'xyz'[axis]}={value:+g})",
                })  # fmt: skip
    return out


FACES = _faces()


def _point(face: dict[str, object], uv: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    axis = int(face["axis"])  # type: ignore[call-overload]
    p = np.empty(3)
    p[axis] = float(face["value"])  # type: ignore[arg-type]
    p[[a for a in range(3) if a != axis]] = uv
    return p


def _in_front(face: dict[str, object], p: npt.NDArray[np.float64]) -> bool:
    return float(face["sign"]) * (p[int(face["axis"])] - float(face["value"])) > 1e-9  # type: ignore[arg-type, call-overload]


def _blocked(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> bool:
    t = np.linspace(0.0, 1.0, 4001)[1:-1, None]
    pts = a + t * (b - a)
    for centre, size in BOXES:
        lo = np.array(centre) - np.array(size) / 2 + 1e-6
        hi = np.array(centre) + np.array(size) / 2 - 1e-6
        if np.any(np.all((pts > lo) & (pts < hi), axis=1)):
            return True
    return bool(np.any(pts[:, 2] < -1e-9))


def _fresnel(eta: complex, cos_t: float) -> tuple[complex, complex]:
    root = np.sqrt(eta - (1 - cos_t**2))
    return (cos_t - root) / (cos_t + root), (eta * cos_t - root) / (eta * cos_t + root)


def _vertical(k: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    e = np.array([0.0, 0.0, 1.0]) - k[2] * k
    return e / np.linalg.norm(e)


def _gain(pts: list[npt.NDArray[np.float64]], faces: list[dict[str, object]]) -> complex:
    """lambda / (4 pi L) * Jones product (dyadic form) * carrier phase."""
    ks = [(b - a) / np.linalg.norm(b - a) for a, b in itertools.pairwise(pts)]
    field = _vertical(ks[0]).astype(complex)
    for j, face in enumerate(faces):
        n = np.zeros(3)
        n[int(face["axis"])] = float(face["sign"])  # type: ignore[arg-type, call-overload]
        ki, kr = ks[j], ks[j + 1]
        s = np.cross(n, ki)  # opposite orientation to the tracer's; the dyadic is invariant
        s /= np.linalg.norm(s)
        p_i, p_r = np.cross(ki, s), np.cross(kr, s)
        g_te, g_tm = _fresnel(complex(face["eta"]), float(-ki @ n))  # type: ignore[arg-type]
        dyadic = g_te * np.outer(s, s) + g_tm * np.outer(p_r, p_i)
        field = dyadic @ field
    length = sum(float(np.linalg.norm(b - a)) for a, b in itertools.pairwise(pts))
    return LAM / (4 * math.pi * length) * complex(field @ _vertical(ks[-1])) * np.exp(-2j * math.pi * length / LAM)


def reference_trace(rx: npt.NDArray[np.float64], max_order: int = 2) -> list[dict[str, object]]:
    paths: list[dict[str, object]] = []
    if not _blocked(TX, rx):
        paths.append({"type": "los", "pts": [TX, rx], "gain": _gain([TX, rx], [])})
    for order in range(1, max_order + 1):
        for seq in itertools.product(range(len(FACES)), repeat=order):
            if any(a == b for a, b in itertools.pairwise(seq)):
                continue
            faces = [FACES[i] for i in seq]
            if not (_in_front(faces[0], TX) and _in_front(faces[-1], rx)):
                continue

            def length(
                x: npt.NDArray[np.float64], faces: list[dict[str, object]] = faces
            ) -> tuple[float, npt.NDArray[np.float64]]:
                pts = [TX] + [_point(f, x[2 * i : 2 * i + 2]) for i, f in enumerate(faces)] + [rx]
                total, grad = 0.0, np.zeros_like(x)
                for i in range(len(pts) - 1):
                    d = pts[i + 1] - pts[i]
                    n = max(float(np.linalg.norm(d)), 1e-12)
                    total += n
                    for end, sgn in ((i, -1.0), (i + 1, 1.0)):
                        if 1 <= end <= len(faces):
                            axis = int(faces[end - 1]["axis"])  # type: ignore[call-overload]
                            grad[2 * (end - 1) : 2 * end] += sgn * (d / n)[[a for a in range(3) if a != axis]]
                return total, grad

            bounds = [b for f in faces for b in f["bounds"]]  # type: ignore[attr-defined]
            x0 = np.array([(lo + hi) / 2 if abs(hi - lo) < 1e3 else 0.0 for lo, hi in bounds])
            res = minimize(length, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                           options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 500})  # fmt: skip
            x = res.x
            # a stationary point strictly inside every face is a specular path (convex problem)
            margin = min(min(xi - lo, hi - xi) for xi, (lo, hi) in zip(x, bounds, strict=True))
            if margin < 1e-6 or np.max(np.abs(res.jac)) > 1e-6:
                continue
            pts = [TX] + [_point(f, x[2 * i : 2 * i + 2]) for i, f in enumerate(faces)] + [rx]
            if not all(_in_front(f, pts[i]) and _in_front(f, pts[i + 2]) for i, f in enumerate(faces)):
                continue
            if any(_blocked(a, b) for a, b in itertools.pairwise(pts)):
                continue
            label = "+".join(str(f["label"]) for f in faces)
            paths.append({"type": label, "pts": pts, "gain": _gain(pts, faces)})
    return paths


GRID = [
    [1.6, -70.0, 1.5], [1.6, -50.0, 1.5], [1.6, -30.0, 1.5], [1.6, 0.0, 1.5], [1.6, 24.0, 1.5], [1.6, 50.0, 1.5],
    [1.6, 70.0, 1.5], [-5.0, 46.0, 1.5], [10.0, -60.0, 2.0], [15.0, 30.0, 1.5], [-15.0, -26.0, 3.0], [5.0, 5.0, 1.5],
    [-18.0, 55.0, 20.0], [40.0, 10.0, 1.5], [-60.0, -5.0, 6.0], [30.0, -18.0, 35.0],
    [-14.7, 66.7, 1.5], [15.3, 69.7, 8.0],  # wall-wall bounces across the street
]  # fmt: skip
# (-5, 45, 1.5) and (-15, -25, 3) are avoided on purpose: a wall reflection point of each falls exactly on
# a building edge (|y| = 20), where "inside the face" is a matter of rounding.


def _angle_deg(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> float:
    return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))


@pytest.mark.parametrize("rx", GRID, ids=[f"{x:g},{y:g},{z:g}" for x, y, z in GRID])
def test_image_method_matches_fermat_reference(rx: list[float]) -> None:
    rx_a = np.array(rx)
    ref = sorted(
        reference_trace(rx_a), key=lambda p: sum(np.linalg.norm(b - a) for a, b in itertools.pairwise(p["pts"]))
    )
    got = trace(default_scene(), TX, rx_a)
    assert sorted(p.type for p in got) == sorted(str(p["type"]) for p in ref)
    for r in ref:
        pts = r["pts"]
        match = [p for p in got if p.type == r["type"]]
        assert len(match) >= 1
        length_ref = sum(float(np.linalg.norm(b - a)) for a, b in itertools.pairwise(pts))  # type: ignore[arg-type]
        p = min(match, key=lambda p: abs(p.length_m - length_ref))
        assert abs(p.length_m - length_ref) < 1e-3  # 1 mm
        dep = (pts[1] - pts[0]) / np.linalg.norm(pts[1] - pts[0])  # type: ignore[index, operator]
        arr = (pts[-2] - pts[-1]) / np.linalg.norm(pts[-2] - pts[-1])  # type: ignore[index, operator]
        assert _angle_deg(p.departure_dir, dep) < 0.01
        assert _angle_deg(p.arrival_dir, arr) < 0.01
        g_ref = complex(r["gain"])  # type: ignore[arg-type]
        assert abs(20 * math.log10(abs(p.gain)) - 20 * math.log10(abs(g_ref))) < 0.05
        assert abs(p.gain - g_ref) < 1e-3 * abs(g_ref)  # phase too (the paths interfere)
