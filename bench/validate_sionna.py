"""Cross-check of the image-method tracer against Sionna RT (not run in CI).

Builds the default intersection as a Mitsuba/Sionna scene (a 2 km ground square and the four
box buildings as triangle meshes, ITU concrete and brick), with thick slabs (thickness 100 m,
so that Sionna's single-layer slab model equals our half-space Fresnel model to float32
precision: the slab's internal echo is attenuated by e^-300 or more), isotropic antennas with
vertical polarisation at both ends, specular reflections only (no refraction, diffraction or
scattering), max depth 2. Compares every path at a grid of receivers: length (c tau),
departure and arrival directions, power (20 log10 |a|) and the complex amplitude.

Run in an environment with sionna-rt installed (CPU, Mitsuba's LLVM variant). Dr.Jit 1.5
needs a recent libLLVM (Debian's LLVM 15 fails with "Cannot select: fmaximum"; LLVM 19 works):

    apt-get install libllvm19
    python3 -m venv /tmp/sionna_venv && /tmp/sionna_venv/bin/pip install sionna-rt==2.2.0 PyYAML
    DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1 \
    PYTHONPATH=src/v2x_channel_sim:src/v2x_msgs_py /tmp/sionna_venv/bin/python bench/validate_sionna.py

It writes bench/results/validate_sionna.json and prints a table. Needs v2x_channel_sim importable
(e.g. PYTHONPATH=src/v2x_channel_sim:src/v2x_msgs_py).
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

try:
    import sionna.rt as srt
except ImportError:  # not a project dependency: `make bench` skips this script without it
    srt = None
from v2x_channel_sim.core.raytrace import trace
from v2x_channel_sim.core.scene import default_scene

RESULTS = Path(__file__).resolve().parent / "results" / "validate_sionna.json"
C = 299_792_458.0
SLAB_THICKNESS_M = 100.0

GRID = [
    [1.6, y, 1.5] for y in (-70.0, -64.4, -50.0, -40.2, -30.0, -10.0, 0.0, 10.0, 24.0, 30.0, 44.8, 50.0, 60.2, 70.0)
] + [
    [-5.0, 46.0, 1.5], [10.0, -60.0, 2.0], [15.0, 30.0, 1.5], [-15.0, -26.0, 3.0], [5.0, 5.0, 1.5],
    [-18.0, 55.0, 20.0], [40.0, 10.0, 1.5], [-60.0, -5.0, 6.0], [30.0, -18.0, 35.0], [-14.7, 66.7, 1.5],
    [15.3, 69.7, 8.0],
]  # fmt: skip


def _box_obj(lo: np.ndarray, hi: np.ndarray) -> str:
    v = [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    # vertex index = 4 ix + 2 iy + iz + 1; faces wound counter-clockwise seen from outside
    quads = [
        (1, 2, 4, 3), (5, 7, 8, 6),  # x = lo, x = hi
        (1, 5, 6, 2), (3, 4, 8, 7),  # y = lo, y = hi
        (1, 3, 7, 5), (2, 6, 8, 4),  # z = lo, z = hi
    ]  # fmt: skip
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    for a, b, c, d in quads:
        lines += [f"f {a} {b} {c}", f"f {a} {c} {d}"]
    return "\n".join(lines) + "\n"


def build_sionna_scene(workdir: Path) -> Any:
    scene = default_scene()
    (workdir / "meshes").mkdir(parents=True, exist_ok=True)
    g = 1000.0
    z0 = scene.ground_z_m
    (workdir / "meshes" / "ground.obj").write_text(
        f"v {-g} {-g} {z0}\nv {g} {-g} {z0}\nv {g} {g} {z0}\nv {-g} {g} {z0}\nf 1 2 3\nf 1 3 4\n"
    )
    shapes = [("ground", "ground.obj", f"itu_{scene.ground_material.name}")]
    for i, box in enumerate(scene.boxes):
        (workdir / "meshes" / f"box{i}.obj").write_text(_box_obj(box.lo_m, box.hi_m))
        shapes.append((f"box{i}", f"box{i}.obj", f"itu_{box.material.name}"))
    mats = sorted({m for _, _, m in shapes})
    xml = ['<scene version="2.1.0">']
    for m in mats:
        xml.append(
            f'<bsdf type="itu-radio-material" id="{m}"><string name="type" value="{m[4:]}"/>'
            f'<float name="thickness" value="{SLAB_THICKNESS_M}"/></bsdf>'
        )
    for name, fname, m in shapes:
        xml.append(
            f'<shape type="obj" id="{name}"><string name="filename" value="meshes/{fname}"/>'
            f'<boolean name="face_normals" value="true"/><ref id="{m}" name="bsdf"/></shape>'
        )
    xml.append("</scene>")
    path = workdir / "scene.xml"
    path.write_text("\n".join(xml))
    s = srt.load_scene(str(path), merge_shapes=False)
    s.frequency = scene.system.carrier_hz
    s.tx_array = srt.PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
    s.rx_array = srt.PlanarArray(num_rows=1, num_cols=1, pattern="iso", polarization="V")
    s.add(srt.Transmitter(name="rsu", position=[float(v) for v in scene.rsu_position_m]))
    for i, rx in enumerate(GRID):
        s.add(srt.Receiver(name=f"rx{i}", position=rx))
    return s


def _dir(theta: float, phi: float) -> np.ndarray:
    return np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def main() -> None:
    if srt is None:
        print("validate_sionna: sionna-rt is not installed; skipped (see the module docstring)")
        return
    ours_scene = default_scene()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        s = build_sionna_scene(Path(tmp))
        solver = srt.PathSolver()
        paths = solver(
            s, max_depth=2, los=True, specular_reflection=True, diffuse_reflection=False, refraction=False,
            diffraction=False, synthetic_array=True, samples_per_src=4_000_000, max_num_paths_per_src=100_000,
        )  # fmt: skip
        t_sionna = time.perf_counter() - t0
    a_re, a_im = (np.array(x) for x in paths.a)
    a = (a_re + 1j * a_im)[:, 0, 0, 0, :]  # [rx, path]
    tau = np.array(paths.tau)[:, 0, :]
    th_t, ph_t = np.array(paths.theta_t)[:, 0, :], np.array(paths.phi_t)[:, 0, :]
    th_r, ph_r = np.array(paths.theta_r)[:, 0, :], np.array(paths.phi_r)[:, 0, :]
    valid = np.array(paths.valid)
    valid = valid.reshape(len(GRID), -1) if valid.ndim != 2 else valid
    rows, worst = [], {"length_m": 0.0, "direction_deg": 0.0, "power_db": 0.0, "gain_rel": 0.0}
    unmatched_ours, unmatched_sionna = 0, 0
    for i, rx in enumerate(GRID):
        ours = trace(ours_scene, ours_scene.rsu_position, rx)
        idx = [j for j in range(tau.shape[1]) if valid[i, j] and tau[i, j] > 0]
        sion = sorted(idx, key=lambda j: tau[i, j])
        used: set[int] = set()
        for p in ours:
            cands = [j for j in sion if j not in used and abs(C * tau[i, j] - p.length_m) < 0.05]
            if not cands:
                unmatched_ours += 1
                rows.append({"rx": rx, "type": p.type, "matched": False})
                continue
            j = min(cands, key=lambda j: abs(C * tau[i, j] - p.length_m))
            used.add(j)
            d_len = abs(C * float(tau[i, j]) - p.length_m)
            d_dep = _angle_deg(_dir(float(th_t[i, j]), float(ph_t[i, j])), p.departure_dir)
            d_arr = _angle_deg(_dir(float(th_r[i, j]), float(ph_r[i, j])), p.arrival_dir)
            d_pow = abs(20 * math.log10(abs(a[i, j])) - p.power_db)
            # Sionna's a has the carrier phase exp(-j 2 pi f tau) factored out? compare both conventions
            rel = abs(a[i, j] - p.gain) / abs(p.gain)
            rel_nophase = abs(a[i, j] - p.gain * np.exp(2j * math.pi * p.length_m * s.frequency[0] / C)) / abs(p.gain)
            rel = min(rel, rel_nophase)
            for key, val in (("length_m", d_len), ("direction_deg", max(d_dep, d_arr)), ("power_db", d_pow),
                             ("gain_rel", rel)):  # fmt: skip
                worst[key] = max(worst[key], val)
            rows.append({
                "rx": rx, "type": p.type, "matched": True, "length_m": p.length_m, "d_length_m": d_len,
                "d_departure_deg": d_dep, "d_arrival_deg": d_arr, "power_db": p.power_db, "d_power_db": d_pow,
                "gain_rel_err": rel,
            })  # fmt: skip
        unmatched_sionna += len([j for j in sion if j not in used])
    out = {
        "sionna_rt": srt.__version__ if hasattr(srt, "__version__") else "?",
        "slab_thickness_m": SLAB_THICKNESS_M,
        "receivers": len(GRID),
        "paths_compared": sum(1 for r in rows if r["matched"]),
        "paths_only_ours": unmatched_ours,
        "paths_only_sionna": unmatched_sionna,
        "worst": worst,
        "sionna_seconds": t_sionna,
        "rows": rows,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{'rx':<22} {'type':<26} {'dL [mm]':>9} {'ddir [deg]':>11} {'dP [dB]':>9} {'|dg|/|g|':>9}")
    for r in rows:
        if not r["matched"]:  # pragma: no cover
            print(f"{r['rx']!s:<22} {r['type']:<26} NOT FOUND IN SIONNA")
            continue
        print(
            f"{r['rx']!s:<22} {r['type']:<26} {r['d_length_m'] * 1e3:>9.4f} "
            f"{max(r['d_departure_deg'], r['d_arrival_deg']):>11.5f} {r['d_power_db']:>9.5f} {r['gain_rel_err']:>9.2e}"
        )
    print(f"compared {out['paths_compared']} paths; only ours {unmatched_ours}; only Sionna {unmatched_sionna}")
    print(f"worst: {worst}; Sionna time {t_sionna:.1f} s")


if __name__ == "__main__":
    main()
