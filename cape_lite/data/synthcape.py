"""SynthCAPE: the course's own clothing dataset — garments drawn per sequence, draped through a
motion by the physics-lite solver (:mod:`cape_lite.data.drape`), stored as canonical displacements
in the packed format (:mod:`cape_lite.data.datasets`), and cached by content.

Taught in ``notebooks/02_clothing_as_displacements.ipynb``.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..body.smpl import BodyModel, body_hash, load_body_cached
from ..config import data_path
from .clothing import CLOTHING_TYPES
from .datasets import ClothingData, DatasetError, load, pack
from ..body.poses import MOTIONS

__all__ = ["SYNTH_VERSION", "SynthSpec", "synthesize", "synthcape_path", "make_synthcape", "load_sample", "SAMPLE_PATH",
           "detail_measures", "format_detail_measures", "DETAIL_TARGETS"]

SYNTH_VERSION = 3  # bump whenever drape/garments/poses change what a spec generates (3: fold layer, issue 11)


@dataclass(frozen=True)
class SynthSpec:
    """What a SynthCAPE dataset is made of. Simulated on ``sim_body`` and stored on
    ``out_body`` (D transferred barycentrically in the canonical pose)."""

    sequences_per_outfit: int = 32
    frames: int = 40
    batch: int = 32
    fps: float = 15.0
    seed: int = 0
    sim_body: str = "openbody-7k"
    out_body: str = "openbody-2k"

    @staticmethod
    def from_profile(profile=None, seed: int = 0) -> "SynthSpec":
        from ..config import get_profile
        p = get_profile(profile) if not hasattr(profile, "synth_frames") else profile
        return SynthSpec(sequences_per_outfit=p.synth_sequences, frames=p.synth_frames, batch=p.synth_batch, seed=seed,
                         out_body=p.model_body)


def _transfer_weights(src: BodyModel, dst: BodyModel):
    """Barycentric weights of each dst template vertex's closest point on the src template."""
    from ..mesh.geometry import barycentric_closest_points
    return barycentric_closest_points(src.v_template.double().cpu().numpy(), src.faces.cpu().numpy(),
                                      dst.v_template.double().cpu().numpy())


def _sequence_plan(spec: SynthSpec):
    """Every sequence's outfit, shape, garment factors and motion, drawn from one seeded RNG."""
    from .garments import sample_factors
    rng = np.random.default_rng(spec.seed)
    motions = sorted(MOTIONS)
    plan = []
    for o in CLOTHING_TYPES:
        for _ in range(spec.sequences_per_outfit):
            betas = np.zeros(10)
            betas[:4] = rng.normal(0, [1.0, 1.0, 0.8, 0.5])
            m = motions[len(plan) % len(motions)] if spec.sequences_per_outfit * 4 >= len(motions) else motions[rng.integers(len(motions))]
            plan.append(dict(outfit=o, betas=np.clip(betas, -2.5, 2.5), factors=sample_factors(o, rng), motion=m,
                             # each garment is seen over most of a motion cycle, whatever the length
                             amplitude=float(rng.uniform(0.7, 1.1)),
                             speed=float(rng.uniform(0.55, 0.95)) * spec.fps / max(spec.frames - 1, 1),
                             side=str(rng.choice(["left", "right", "both"])) if MOTIONS[m].sided else "both",
                             phase0=float(rng.uniform(0, 1))))
    return plan


