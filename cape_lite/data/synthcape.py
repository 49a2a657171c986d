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
from ..config import data_path, cache_dir, get_profile
from .clothing import CLOTHING_TYPES, clothing_one_hot
from .datasets import ClothingData, DatasetError, load, pack
from ..body.poses import MOTIONS, motion_sequence, pose_condition
from ..mesh.geometry import barycentric_closest_points
from .garments import sample_factors, make_garment
from .drape import Draper, DrapeParams, quality_report
from .detail import detail_measures, format_detail_measures

__all__ = ["SYNTH_VERSION", "SynthSpec", "synthesize", "synthcape_path", "make_synthcape", "load_sample", "SAMPLE_PATH",
           "transfer_weights"]

SYNTH_VERSION = 3  # bump whenever drape/garments/poses change what a spec generates (3: the fold layer)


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
        p = get_profile(profile)
        return SynthSpec(sequences_per_outfit=p.synth_sequences, frames=p.synth_frames, batch=p.synth_batch, seed=seed,
                         out_body=p.model_body)


def transfer_weights(src: BodyModel, dst: BodyModel):
    """How a field on ``src`` is carried to ``dst`` (the drape is simulated on one body and stored
    on another): each dst template vertex's closest point on the src template, as (N_dst, 3)
    src vertex indices and barycentric weights; ``(w[..., None] * f[..., idx, :]).sum(-2)``."""
    return barycentric_closest_points(src.v_template.double().cpu().numpy(), src.faces.cpu().numpy(),
                                      dst.v_template.double().cpu().numpy())


def _sequence_plan(spec: SynthSpec):
    """Every sequence's outfit, shape, garment factors and motion, drawn from one seeded RNG."""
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
    torch.manual_seed(spec.seed)
    sim = load_body_cached(spec.sim_body)
    out = load_body_cached(spec.out_body) if spec.out_body != spec.sim_body else sim
    tidx, tw = transfer_weights(sim, out) if out is not sim else (None, None)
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
    res = synthesize(spec, progress=progress)
    if report:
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
