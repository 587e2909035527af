"""Exact image-method ray tracer over the planar faces of a scene (docs/conventions.md, "Propagation and signals").

Faces: the ground plane (infinite) and every face of every box building except bottoms
resting on the ground. For every sequence of 0..max_order faces (no face twice in a row) the
transmitter is mirrored successively in the faces' planes (images I_1..I_m); the interaction
points are found backwards from the receiver (Q_m on the line I_m -> rx, Q_{m-1} on the line
I_{m-1} -> Q_m, ...). A sequence is a specular path iff every virtual source lies in front
of its face, every point it reflects towards lies in front of the face, every Q_j lies
inside its face's rectangle, and no segment tx -> Q_1 -> ... -> rx crosses a building.

Per path (docs/conventions.md, "Propagation and signals"), with isotropic antennas and vertical
polarisation at both ends:

    g = lambda / (4 pi L) * (e_rx . M_m ... M_1 e_tx) * exp(-j 2 pi f_c L / c)

where e_tx (e_rx) is the unit projection of z onto the plane normal to the departing
(arriving) wave and M_j the polarimetric reflection at bounce j: the field is decomposed
into TE (e_s = k_i x n / |k_i x n|) and TM (e_p = e_s x k) components, multiplied by
Gamma_TE and Gamma_TM of the face's half-space (materials.fresnel_te_tm), and recomposed on
the reflected wave's basis. Directions are unit vectors in ``map``: departure_dir from the
transmitter along the first segment; arrival_dir from the receiver towards the last
interaction point (where the wave comes from).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt
from v2x_msgs_py.core.constants import SPEED_OF_LIGHT_MPS

from ..errors import TraceError
from .materials import fresnel_te_tm, relative_permittivity
from .scene import Scene

FloatArray = npt.NDArray[np.float64]

#: Buildings are shrunk by this much for the blocking test, so that a segment ending on a
#: face (a reflection point) or grazing along it is not blocked [m].
BLOCK_TOL_M = 1e-7
#: A point within this distance of a face plane counts as on it, not in front of it [m].
FRONT_TOL_M = 1e-9
MAX_ORDER_LIMIT = 4

_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, eq=False)
class RayPath:
    """One propagation path (docs/conventions.md, "Propagation and signals").

    type: label ("los", "ground", "wall(x=+20)", "wall(x=+20)+ground", ...); length_m [m];
    delay_s = L / c [s]; gain: complex amplitude with isotropic antennas (module doc);
    departure_dir [3], arrival_dir [3] unit vectors in ``map``; points [n, 3] the n
    interaction points in propagation order (n = 0 for LoS); faces: the face indices.
    """

    type: str
    length_m: float
    delay_s: float
    gain: complex
    departure_dir: FloatArray
    arrival_dir: FloatArray
    points: FloatArray
    faces: tuple[int, ...] = ()

    @property
    def order(self) -> int:
        return len(self.faces)

    @property
    def power_db(self) -> float:
        """20 log10 |g| [dB] (isotropic antennas)."""
        return float(20.0 * np.log10(abs(self.gain)))


@dataclass(frozen=True, eq=False)
class Faces:
    """Planar faces of a scene: normal [F, 3] (outward unit), offset [F] (n . x = offset),
    in-plane axes u, v [F, 3], bounds lo/hi [F, 2] along (u, v) (+-inf for the ground),
    eta [F] complex relative permittivity, label [F]; boxes lo/hi [B, 3] shrunk by BLOCK_TOL_M."""

    normal: FloatArray
    offset: FloatArray
    u: FloatArray
    v: FloatArray
    bound_lo: FloatArray
    bound_hi: FloatArray
    eta: npt.NDArray[np.complex128]
    label: tuple[str, ...]
    box_lo: FloatArray
    box_hi: FloatArray

    @property
    def n_faces(self) -> int:
        return int(self.normal.shape[0])


def _fmt(v: float) -> str:
    return f"{v:+g}"


@lru_cache(maxsize=16)
def scene_faces(scene: Scene) -> Faces:
    """The scene's reflecting faces (module doc)."""
    f_hz = scene.system.carrier_hz
    normals, offsets, us, vs, los, his, etas, labels = [], [], [], [], [], [], [], []
    normals.append(_Z.copy())
    offsets.append(scene.ground_z_m)
    us.append(np.array([1.0, 0.0, 0.0]))
    vs.append(np.array([0.0, 1.0, 0.0]))
    los.append([-np.inf, -np.inf])
    his.append([np.inf, np.inf])
    etas.append(relative_permittivity(scene.ground_material, f_hz))
    labels.append("ground")
    eye = np.eye(3)
    for box in scene.boxes:
        lo, hi = box.lo_m, box.hi_m
        eta = relative_permittivity(box.material, f_hz)
        for axis in range(3):
            a1, a2 = [a for a in range(3) if a != axis]
            for sign in (1.0, -1.0):
                plane = hi[axis] if sign > 0 else lo[axis]
                if axis == 2 and sign < 0 and plane <= scene.ground_z_m + FRONT_TOL_M:
                    continue  # a bottom resting on the ground is never lit
                normals.append(sign * eye[axis])
                offsets.append(sign * plane)
                us.append(eye[a1].copy())
                vs.append(eye[a2].copy())
                los.append([lo[a1], lo[a2]])
                his.append([hi[a1], hi[a2]])
                etas.append(eta)
                name = "roof" if axis == 2 and sign > 0 else ("floor" if axis == 2 else "wall")
                labels.append(f"{name}({'xyz'[axis]}={_fmt(float(plane))})")
    box_lo = np.array([b.lo_m for b in scene.boxes], dtype=np.float64).reshape(-1, 3) + BLOCK_TOL_M
    box_hi = np.array([b.hi_m for b in scene.boxes], dtype=np.float64).reshape(-1, 3) - BLOCK_TOL_M
    return Faces(
        normal=np.array(normals),
        offset=np.array(offsets),
        u=np.array(us),
        v=np.array(vs),
        bound_lo=np.array(los, dtype=np.float64),
        bound_hi=np.array(his, dtype=np.float64),
        eta=np.array(etas, dtype=np.complex128),
        label=tuple(labels),
        box_lo=box_lo,
        box_hi=box_hi,
    )