def synthesize(spec: SynthSpec, progress: bool = True, params=None) -> dict:
    """Simulate SynthCAPE: returns the arrays for :func:`pack` (on ``spec.out_body``) and a
    quality report. Deterministic on CPU for a given spec. ``params``: the drape's
    :class:`~cape_lite.data.drape.DrapeParams` (default ones when None; for experiments — the cache
    key assumes the defaults)."""
    from tqdm.auto import tqdm
    from .garments import make_garment
    from ..body.poses import motion_sequence
    from .drape import Draper
    torch.manual_seed(spec.seed)
    sim = load_body_cached(spec.sim_body)
    out = load_body_cached(spec.out_body) if spec.out_body != spec.sim_body else sim
    tidx, tw = _transfer_weights(sim, out) if out is not sim else (None, None)
    plan = _sequence_plan(spec)
    draper = Draper(sim, params)
    T = spec.frames
    chunks = {k: [] for k in ("disp", "covered", "pose", "betas")}
    spikes, clipped = [], []
    bar = tqdm(total=len(plan) * T, desc="SynthCAPE frames", disable=not progress)
    for s0 in range(0, len(plan), spec.batch):
        part = plan[s0:s0 + spec.batch]
        garments = [make_garment(sim, q["betas"], q["factors"]) for q in part]
        poses = np.stack([motion_sequence(q["motion"], T, fps=spec.fps, cycles_per_second=q["speed"],
                                          amplitude=q["amplitude"], side=q["side"], phase0=q["phase0"]) for q in part])
        betas = np.stack([q["betas"] for q in part])
        r = draper.drape(garments, betas, poses, progress=False)
        D, cov = r.disp.double().cpu().numpy(), r.covered.cpu().numpy()
        if tidx is not None:
            D = np.einsum("nk,stnkc->stnc", tw, D[:, :, tidx])
            cov = np.einsum("nk,stnk->stn", tw, cov[:, :, tidx].astype(np.float64)) >= 0.5
        chunks["disp"].append(D.astype(np.float32))
        chunks["covered"].append(cov)
        chunks["pose"].append(poses)
        chunks["betas"].append(np.repeat(betas[:, None], T, 1))
        spikes.append(r.spikes.cpu().numpy())
        clipped.append(r.clipped.cpu().numpy())
        bar.update(len(part) * T)
    bar.close()
    S = len(plan)
    arrays = dict(
        disp=np.concatenate(chunks["disp"]).reshape(S * T, out.num_vertices, 3),
        covered=np.concatenate(chunks["covered"]).reshape(S * T, out.num_vertices),
        pose=np.concatenate(chunks["pose"]).reshape(S * T, 72),
        betas=np.concatenate(chunks["betas"]).reshape(S * T, 10),
        outfit=np.repeat([q["outfit"] for q in plan], T),
        seq_id=np.repeat(np.arange(S), T),
        motion=np.repeat([q["motion"] for q in plan], T),
        frame=np.tile(np.arange(T), S),
        garment_factors={k: np.repeat([q["factors"].as_dict()[k] for q in plan], T) for k in plan[0]["factors"].as_dict()},
    )
    spikes, clipped = np.concatenate(spikes), np.concatenate(clipped)
    step = np.linalg.norm(np.diff(arrays["disp"].reshape(S, T, -1, 3), axis=1), axis=-1)
    report = {"frames": S * T, "sequences": S, "clipped_spikes": int(clipped.sum()), "spikes": int(spikes.sum()),
              "frames_with_spikes": int((spikes > 0).sum()),
              "frame_to_frame_change_mm": {"mean": round(float(step.mean() * 1000), 3),
                                           "p99": round(float(np.percentile(step, 99) * 1000), 2)} if T > 1 else None}
    return {"arrays": arrays, "report": report, "plan": plan, "body": out}


def synthcape_path(spec: SynthSpec) -> Path:
    """Where the dataset of a spec is cached: ``cache_dir()/synthcape/<key>.npz``."""
    from ..config import cache_dir
    from .drape import DrapeParams
    key = json.dumps({**spec.__dict__, "version": SYNTH_VERSION, "drape": asdict(DrapeParams()),
                      "sim": body_hash(load_body_cached(spec.sim_body))[:16],
                      "out": body_hash(load_body_cached(spec.out_body))[:16]}, sort_keys=True)
    return cache_dir() / "synthcape" / f"synthcape-{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"


def make_synthcape(spec: SynthSpec, path=None, force: bool = False, report: bool = False, progress: bool = True):
    """Generate (or reuse from the cache) a SynthCAPE dataset; returns (path, ClothingData).
    A second call with the same spec reuses the file; an interrupted run leaves the old file
    or none (atomic write)."""
    path = Path(path) if path is not None else synthcape_path(spec)
    if path.exists() and not force:
        try:
            return path, load(path, load_body_cached(spec.out_body))
        except DatasetError:
            pass  # a damaged cache entry is rebuilt
    from .drape import DrapeParams
    res = synthesize(spec, progress=progress)
    if report:
        from .drape import quality_report
        res["report"].update(quality_report(spec, progress=progress))
    a = res["arrays"]
    res["report"]["detail"] = detail_measures(_in_memory(a, res["report"]), res["body"])
    print(f"SynthCAPE v{SYNTH_VERSION}: {res['report']['sequences']} sequences × {spec.frames} frames on "
          f"{spec.out_body}, detail measures:\n" + format_detail_measures(res["report"]["detail"]))
    pack(path, disp=a["disp"], pose=a["pose"], betas=a["betas"], outfit=a["outfit"], seq_id=a["seq_id"],
         motion=a["motion"], frame=a["frame"], body=res["body"], garment_factors=a["garment_factors"],
         covered=a["covered"], meta={"generator": "cape_lite SynthCAPE", "version": SYNTH_VERSION,
                                     "spec": spec.__dict__, "drape": asdict(DrapeParams()), "seed": spec.seed,
                                     "quality": res["report"]})
    return path, load(path, res["body"])


