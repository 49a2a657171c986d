"""SynthCAPE's physics-lite drape: garments that share the body's topology, relaxed by
position-based dynamics in the posed frame, batched over many sequences at once, then brought
back to the canonical pose as per-vertex displacements D — CAPE's representation.

Taught in ``notebooks/02_clothing_as_displacements.ipynb``, which measures each step. The recipe:

1. rest garment = canonical body + looseness · normal on the outfit mask (``cape_lite.data.garments``);
   skin it to the posed frame with the body's own transforms;
2. relax it by position-based dynamics: edge constraints stiff in stretch and nearly as stiff
   in compression, weak bending (distance constraints across each edge's two triangles) so that
   compression buckles into folds, gravity along −y, collision keeping each garment vertex a few
   mm outside the posed body (the plane of its own body vertex), a pinned waistband, and tethers
   to the skinned rest position (a 15 % pull per sweep, at most 3 cm away); a sequence's first
   frame starts at the gravity–tether balance and is settled, each later one starts from the
   previous frame's result (warm start), carried to the new pose by the skinning — converged,
   so a frame's drape depends on its garment, body and pose, not on the frames before it;
3. re-sample the relaxed surface on the ray along each body vertex's skinned normal (plain index
   correspondence would add centimetres of tangential sliding, and could not show a hem rising:
   a body vertex whose ray no longer meets the garment is bare skin);
4. a fold layer: the relaxed garment's principal compressive strain (from its edges against
   their rest lengths, smoothed over the surface) raises folds across the compression direction,
   of the garment's wavelength and phase, with the amplitude a buckled strip of that wavelength
   needs to absorb the compression — a = softness · (λ/π) · √ε — capped at ``fold_max``;
5. unpose with the inverse of each vertex's blended transform, its singular values floored at
   ``min_singular`` (near-singular blends at shoulders and hip creases gave spikes of 6–7 cm),
   and count what still exceeds ``spike`` (clipped at ``clip`` as a last guard).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from tqdm.auto import tqdm

from ..body.lbs import skin, unskin
from ..body.smpl import BodyModel, parts_of, load_body, JOINT_NAMES
from ..mesh.geometry import vertex_normals
from .garments import Garment, make_garment, sample_factors
from .clothing import CLOTHING_TYPES
from ..body.poses import motion_sequence, check_poses

__all__ = ["DrapeParams", "Draper", "DrapeResult"]


@dataclass(frozen=True)
class DrapeParams:
    # quasi-static: a frame's drape is a function of garment, body and pose. Tethers pull 15 % of
    # the way back per sweep, so the slowest mode (gravity against the tether) settles in a few
    # sweeps rather than v3's 200 (at 5 %/sweep a warm frame was still 0.57 mm from its cold drape
    # after 12 sweeps; at 15 %, 0.08 mm: scripts/drape_convergence.py). The sag at the balance is
    # about 8.5 mm (7 on sleeves and legs): v3's nominal 2.4 cm was never reached (12 sweeps a
    # frame), and a full 2 cm sag, pressed into armpits and crotch by the collision, made 3–4× the
    # spikes there
    iterations: int = 12            # PBD iterations per frame after a sequence's first (warm start)
    settle_iterations: int = 32     # PBD iterations of a frame draped from rest: a sequence's first
                                    # frame, or every frame of a cold drape
    sag_start: bool = True          # a frame draped from rest starts at the gravity–tether balance
                                    # (the rest garment skinned to its pose, sagged by the analytic sag)
    relax: float = 1.5              # over-relaxation of the Jacobi-averaged corrections
    gravity_step: float = 0.0015    # downward displacement per iteration (m): quasi-static sag
    collision_margin: float = 0.003 # garment stays this far outside the body (m)
    tether: float = 0.03            # max distance from the skinned rest position (m)
    tether_stiffness: float = 0.15  # soft pull back to the skinned rest position per iteration:
                                    # gravity sags the cloth by about gravity_step (1 − k) / k
    sleeve_tether_stiffness: float = 0.18 # sleeves and trouser legs sag too (in the posed frame:
                                          # which side of the limb hangs depends on the pose)
    long_range: bool = True         # long-range attachments: no garment vertex gets farther from its
                                    # anchors (armholes for the top, waistband for the bottom) than
                                    # at rest, so raised arms lift the whole shirt at once
    folds: bool = True              # the fold layer (see Draper.fold_heights)
    fold_gain: float = 4.0          # fold amplitude = gain · softness · (λ/π) · √(compression)
    fold_max: float = 0.015         # largest fold amplitude (m)
    fold_smoothing: int = 2         # neighbour-averaging passes over the strain tensor field
    fold_threshold: float = 0.006   # compressive strain below this makes no fold (taut cloth)
    min_singular: float = 0.6       # unposing: singular values of a vertex's blended transform are
                                    # floored here (a near-singular blend at shoulders and hip creases
                                    # would otherwise amplify a 2 cm offset into a 6 cm spike)
    clip: float = 0.08              # |D| above this is clipped (m)
    spike: float = 0.02             # a garment-interior vertex whose D is farther than this from the
                                    # mean D of its ring neighbours is counted as a spike (m)
    sample_rings: int = 2           # neighbourhood searched when re-sampling the surface on rays
    sample_radius: float = 1.0      # ray-to-garment-vertex distance (× local edge length) that still counts


@dataclass
class DrapeResult:
    """Per frame (S sequences × T frames): disp (S, T, N, 3) canonical displacements, covered
    (S, T, N) bool (the ray of the body vertex met the garment), spikes (S, T) garment-interior
    vertices more than ``spike`` from their neighbours' mean D, clipped (S, T) vertices clipped, posed (S, T, N, 3) the clothed posed meshes (if kept), canonical_garment
    (S, T, N, 3) the relaxed garment's own vertices brought back to the canonical pose (if kept:
    this is where a hem that slid up shows)."""

    disp: torch.Tensor
    covered: torch.Tensor
    spikes: torch.Tensor
    posed: torch.Tensor | None = None
    clipped: torch.Tensor | None = None  # (S, T) vertices whose |D| reached ``clip`` (the last guard)
    canonical_garment: torch.Tensor | None = None  # (S, T, N, 3) relaxed garment vertices, unposed


def _bending_pairs(faces: np.ndarray) -> np.ndarray:
    """(P, 2): for every interior edge, the two vertices opposite it in its two triangles (the
    ends of the distance constraint that resists bending across the edge)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    opp = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    key = np.sort(e, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, opp = key[order], opp[order]
    same = (key[1:] == key[:-1]).all(1)
    return np.stack([opp[:-1][same], opp[1:][same]], 1)


def _top_panel(body: BodyModel, g: Garment) -> np.ndarray:
    """(N,) bool: the top's torso panel; the top is the outer layer wherever top and bottom overlap."""
    return (g.top >= 0.5) & np.isin(body.part_labels, parts_of("torso", "pelvis"))


@dataclass
class _Setup:
    """What :meth:`Draper.drape` holds fixed over a sequence's frames (vertex-first (N, S, …)
    where the solver reads it)."""
    offset: torch.Tensor
    covered0: torch.Tensor
    free_v: torch.Tensor
    cov_v: torch.Tensor
    k_tether: torch.Tensor
    k_stretch: torch.Tensor
    k_compress: torch.Tensor
    k_bend: torch.Tensor
    L_edge: torch.Tensor
    L_bend: torch.Tensor
    anchor_has: torch.Tensor | None = None
    anchor_len: torch.Tensor | None = None
    anchor_rows: torch.Tensor | None = None
    anchor_skinned: torch.Tensor | None = None
    fold: dict | None = None
    interior: torch.Tensor | None = None
    deg_e: torch.Tensor | None = None


class Draper:
    """Drapes garments on one body model, batched over sequences (all of one length).

    The topology work (edges, bending pairs, ray neighbourhoods) is done once here."""

    def __init__(self, body: BodyModel, params: DrapeParams | None = None):
        self.body = body
        self.params = params or DrapeParams()
        f = body.faces.cpu().numpy()
        N = body.num_vertices
        topo = body.topology
        edges, bend = topo.edges, _bending_pairs(f)
        dev = body.device
        self.edges = torch.as_tensor(edges, device=dev)
        self.bend = torch.as_tensor(bend, device=dev)
        deg = np.bincount(edges.ravel(), minlength=N) + np.bincount(bend.ravel(), minlength=N)
        self.inv_deg = torch.as_tensor(1.0 / np.maximum(deg, 1), dtype=body.dtype, device=dev)
        # each ray's candidate garment vertices: its k-ring, padded with −1 to one width
        nb = topo.neighbours(self.params.sample_rings)
        cand = np.full((N, max(len(x) for x in nb)), -1, np.int64)
        for k, x in enumerate(nb):
            cand[k, :len(x)] = x
        self.cand = torch.as_tensor(cand, device=dev)
        tv = body.v_template.detach().cpu().numpy()
        el = np.linalg.norm(tv[edges[:, 0]] - tv[edges[:, 1]], axis=1)
        local = np.zeros(N)
        np.maximum.at(local, edges[:, 0], el)
        np.maximum.at(local, edges[:, 1], el)
        self.local_edge = torch.as_tensor(local, dtype=body.dtype, device=dev)

    # ---- one PBD solve ------------------------------------------------------------------
    @staticmethod
    def _distance_constraints(x, delta, i, j, rest, k_stretch, k_compress):
        """Jacobi step of distance constraints on vertex-first positions x (N, S, 3): adds each
        pair's half-corrections to ``delta`` (N, S, 3). Vertex-first keeps gathers and
        scatter-adds on contiguous rows, several times faster than batch-first on the CPU."""
        N, S, _ = x.shape
        x2 = x.reshape(N, S * 3)  # 2-D rows: index_select / index_add_ are much faster than x[i]
        d = (x2.index_select(0, j) - x2.index_select(0, i)).view(-1, S, 3)
        length = torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-9)
        C = length - rest
        k = torch.where(C > 0, k_stretch, k_compress)
        corr = ((0.5 * k * C / length) * d).view(-1, S * 3)
        delta2 = delta.view(N, S * 3)  # delta is a fresh contiguous (N, S, 3) buffer
        delta2.index_add_(0, i, corr)
        delta2.index_add_(0, j, corr, alpha=-1)

    def _anchors(self, garments: list[Garment], rest0: torch.Tensor, joints: torch.Tensor):
        """Per garment vertex, two anchors and the rest distances to them: for the top's torso
        panel the nearest sleeve vertex just outside the armhole (6–15 % of the
        way from shoulder to wrist, where the sleeve moves with the arm) on each side; for the
        bottom the nearest waistband vertex on each side. (S, N, 2) indices (−1: none) and
        (S, N, 2) rest distances."""
        parts = self.body.part_labels
        S, N = len(garments), self.body.num_vertices
        idx = torch.full((S, N, 2), -1, dtype=torch.int64)
        dist = torch.zeros(S, N, 2, dtype=rest0.dtype)
        r = rest0.detach().cpu().numpy()
        J = joints.detach().cpu().numpy()
        for s, g in enumerate(garments):
            left = r[s, :, 0] > 0
            torso_top = _top_panel(self.body, g)
            along = np.full(N, -1.0)
            for side, sel in (("left", left), ("right", ~left)):
                sh, wr = J[s, JOINT_NAMES.index(f"{side}_shoulder")], J[s, JOINT_NAMES.index(f"{side}_wrist")]
                along[sel] = ((r[s, sel] - sh) @ (wr - sh)) / ((wr - sh) @ (wr - sh))
            armhole = (g.top >= 0.5) & np.isin(parts, parts_of("upper_arm")) & (along > 0.06) & (along < 0.15)
            bottom_v = (g.bottom >= 0.5) & ~torso_top
            for k, side in enumerate((left, ~left)):
                for members, anchors in ((torso_top, armhole & side), (bottom_v, g.waistband & side)):
                    a = np.where(anchors)[0]
                    m = np.where(members)[0]
                    if len(a) == 0 or len(m) == 0:
                        continue
                    dd, j = cKDTree(r[s, a]).query(r[s, m])
                    idx[s, m, k] = torch.as_tensor(a[j])
                    dist[s, m, k] = torch.as_tensor(dd, dtype=rest0.dtype)
        return idx.to(rest0.device), dist.to(rest0.device)

    def drape(self, garments: list[Garment], betas, poses, keep_posed: bool = False, keep_canonical: bool = False,
              progress: bool = True, warm_start: bool = True) -> DrapeResult:
        """Drape S garments (one per sequence) on S shapes betas (S, 10) through poses (S, T, 72).
        Returns a :class:`DrapeResult`. The first frame starts from the rest garment skinned to its
        pose (sagged to the gravity–tether balance with ``sag_start``) and gets
        ``settle_iterations`` sweeps. With ``warm_start`` (SynthCAPE's way) every later frame starts
        from the previous frame's result carried to its pose and gets ``iterations`` sweeps; the
        defaults converge, so a warm frame is within a fraction of a millimetre of the same frame
        draped cold (with far fewer sweeps it would carry its sequence's history). Without
        ``warm_start`` every frame is draped as the first: a function of garment, body and pose only,
        whatever came before, at about twice the cost."""
        body, p = self.body, self.params
        S = len(garments)
        poses = torch.as_tensor(np.asarray(poses), dtype=body.dtype, device=body.device)
        if poses.ndim != 3 or poses.shape[0] != S or poses.shape[2] != 72:
            raise ValueError(f"poses must have shape ({S}, T, 72) for {S} garments, got {tuple(poses.shape)}")
        check_poses(poses.reshape(-1, 72).cpu().numpy())  # NaN or outside the joint limits: refuse
        betas = torch.as_tensor(np.asarray(betas), dtype=body.dtype, device=body.device).reshape(S, -1)
        T, N = poses.shape[1], body.num_vertices
        new = lambda *shape, dtype=body.dtype: torch.empty(S, T, *shape, dtype=dtype, device=body.device)  # noqa: E731
        disp, covered = new(N, 3), new(N, dtype=torch.bool)
        spikes, clipped = new(dtype=torch.int64), new(dtype=torch.int64)
        posed_all = new(N, 3) if keep_posed else None
        canon_all = new(N, 3) if keep_canonical else None
        with torch.no_grad():
            c = self._setup(garments, betas)
            canon_prev = None
            for t in tqdm(range(T), desc="draping", disable=not progress, leave=False):
                out = body(betas, poses[:, t])
                vb, A = out.vertices, out.vertex_transforms_3x4
                nb = vertex_normals(vb, body.faces)
                rest = out.canonical_vertices + c.offset[..., None] * vertex_normals(out.canonical_vertices, body.faces)
                x_skin = skin(rest, A)      # the rest garment in this pose: the pins, tethers and anchors
                cold = canon_prev is None or not warm_start
                x0 = (self._sagged(x_skin, c) if p.sag_start else x_skin) if cold else skin(canon_prev, A)
                x = self._relax(x0, x_skin, vb, nb, c, p.settle_iterations if cold else p.iterations)
                canon_prev = unskin(x.transpose(0, 1), A)
                if p.folds:  # the fold layer rides on the relaxed drape; the warm start does not see it
                    nbs = nb.transpose(0, 1)
                    x = x + self.fold_heights(x, c.fold) * nbs
                    x = x + (p.collision_margin - ((x - vb.transpose(0, 1)) * nbs).sum(-1, keepdim=True)).clamp_min(0) * nbs
                d, hit, clothed, spikes[:, t], clipped[:, t] = self._displacements(x.transpose(0, 1), vb, nb, A, c)
                disp[:, t], covered[:, t] = d, hit
                if keep_posed:
                    posed_all[:, t] = clothed
                if keep_canonical:
                    canon_all[:, t] = canon_prev
        return DrapeResult(disp, covered, spikes, posed=posed_all, canonical_garment=canon_all, clipped=clipped)

    def _setup(self, garments: list[Garment], betas) -> "_Setup":
        """Everything about S sequences that no frame changes: masks, stiffnesses, the rest
        garment's edge and bending lengths, the long-range anchors, the fold layer's constants."""
        body, p = self.body, self.params
        dt, dev = body.dtype, body.device
        S, N = len(garments), body.num_vertices
        stack = lambda name: torch.as_tensor(np.stack([getattr(x, name) for x in garments]), device=dev)  # noqa: E731
        factor = lambda name: torch.as_tensor([getattr(x.factors, name) for x in garments], dtype=dt,  # noqa: E731
                                              device=dev).reshape(1, S, 1)
        covered0, offset = stack("covered"), stack("offset").to(dt)
        # the waistband is pinned only where the bottom is the outer layer: where the top's hem
        # hangs over it, pinning would hold the shirt to the waist and stop it rising
        free = covered0 & ~(stack("waistband") & (stack("top") < 0.5))
        on_limb = torch.as_tensor(np.isin(body.part_labels, parts_of("upper_arm", "forearm", "thigh", "shin")), device=dev)
        zero = torch.zeros(S, 72, dtype=dt, device=dev)
        rest0 = body(betas, zero, displacements=offset[..., None] * vertex_normals(body.shaped(betas), body.faces)
                     ).canonical_vertices
        r0 = rest0.transpose(0, 1)  # vertex-first (N, S, 3) inside the solver
        e, b = self.edges, self.bend
        L_edge = torch.linalg.vector_norm(r0[e[:, 1]] - r0[e[:, 0]], dim=-1, keepdim=True)
        c = _Setup(
            offset=offset, covered0=covered0, free_v=free.transpose(0, 1)[..., None],
            cov_v=covered0.transpose(0, 1)[..., None],
            k_tether=torch.where(on_limb, p.sleeve_tether_stiffness, p.tether_stiffness).to(dt).reshape(-1, 1, 1),
            k_stretch=factor("stretch_stiffness"), k_compress=factor("compression_stiffness"),
            k_bend=factor("bending_stiffness"), L_edge=L_edge,
            L_bend=torch.linalg.vector_norm(r0[b[:, 1]] - r0[b[:, 0]], dim=-1, keepdim=True))
        if p.long_range:
            a_idx, a_len = self._anchors(garments, rest0, body.rest_joints(betas))
            c.anchor_has = a_idx.transpose(0, 1) >= 0                               # (N, S, 2)
            c.anchor_len = a_len.transpose(0, 1)[..., None]                          # (N, S, 2, 1)
            c.anchor_rows = (a_idx.transpose(0, 1).clamp_min(0) * S
                             + torch.arange(S, device=dev)[None, :, None]).reshape(-1)
            # the bottom hangs from the waistband's skinned rest position (the pin target, also
            # under a shirt), the top from its sleeves as they are now
            top_panel = torch.as_tensor(np.stack([_top_panel(body, x) for x in garments]), device=dev)
            c.anchor_skinned = ((stack("bottom") >= 0.5) & ~top_panel).transpose(0, 1)[..., None, None]  # (N, S, 1, 1)
        if p.folds:
            c.fold = self.fold_setup(garments, r0, L_edge, free[..., None], body.rest_joints(betas))
        # garment interior (for the spike count): the vertex and all its ring neighbours covered at rest
        bare = (~covered0).transpose(0, 1).to(dt)  # (N, S)
        nb_bare = torch.zeros_like(bare).index_add_(0, e[:, 0], bare[e[:, 1]]).index_add_(0, e[:, 1], bare[e[:, 0]])
        c.interior = ((nb_bare == 0) & (bare == 0)).transpose(0, 1)  # (S, N)
        c.deg_e = torch.bincount(e.reshape(-1), minlength=N).to(dt).clamp_min(1).reshape(1, N, 1)
        return c

    def _sagged(self, x_skin, c: "_Setup"):
        """The skinned rest garment x_skin (S, N, 3) moved to where gravity and the tether alone
        balance (the fixed point of 'fall by g, keep 1 − k of the offset': (1 − k) g / k, within
        the tether's length): the slowest mode of the relaxation, started at its end."""
        p = self.params
        k = c.k_tether.reshape(1, -1, 1)
        sag = torch.zeros_like(x_skin)
        sag[..., 1] = -(p.gravity_step * (1 - k) / k).clamp_max(p.tether)[..., 0]
        return torch.where(c.free_v.transpose(0, 1), x_skin + sag, x_skin)

    def _relax(self, x0, x_skin, vb, nb, c: "_Setup", iterations: int | None = None):
        """One frame's position-based dynamics from the warm start x0 (S, N, 3): ``iterations``
        Jacobi sweeps of gravity, stretch/compression and bending constraints, the pins, the
        long-range anchors, the tethers to the skinned rest garment x_skin and the collision
        with the posed body (vb, nb). Returns vertex-first positions (N, S, 3)."""
        p = self.params
        N, S = x0.shape[1], x0.shape[0]
        ei, ej, bi, bj = self.edges[:, 0], self.edges[:, 1], self.bend[:, 0], self.bend[:, 1]
        xs, vbs, nbs = (t_.transpose(0, 1).contiguous() for t_ in (x_skin, vb, nb))
        x = x0.transpose(0, 1).contiguous()
        fixed = torch.where(c.cov_v, xs, vbs)
        down = torch.zeros(1, 1, 3, dtype=x.dtype, device=x.device)
        down[..., 1] = -p.gravity_step
        inv_deg = self.inv_deg.reshape(-1, 1, 1)
        if p.long_range:
            anchor_skinned = xs.reshape(-1, 3).index_select(0, c.anchor_rows).reshape(N, S, 2, 3)
        for _ in range(p.iterations if iterations is None else iterations):
            x = x + down
            delta = torch.zeros(x.shape, dtype=x.dtype, device=x.device)
            self._distance_constraints(x, delta, ei, ej, c.L_edge, c.k_stretch, c.k_compress)
            self._distance_constraints(x, delta, bi, bj, c.L_bend, c.k_bend, c.k_bend)
            x = x + p.relax * delta * inv_deg
            x = torch.where(c.free_v, x, fixed)  # pins first: anchors must not be dragged
            if p.long_range:  # long-range attachments: at most the rest distance from each anchor
                anchors = torch.where(c.anchor_skinned, anchor_skinned,
                                      x.reshape(-1, 3).index_select(0, c.anchor_rows).reshape(N, S, 2, 3))
                for k in range(2):
                    anchor = anchors[:, :, k]
                    d = x - anchor
                    dl = torch.linalg.vector_norm(d, dim=-1, keepdim=True)
                    over = (dl > c.anchor_len[:, :, k]) & c.anchor_has[:, :, k, None]
                    x = torch.where(over, anchor + d * (c.anchor_len[:, :, k] / dl.clamp_min(1e-9)), x)
            off = (x - xs) * (1 - c.k_tether)  # tethers: a soft pull and a hard limit
            dist = torch.linalg.vector_norm(off, dim=-1, keepdim=True)
            x = xs + off * (p.tether / dist.clamp_min(p.tether))
            depth = ((x - vbs) * nbs).sum(-1, keepdim=True)  # collision with the body
            x = x + (p.collision_margin - depth).clamp_min(0) * nbs
            x = torch.where(c.free_v, x, fixed)
        return x

    def _displacements(self, x, vb, nb, A, c: "_Setup"):
        """The relaxed garment x (S, N, 3) as CAPE's canonical displacements: re-sampled on each
        body vertex's normal ray, unposed (singular values floored), spikes counted and clipped.
        Returns (D (S, N, 3), covered (S, N), the clothed mesh the body model gives back from D,
        spikes (S,), clipped (S,))."""
        p = self.params
        e = self.edges
        s, hit = self._sample_on_rays(x, vb, nb, c.covered0)
        d = self._unpose_offsets(A[..., :3], s[..., None] * nb)
        mag = d.norm(dim=-1, keepdim=True)
        ring_mean = torch.zeros_like(d).index_add_(1, e[:, 0], d[:, e[:, 1]]).index_add_(1, e[:, 1], d[:, e[:, 0]]) / c.deg_e
        spikes = (((d - ring_mean).norm(dim=-1) > p.spike) & c.interior).sum(1)
        clipped = (mag[..., 0] > p.clip).sum(1)
        d = d * (p.clip / mag.clamp_min(p.clip))
        clothed = vb + (A[..., :3] @ d[..., None])[..., 0]  # what the body model gives back from D
        return d, hit, clothed, spikes, clipped

    def _unpose_offsets(self, A3, off):
        """Canonical displacements d with A3 · d = off (S, N, 3) for blended transforms A3
        (S, N, 3, 3), their singular values floored at ``min_singular``: exact where the blend is
        a rotation, bounded (at most 1/min_singular times the offset) where it is near-singular."""
        U, sv, Vh = torch.linalg.svd(A3)
        y = (U.transpose(-1, -2) @ off[..., None])[..., 0] / sv.clamp_min(self.params.min_singular)
        return (Vh.transpose(-1, -2) @ y[..., None])[..., 0]

    # ---- the fold layer -----------------------------------------------------------------
    def fold_setup(self, garments: list[Garment], r0, L_edge, free, joints):
        """Per-sequence constants of the fold layer: rest-edge directions, the reference
        direction that orients each vertex's compression axis (along the limb on arms and legs,
        up on the torso), the garments' wavelength, phase, sharpness, softness and phase field."""
        body, dev, dt = self.body, self.body.device, self.body.dtype
        S, N = len(garments), body.num_vertices
        e = self.edges
        d = (r0[e[:, 1]] - r0[e[:, 0]]) / L_edge  # (E, S, 3)
        dd = (d[..., :, None] * d[..., None, :]).reshape(len(e), S * 9)
        deg = torch.bincount(e.reshape(-1), minlength=N).to(dt).clamp_min(1).reshape(N, 1)
        parts = body.part_labels
        ref = torch.zeros(N, 3, dtype=dt, device=dev)
        ref[:, 1] = 1.0
        x0 = body.v_template[:, 0]
        arm = torch.as_tensor(np.isin(parts, parts_of("upper_arm", "forearm", "hand")), device=dev)
        leg = torch.as_tensor(np.isin(parts, parts_of("thigh", "shin", "foot")), device=dev)
        ref[arm] = torch.stack([torch.sign(x0[arm]), torch.zeros_like(x0[arm]), torch.zeros_like(x0[arm])], 1).to(dt)
        ref[leg, 1] = -1.0
        fac = lambda n: torch.as_tensor([getattr(g.factors, n) for g in garments], dtype=dt, device=dev).reshape(1, S, 1)
        warp = torch.as_tensor(np.stack([g.fold_warp if g.fold_warp is not None else np.zeros(N) for g in garments], 1),
                               dtype=dt, device=dev)[..., None]  # (N, S, 1)
        # the phase is measured from the vertex's own joint (its largest skinning weight), so that a
        # small turn of the compression axis moves the fold lines by little
        own = body.weights.argmax(1)
        local = r0 - joints.transpose(0, 1)[own]  # (N, S, 3)
        return dict(dd=dd, deg=deg, ref=ref[:, None], lam=fac("fold_wavelength"), phase=fac("fold_phase"),
                    sharp=fac("fold_sharpness"), soft=fac("softness"), warp=warp, r0=local, L=L_edge,
                    free=(free.transpose(0, 1) | torch.zeros(N, S, 1, dtype=torch.bool, device=dev)),
                    cov=torch.as_tensor(np.stack([g.covered for g in garments], 1), device=dev)[..., None])

    def principal_compression(self, x, fold):
        """The relaxed garment's principal compressive strain (N, S) and its direction (N, S, 3,
        in the canonical rest frame), from vertex-first positions x (N, S, 3): each edge's
        compression max(0, 1 − length / rest length) spread as ε · d dᵀ over its two vertices
        (d the rest edge direction), normalised by the vertex's edge count / 2, smoothed."""
        e = self.edges
        N, S, _ = x.shape
        x2 = x.reshape(N, S * 3)
        dx = (x2.index_select(0, e[:, 1]) - x2.index_select(0, e[:, 0])).view(-1, S, 3)
        c = (1 - torch.linalg.vector_norm(dx, dim=-1, keepdim=True) / fold["L"]).clamp_min(0)  # (E, S, 1)
        Te = (fold["dd"].view(-1, S, 9) * c).reshape(-1, S * 9)
        Tv = torch.zeros(N, S * 9, dtype=x.dtype, device=x.device)
        Tv.index_add_(0, e[:, 0], Te)
        Tv.index_add_(0, e[:, 1], Te)
        Tv = Tv * (2 / fold["deg"])
        for _ in range(self.params.fold_smoothing):
            nbr = torch.zeros_like(Tv)
            nbr.index_add_(0, e[:, 0], Tv.index_select(0, e[:, 1]))
            nbr.index_add_(0, e[:, 1], Tv.index_select(0, e[:, 0]))
            Tv = 0.5 * Tv + 0.5 * nbr / fold["deg"]
        w, V = torch.linalg.eigh(Tv.view(N, S, 3, 3))
        u = V[..., 2]
        u = u * torch.where((u * fold["ref"]).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(u.dtype)
        return w[..., 2], u

    def fold_amplitude(self, eps, fold):
        """(N, S, 1) fold amplitude for principal compressive strains eps (N, S):
        gain · softness · (λ/π) · √(ε − threshold), capped at ``fold_max`` (a sinusoid of
        amplitude a and wavelength λ is longer than its chord by (π a / λ)²: the excess length a
        compression ε must hide)."""
        p = self.params
        return (p.fold_gain * fold["soft"] * fold["lam"] / np.pi * (eps[..., None] - p.fold_threshold).clamp_min(0).sqrt()
                ).clamp_max(p.fold_max)

    def fold_heights(self, x, fold):
        """The fold layer's height along the body normal (N, S, 1) for vertex-first relaxed
        garment positions x (N, S, 3): folds run across the principal compression direction u,
        h = a · (2 q − 1) with q = ((1 + sin θ) / 2)^(1 + 2·sharpness) (sharp ridges for sharp
        fabrics), θ = 2π (r₀·u / λ + phase) + the garment's phase field, and the amplitude
        a = gain · softness · (λ/π) · √(ε − threshold) that a strip buckled at wavelength λ needs
        to absorb a compression ε, capped at ``fold_max``; zero off the garment."""
        eps, u = self.principal_compression(x, fold)
        lam = fold["lam"]
        a = self.fold_amplitude(eps, fold)
        theta = 2 * np.pi * ((fold["r0"] * u).sum(-1, keepdim=True) / lam + fold["phase"]) + fold["warp"]
        q = ((1 + torch.sin(theta)) / 2) ** (1 + 2 * fold["sharp"])
        return a * (2 * q - 1) * (fold["cov"] & fold["free"])

    def _sample_on_rays(self, x, vb, nb, garment_mask):
        """Distance along each body vertex's normal ray to the relaxed garment surface, from the
        garment vertices in the vertex's neighbourhood (a kernel average of their along-ray
        coordinates, weighted by their distance to the ray); a ray with no garment vertex within
        ``sample_radius`` edge lengths is bare skin."""
        p = self.params
        cand = self.cand  # (N, K), −1 padded
        valid = cand >= 0
        c = cand.clamp_min(0)
        S, N, K = x.shape[0], cand.shape[0], cand.shape[1]
        xc = x.index_select(1, c.reshape(-1)).reshape(S, N, K, 3)
        rel = xc - vb[:, :, None]
        along = (rel * nb[:, :, None]).sum(-1)
        perp = (rel - along[..., None] * nb[:, :, None]).norm(dim=-1)
        h = (p.sample_radius * self.local_edge)[None, :, None]
        gm = garment_mask.index_select(1, c.reshape(-1)).reshape(S, N, K)
        ok = valid[None] & gm & (along > -0.01)
        w = torch.exp(-(perp / (0.5 * h)) ** 2) * ok
        hit = ((perp < h) & ok).any(-1)
        s = (w * along).sum(-1) / w.sum(-1).clamp_min(1e-12)
        # deep inside the garment (every neighbour a garment vertex) a ray always meets it: where
        # the kernel finds nothing (tips such as the nipples, where neighbours' normals fan out)
        # fall back to the vertex's own offset along its normal
        interior = (gm | ~valid[None]).all(-1)
        own = ((x - vb) * nb).sum(-1)
        s = torch.where(hit, s, torch.where(interior, own, torch.zeros_like(s)))
        hit = hit | interior
        s = torch.where(hit, s.clamp_min(p.collision_margin), torch.zeros_like(s))
        return s, hit


def quality_report(spec, n_frames: int = 18, progress: bool = False, params: DrapeParams | None = None) -> dict:
    """Measured quality of the drape, on probe sequences of every outfit (average shape, lateral
    arm raises from arms down to arms up): the mean front-hem rise in the canonical pose with
    arms raised against lowered (a shirt must rise ≥ 2 cm), the fraction of garment vertices
    more than 2 mm inside the posed body (< 1 %), the fraction of flipped garment triangles
    (< 3 %), the spikes and the clipped vertices. ``spec`` needs ``sim_body`` and ``seed``. The
    measures of detail of a generated set are :func:`cape_lite.data.detail.detail_measures`."""
    import trimesh
    body = load_body(spec.sim_body)
    rng = np.random.default_rng(spec.seed + 12345)
    garments = [make_garment(body, np.zeros(10), sample_factors(o, rng)) for o in CLOTHING_TYPES]
    # arms down and held, raised, then held up: each hold lets the drape settle
    k = n_frames // 3
    up = motion_sequence("arm_raise", k + 1, fps=2 * k, cycles_per_second=1.0)
    pose = np.concatenate([np.repeat(up[:1], k, 0), up[1:], np.repeat(up[-1:], n_frames - 2 * k, 0)])
    poses = np.repeat(pose[None], len(CLOTHING_TYPES), 0)
    r = Draper(body, params).drape(garments, np.zeros((len(CLOTHING_TYPES), 10)), poses, keep_posed=True, keep_canonical=True,
                           progress=progress)
    faces = body.faces.numpy()
    rest = body(torch.zeros(1, 10), torch.zeros(1, 72)).vertices[0].numpy()
    rises, inside, flipped, n_cov, n_faces = [], 0, 0, 0, 0
    for s, g in enumerate(garments):
        front_hem = g.hem & (rest[:, 2] > 0.0)
        if front_hem.any():
            y = r.canonical_garment[s, :, front_hem, 1].double().numpy().mean(1)
            rises.append(float(y[-1] - y[k - 1]))  # settled arms up − settled arms down
        with torch.no_grad():
            posed_body = body(torch.zeros(n_frames, 10), torch.as_tensor(poses[s], dtype=torch.float32)).vertices.numpy()
        for t in (k - 1, (n_frames + k) // 2, n_frames - 1):
            cov = r.covered[s, t].numpy()
            bm = trimesh.Trimesh(posed_body[t], faces, process=False)
            clothed = r.posed[s, t].numpy()
            pts = clothed[cov]
            closest, _, tri = trimesh.proximity.closest_point(bm, pts)
            signed = ((pts - closest) * bm.face_normals[tri]).sum(1)
            inside += int((signed < -0.002).sum())
            n_cov += int(cov.sum())
            cm = trimesh.Trimesh(clothed, faces, process=False)
            fcov = cov[faces].all(1)
            flipped += int(((cm.face_normals[fcov] * bm.face_normals[fcov]).sum(1) < 0).sum())
            n_faces += int(fcov.sum())
    return {
        "front_hem_rise_cm": {o: round(100 * x, 2) for o, x in zip(CLOTHING_TYPES, rises)},
        "front_hem_rise_cm_mean": round(100 * float(np.mean(rises)), 2) if rises else None,
        "inside_body_fraction": round(inside / max(n_cov, 1), 5),
        "flipped_triangle_fraction": round(flipped / max(n_faces, 1), 5),
        "probe_spikes": int(r.spikes.sum()),
        "probe_clipped": int(r.clipped.sum()),
    }