@dataclass(frozen=True, eq=False)
class _Candidates:
    """Face sequences of order 0..M (M = max_order) that survive the transmitter-only tests,
    right-aligned in M slots: seq [C, M] face indices (-1 = unused slot, leading),
    images [C, M, 3] (I_1..I_m in the last m slots), order [C], label and faces per row."""

    seq: npt.NDArray[np.intp]
    images: FloatArray
    order: npt.NDArray[np.intp]
    label: tuple[str, ...]
    faces: tuple[tuple[int, ...], ...]
    # per-slot face data gathered once (unused slots hold face 0's data, masked by ``active``)
    active: npt.NDArray[np.bool_]  # [C, M]
    normal: FloatArray  # [C, M, 3]
    offset: FloatArray  # [C, M]
    uv: FloatArray  # [C, M, 2, 3] in-plane axes
    bound_lo: FloatArray  # [C, M, 2]
    bound_hi: FloatArray  # [C, M, 2]
    eta: npt.NDArray[np.complex128]  # [C, M]
    s_img: FloatArray  # [C, M] signed distance of I_j to its own plane (< 0 on used slots)


@lru_cache(maxsize=64)
def _candidates(scene: Scene, tx: tuple[float, float, float], max_order: int) -> _Candidates:
    faces = scene_faces(scene)
    n_f = faces.n_faces
    tx_arr = np.asarray(tx, dtype=np.float64)
    seqs: list[npt.NDArray[np.intp]] = [np.zeros((1, 0), dtype=np.intp)]
    imgs: list[FloatArray] = [np.zeros((1, 0, 3))]
    seq, images, last_src = seqs[0], imgs[0], tx_arr.reshape(1, 3)
    for _ in range(max_order):
        m_prev = seq.shape[0]
        nxt = np.tile(np.arange(n_f), m_prev)
        rep = np.repeat(np.arange(m_prev), n_f)
        if seq.shape[1] > 0:
            keep = nxt != seq[rep, -1]
            nxt, rep = nxt[keep], rep[keep]
        src = last_src[rep]
        s = np.einsum("ij,ij->i", src, faces.normal[nxt]) - faces.offset[nxt]
        front = s > FRONT_TOL_M  # the (virtual) source must lie in front of the face
        nxt, rep, src, s = nxt[front], rep[front], src[front], s[front]
        img = src - 2.0 * s[:, None] * faces.normal[nxt]
        seq = np.concatenate([seq[rep], nxt[:, None]], axis=1)
        images = np.concatenate([images[rep], img[:, None, :]], axis=1)
        last_src = img
        seqs.append(seq)
        imgs.append(images)
    n_c = sum(x.shape[0] for x in seqs)
    seq_all = np.full((n_c, max_order), -1, dtype=np.intp)
    img_all = np.broadcast_to(tx_arr, (n_c, max_order, 3)).copy()
    order = np.zeros(n_c, dtype=np.intp)
    row = 0
    for m, (sq, im) in enumerate(zip(seqs, imgs, strict=True)):
        n = sq.shape[0]
        if m > 0:
            seq_all[row : row + n, max_order - m :] = sq
            img_all[row : row + n, max_order - m :] = im
        order[row : row + n] = m
        row += n
    labels = tuple("+".join(faces.label[f] for f in r if f >= 0) or "los" for r in seq_all.tolist())
    face_tuples = tuple(tuple(f for f in r if f >= 0) for r in seq_all.tolist())
    active = seq_all >= 0
    f = np.where(active, seq_all, 0)
    normal = faces.normal[f]
    offset = faces.offset[f]
    s_img = np.einsum("ijk,ijk->ij", img_all, normal) - offset
    return _Candidates(
        seq=seq_all, images=img_all, order=order, label=labels, faces=face_tuples, active=active,
        normal=normal, offset=offset, uv=np.stack([faces.u[f], faces.v[f]], axis=2),
        bound_lo=faces.bound_lo[f], bound_hi=faces.bound_hi[f], eta=faces.eta[f], s_img=s_img,
    )  # fmt: skip