def _in_memory(a: dict, report: dict) -> ClothingData:
    """The arrays of :func:`synthesize` as a :class:`ClothingData` without writing them."""
    from .clothing import clothing_one_hot
    from ..body.poses import pose_condition
    return ClothingData(disp=a["disp"], pose=a["pose"].astype(np.float32),
                        rot=pose_condition(torch.as_tensor(a["pose"])).numpy().astype(np.float32),
                        clo_label=clothing_one_hot(list(a["outfit"])).numpy().astype(np.float32),
                        betas=a["betas"].astype(np.float32), seq_id=a["seq_id"].astype(np.int64),
                        motion=np.asarray(a["motion"]), frame=a["frame"].astype(np.int64), covered=a["covered"],
                        meta={"generator": {"quality": report}})


SAMPLE_PATH = data_path("synthcape", "synthcape-sample.npz")


def load_sample() -> ClothingData:
    """The small SynthCAPE sample shipped in ``data_samples/synthcape/`` (the ``ci`` spec:
    8 sequences × 6 frames on openbody-2k, simulated on openbody-7k), with its quality report
    in ``meta['generator']['quality']``: notebooks can start without simulating."""
    return load(SAMPLE_PATH, load_body_cached("openbody-2k"))


# --------------------------------------------------------------------------------------
# detail measures: is there anything in the data a linear basis cannot hold?
# --------------------------------------------------------------------------------------
def _laplacian_basis(body: BodyModel):
    """(λ, U, W): the normalised graph Laplacian's spectrum and eigenvectors of the body mesh
    (:func:`cape_lite.data.detail.spectral_basis`, computed once per mesh) and its adjacency."""
    from .detail import spectral_basis
    basis = spectral_basis(body.faces, body.num_vertices)
    return basis.eigenvalues, basis.eigenvectors, body.topology.adjacency


def detail_measures(data: ClothingData, body: BodyModel | None = None, n_components: int = 18,
                    cutoff: float = 0.2, max_frames: int = 2048, seed: int = 0, clip: float = 0.08) -> dict:
    """The measures of detail of issue 11, on a packed dataset (taught in notebook 02):

    - ``pca18_heldout_explained``: variance of the held-out sequences (test + unseen pose of
      :func:`cape_lite.data.splits.split`) explained by a PCA of ``n_components`` fitted on the train
      sequences (CAPE's PCA baseline, by a randomised SVD; low means detail a linear basis cannot hold);
    - ``pose_share``: the within-sequence share of the variance of D (one garment, one shape:
      what pose moves), Σ|D − D̄_seq|² / Σ|D − D̄|²;
    - ``highpass_share``: the share of the normal offset's variation across frames (per-vertex
      mean removed) in the modes of the body's normalised graph Laplacian with λ > ``cutoff``,
      and ``highpass_near_boundary``: the part of that high-pass energy on vertices within one
      ring of the frame's garment boundary (covered / bare);
    - ``fold_amplitude_mm``: per body part, the 95th percentile over garment-interior vertices
      (two rings from any boundary) of the
      high-passed normal offset of each frame (the folds' half peak-to-trough);
    - ``pose_range_deg``: per sequence, the largest rotation of any clothing joint away from the
      sequence's first frame (median and 10th/90th percentile over sequences);
    - ``pose_blind_error_mm``: mean per-vertex error of predicting every frame by its sequence's
      first frame (all vertices, frames after the first): what a model that ignores pose scores;
    - ``spikes``: stored vertices whose |D| sits at the generator's clip (``clip``, m: a clipped
      spike), garment-interior vertices more than 2 cm from the mean of their ring neighbours'
      D, and what the generator reported clipping.

    At most ``max_frames`` frames (whole sequences, drawn with ``seed``) enter the Laplacian and
    amplitude measures."""
    from ..body.smpl import PART_NAMES
    from .splits import split
    from scipy.spatial.transform import Rotation
    if body is None:
        body = load_body_cached(data.meta.get("body", {}).get("name", "openbody-2k")) \
            if isinstance(data.meta.get("body"), dict) else load_body_cached("openbody-2k")
    if body.num_vertices != data.num_vertices:
        raise DatasetError(f"detail_measures: the body has {body.num_vertices} vertices, the data {data.num_vertices}")
    D = data.disp.astype(np.float64)
    M, N = D.shape[:2]
    seqs = data.sequences()
    out = {"frames": int(M), "sequences": len(seqs)}
    # PCA on held-out sequences
    try:
        sp_ = split(data)
        tr, ho = sp_["train"], np.concatenate([sp_["test"], sp_["unseen_pose"]])
    except DatasetError:
        tr, ho = np.arange(M), np.arange(0)
    if len(ho) and len(tr) > n_components:
        X = torch.as_tensor(D[tr].reshape(len(tr), -1))
        mu = X.mean(0)
        g = torch.Generator().manual_seed(seed)
        # randomised SVD (a few power iterations): the leading components of thousands of frames in seconds
        Q = torch.linalg.qr((X - mu).T @ torch.randn(len(tr), n_components + 16, dtype=X.dtype, generator=g))[0]
        for _ in range(4):
            Q = torch.linalg.qr((X - mu).T @ ((X - mu) @ Q))[0]
        _, _, Vt = torch.linalg.svd((X - mu) @ Q, full_matrices=False)
        B = (Q @ Vt.T[:, :n_components]).T.numpy()
        mu = mu.numpy()
        Y = D[ho].reshape(len(ho), -1) - mu
        R = Y - (Y @ B.T) @ B
        out["pca18_heldout_explained"] = round(float(1 - (R ** 2).sum() / (Y ** 2).sum()), 4)
    else:
        out["pca18_heldout_explained"] = None
    # pose (within-sequence) share and the pose-blind predictor
    tot = ((D - D.mean(0)) ** 2).sum()
    within, blind, nb = 0.0, 0.0, 0
    ranges = []
    rot = Rotation.from_rotvec
    from ..body.smpl import CLOTHING_JOINTS
    cj = list(CLOTHING_JOINTS)
    for idx in seqs.values():
        Ds = D[idx]
        within += ((Ds - Ds.mean(0)) ** 2).sum()
        if len(idx) > 1:
            blind += np.linalg.norm(Ds[1:] - Ds[:1], axis=-1).sum()
            nb += (len(idx) - 1) * N
        P = data.pose[idx].reshape(len(idx), 24, 3)[:, cj].astype(np.float64)
        R0 = rot(np.repeat(P[:1], len(idx), 0).reshape(-1, 3))
        ang = (R0.inv() * rot(P.reshape(-1, 3))).magnitude().reshape(len(idx), -1)
        ranges.append(np.degrees(ang.max()))
    out["pose_share"] = round(float(within / max(tot, 1e-30)), 4)
    out["pose_blind_error_mm"] = round(float(1000 * blind / max(nb, 1)), 3)
    ranges = np.asarray(ranges)
    out["pose_range_deg"] = {"median": round(float(np.median(ranges)), 1),
                             "p10": round(float(np.percentile(ranges, 10)), 1),
                             "p90": round(float(np.percentile(ranges, 90)), 1)}
    # Laplacian measures on the normal offset
    rng = np.random.default_rng(seed)
    ids = list(seqs)
    rng.shuffle(ids)
    take, n = [], 0
    for s in ids:
        if n >= max_frames:
            break
        take.append(seqs[s])
        n += len(seqs[s])
    take = np.sort(np.concatenate(take))
    lam, U, W = _laplacian_basis(body)
    with torch.no_grad():
        from ..mesh.geometry import vertex_normals
        nrm = vertex_normals(body.v_template[None].double(), body.faces)[0].cpu().numpy()
    o = (D[take] * nrm).sum(-1)                       # (F, N) normal offset
    var = o - o.mean(0)
    hp = U[:, lam > cutoff]
    var_hp = (var @ hp) @ hp.T
    e_all, e_hp = float((var ** 2).sum()), float((var_hp ** 2).sum())
    out["highpass_share"] = round(e_hp / max(e_all, 1e-30), 4)
    if data.covered is not None:
        cov = data.covered[take].astype(np.float64)
        # boundary: a vertex whose ring holds both covered and bare vertices (in that frame)
        deg = np.asarray(W.sum(1)).ravel()
        frac = (cov @ W.T) / np.maximum(deg, 1)         # covered share of the neighbours
        boundary = ((frac > 0) & (frac < 1)) | ((cov > 0.5) & (frac == 0)) | ((cov < 0.5) & (frac == 1))
        out["highpass_near_boundary"] = round(float((var_hp ** 2 * boundary).sum() / max(e_hp, 1e-30)), 4)
        out["boundary_vertex_fraction"] = round(float(boundary.mean()), 4)
        # garment interior for the fold amplitudes: the vertex and its two rings all covered
        W2 = ((W @ W + W) > 0).astype(np.float64)
        interior = (cov > 0.5) & ((cov @ W2.T) >= np.asarray(W2.sum(1)).ravel() - 0.5)
    else:
        cov, out["highpass_near_boundary"] = None, None
    folds = np.abs((o @ hp) @ hp.T)                   # per-frame high-passed normal offset
    parts = body.part_labels
    amp = {}
    if parts is not None:
        for k, name in enumerate(PART_NAMES):
            m = (parts == k)[None] & (interior if cov is not None else True)
            if m.sum() > 50:
                amp[name] = round(float(1000 * np.percentile(folds[np.broadcast_to(m, folds.shape)], 95)), 2)
    out["fold_amplitude_mm"] = amp
    mag = np.linalg.norm(D, axis=-1)
    rows = W.multiply(1 / np.maximum(np.asarray(W.sum(1)), 1)).tocsr()
    dev = 0
    for s in range(0, M, 256):
        Dm = D[s:s + 256]
        F = len(Dm)
        nbm = (rows @ Dm.transpose(1, 0, 2).reshape(N, F * 3)).reshape(N, F, 3).transpose(1, 0, 2)
        far = np.linalg.norm(Dm - nbm, axis=-1) > 0.02
        if data.covered is not None:  # a hem's step from cloth to skin is not a spike
            c = data.covered[s:s + 256].astype(np.float64)
            far &= (c @ W.T >= np.asarray(W.sum(1)).ravel() - 0.5) & (c > 0.5)
        dev += int(far.sum())
    gen = data.meta.get("generator", {}) if isinstance(data.meta.get("generator"), dict) else {}
    out["spikes"] = {"clipped": int((mag > clip - 1e-5).sum()), "interior_outliers_2cm": dev,
                     "clipped_in_generation": (gen.get("quality") or {}).get("clipped_spikes")}
    return out