def _blocked(a: FloatArray, b: FloatArray, box_lo: FloatArray, box_hi: FloatArray) -> npt.NDArray[np.bool_]:
    """Slab test: does segment a -> b ([N, 3] each) cross the interior of any box? [N]."""
    if box_lo.shape[0] == 0 or a.shape[0] == 0:
        return np.zeros(a.shape[0], dtype=bool)
    d = (b - a)[:, None, :]
    a3 = a[:, None, :]
    zero = d == 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(zero, 1.0, d)
        t1 = (box_lo[None] - a3) * inv
        t2 = (box_hi[None] - a3) * inv
    inside = (a3 > box_lo[None]) & (a3 < box_hi[None])
    tmin = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tmax = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    t_near = np.maximum(tmin.max(axis=2), 0.0)
    t_far = np.minimum(tmax.min(axis=2), 1.0)
    return np.any(t_far > t_near, axis=1)


def _norm(v: FloatArray) -> FloatArray:
    return np.sqrt(np.einsum("...j,...j->...", v, v))


def _unit(v: FloatArray) -> FloatArray:
    return v / _norm(v)[..., None]


def _cross(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> FloatArray:
    """Cross product over the last axis (np.cross is slow for small arrays)."""
    i1, i2 = [1, 2, 0], [2, 0, 1]
    return np.asarray(a[..., i1] * b[..., i2] - a[..., i2] * b[..., i1])


def _vertical_basis(k: FloatArray) -> FloatArray:
    """Unit projection of z onto the plane normal to k [P, 3] (x if k is vertical)."""
    e = _Z[None, :] - k[:, 2:3] * k
    small = _norm(e) < 1e-12
    if np.any(small):
        ex = np.array([1.0, 0.0, 0.0])
        e[small] = ex - (k[small] @ ex)[:, None] * k[small]
    return _unit(e)


def polarimetric_factor(
    points: FloatArray,
    normals: FloatArray,
    eta: npt.NDArray[np.complex128],
    active: npt.NDArray[np.bool_] | None = None,
) -> npt.NDArray[np.complex128]:
    """e_rx . M_m ... M_1 e_tx for P paths (module doc).

    points [P, M + 2, 3] (tx, Q_1..Q_M, rx), normals [P, M, 3], eta [P, M]; ``active`` [P, M]
    marks the slots that are real bounces (default all). Unused slots must be leading and
    hold the transmitter position (as the tracer lays them out). Returns [P] complex.

    M_j = Gamma_TE e_s e_s^T + Gamma_TM e_p,r e_p,i^T with e_s = k_i x n / |k_i x n|,
    e_p = e_s x k (computed for every slot at once; unused slots get the identity).
    """
    n_p, n_slots = normals.shape[0], normals.shape[1]
    if active is None:
        active = np.ones((n_p, n_slots), dtype=bool)
    seg = np.diff(points, axis=1)  # [P, M + 1, 3]; unused slots give zero-length segments
    seg_len = _norm(seg)
    k = seg / np.where(seg_len > 0.0, seg_len, 1.0)[..., None]
    first = np.argmax(seg_len > 0.0, axis=1)
    basis = _vertical_basis(np.concatenate([k[np.arange(n_p), first], k[:, -1]]))
    e_tx, e_rx = basis[:n_p], basis[n_p:]
    if n_slots == 0:
        return np.asarray(np.einsum("ij,ij->i", e_tx, e_rx), dtype=np.complex128)
    ki, kr = k[:, :-1], k[:, 1:]
    cos_t = -np.einsum("...j,...j->...", ki, normals)
    s = _cross(ki, normals)
    s_norm = _norm(s)
    normal_inc = active & (s_norm < 1e-12)
    if np.any(normal_inc):  # any TE direction normal to k will do
        kn = ki[normal_inc]
        alt = _cross(kn, np.array([1.0, 0.0, 0.0]))
        alt_bad = _norm(alt) < 1e-6
        alt[alt_bad] = _cross(kn[alt_bad], np.array([0.0, 1.0, 0.0]))
        s[normal_inc] = alt
        s_norm = _norm(s)
    s = s / np.where(s_norm > 0.0, s_norm, 1.0)[..., None]
    p = _cross(s[:, :, None, :], np.stack([ki, kr], axis=2))  # [P, M, 2, 3]: e_p,i and e_p,r
    g_te, g_tm = fresnel_te_tm(eta, cos_t)
    mat = g_te[..., None, None] * (s[..., :, None] * s[..., None, :]) + g_tm[..., None, None] * (
        p[:, :, 1, :, None] * p[:, :, 0, None, :]
    )
    mat = np.where(active[..., None, None], mat, np.eye(3))
    field = e_tx.astype(np.complex128)
    for j in range(n_slots):
        field = np.einsum("pab,pb->pa", mat[:, j], field)
    return np.asarray(np.einsum("ij,ij->i", field, e_rx), dtype=np.complex128)


def _check_points(points: FloatArray, scene: Scene, faces: Faces) -> None:
    """tx and rx ([2, 3]) must be finite, above the ground and outside every building."""
    for name, p in zip(("tx_m", "rx_m"), points, strict=True):
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise TraceError(f"{name}={p.tolist()!r} must be three finite coordinates [m]")
    if np.any(points[:, 2] <= scene.ground_z_m):
        i = int(np.argmax(points[:, 2] <= scene.ground_z_m))
        raise TraceError(
            f"{('tx_m', 'rx_m')[i]}={points[i].tolist()!r} is not above the ground z={scene.ground_z_m!r} m"
        )
    lo, hi = faces.box_lo - BLOCK_TOL_M, faces.box_hi + BLOCK_TOL_M
    inside = np.all((points[:, None, :] >= lo[None]) & (points[:, None, :] <= hi[None]), axis=2)  # [2, B]
    if np.any(inside):
        i, b = (int(v) for v in np.argwhere(inside)[0])
        raise TraceError(f"{('tx_m', 'rx_m')[i]}={points[i].tolist()!r} lies inside buildings[{b}]")


def trace(scene: Scene, tx_m: npt.ArrayLike, rx_m: npt.ArrayLike, *, max_order: int = 2) -> list[RayPath]:
    """All specular paths tx -> rx of order 0..max_order (module doc), sorted by length."""
    tx = np.asarray(tx_m, dtype=np.float64).reshape(-1)
    rx = np.asarray(rx_m, dtype=np.float64).reshape(-1)
    if tx.shape != (3,) or rx.shape != (3,):
        bad, name = (tx, "tx_m") if tx.shape != (3,) else (rx, "rx_m")
        raise TraceError(f"{name}={bad.tolist()!r} must be three finite coordinates [m]")
    if (
        isinstance(max_order, bool)
        or not isinstance(max_order, (int, np.integer))
        or not 0 <= max_order <= MAX_ORDER_LIMIT
    ):
        raise TraceError(f"max_order={max_order!r} must be an int in 0..{MAX_ORDER_LIMIT}")
    faces = scene_faces(scene)
    _check_points(np.stack([tx, rx]), scene, faces)
    lam = SPEED_OF_LIGHT_MPS / scene.system.carrier_hz
    cand = _candidates(scene, (float(tx[0]), float(tx[1]), float(tx[2])), int(max_order))
    images = cand.images
    n_c, n_slots = cand.seq.shape
    active = cand.active
    # back-track from the receiver through the slots (unused leading slots hold tx)
    ok = np.ones(n_c, dtype=bool)
    pts = np.empty((n_c, n_slots + 2, 3))
    pts[:, 0] = tx
    pts[:, n_slots + 1] = rx
    target = np.broadcast_to(rx, (n_c, 3))
    for j in range(n_slots - 1, -1, -1):
        act = active[:, j]
        s_tgt = np.einsum("ij,ij->i", target, cand.normal[:, j]) - cand.offset[:, j]
        s_img = cand.s_img[:, j]
        with np.errstate(divide="ignore", invalid="ignore"):  # unused slots give 0 / 0
            t = s_img / (s_img - s_tgt)
            q = images[:, j] + t[:, None] * (target - images[:, j])
        uv = np.einsum("ij,ikj->ik", q, cand.uv[:, j])
        inside = np.all((uv >= cand.bound_lo[:, j]) & (uv <= cand.bound_hi[:, j]), axis=1)
        ok &= ((s_tgt > FRONT_TOL_M) & inside) | ~act
        q = np.where(act[:, None], q, tx)
        pts[:, j + 1] = q
        target = q if j == 0 else np.where(act[:, None], q, target)
    # blocking test on every segment (zero-length padding segments are never blocked)
    idx = np.flatnonzero(ok)
    pts = pts[idx]
    blocked = _blocked(pts[:, :-1].reshape(-1, 3), pts[:, 1:].reshape(-1, 3), faces.box_lo, faces.box_hi)
    free = ~blocked.reshape(idx.shape[0], n_slots + 1).any(axis=1)
    idx, pts = idx[free], pts[free]
    seg = np.diff(pts, axis=1)
    lengths = _norm(seg).sum(axis=1)
    pol = polarimetric_factor(pts, cand.normal[idx], cand.eta[idx], active[idx])
    first = n_slots - cand.order[idx] + 1  # index in pts of the first point after tx
    rows = np.arange(idx.shape[0])
    dep = _unit(pts[rows, first] - tx)
    arr = _unit(pts[:, n_slots] - rx)
    phase = (-2.0 * math.pi / lam) * lengths
    gain = (lam / (4.0 * math.pi)) / lengths * pol * np.exp(1j * phase)
    delay = lengths / SPEED_OF_LIGHT_MPS
    for arr_ in (pts, dep, arr):
        arr_.setflags(write=False)
    paths: list[RayPath] = []
    for i, ci in enumerate(idx.tolist()):
        m = int(cand.order[ci])
        inter = pts[i, n_slots + 1 - m : n_slots + 1]
        paths.append(
            RayPath(
                cand.label[ci],
                float(lengths[i]),
                float(delay[i]),
                complex(gain[i]),
                dep[i],
                arr[i],
                inter,
                cand.faces[ci],
            )
        )
    paths.sort(key=lambda p: p.length_m)
    return paths