DETAIL_TARGETS = {"pca18_heldout_explained": ("≤", 0.85), "pose_share": ("≥", 0.10), "highpass_share": ("≥", 0.20),
                  "highpass_near_boundary": ("<", 1 / 3), "pose_blind_error_mm": ("≥", 2.0)}


def format_detail_measures(m: dict) -> str:
    """The detail measures as a short table with issue 11's targets (✓/✗)."""
    lines = [f"{'measure':34s} {'value':>10s}  target"]
    for k, (op, t) in DETAIL_TARGETS.items():
        v = m.get(k)
        ok = v is not None and {"≤": v <= t, "≥": v >= t, "<": v < t}[op]
        lines.append(f"{k:34s} {v if v is not None else '—':>10}  {op} {t:.3g} {'✓' if ok else '✗'}")
    sp_ = m["spikes"]
    lines.append(f"{'clipped spikes (stored)':34s} {sp_['clipped']:>10}  = 0 {'✓' if sp_['clipped'] == 0 else '✗'}")
    lines.append(f"{'clipped in generation':34s} {str(sp_['clipped_in_generation']):>10}")
    lines.append(f"{'interior outliers (> 2 cm)':34s} {sp_['interior_outliers_2cm']:>10}")
    pr = m["pose_range_deg"]
    lines.append(f"{'pose range per sequence (deg)':34s} {pr['median']:>10}  (p10 {pr['p10']}, p90 {pr['p90']})")
    lines.append("fold amplitude p95 (mm): " + ", ".join(f"{k} {v}" for k, v in m["fold_amplitude_mm"].items()))
    return "\n".join(lines)
