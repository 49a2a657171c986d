"""SynthCAPE: the course's own clothing dataset — subjects wearing outfits (one garment each, drawn
per outfit) through many motions, draped by the physics-lite solver (:mod:`cape_lite.data.drape`), stored as canonical displacements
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

__all__ = ["SYNTH_VERSION", "SynthSpec", "outfits", "synthesize", "synthcape_path", "make_synthcape", "load_sample", "SAMPLE_PATH",
           "transfer_weights"]

SYNTH_VERSION = 4  # bump whenever drape/garments/poses change what a spec generates
                   # (3: the fold layer; 4: subjects × outfits × many sequences, a quasi-static drape)


@dataclass(frozen=True)
class SynthSpec:
    """What a SynthCAPE dataset is made of — CAPE's data regime: ``subjects`` body shapes, each
    wearing one outfit of every clothing type (its own garment factors and folds), and every
    outfit performing the library's training motions in ``sequences_per_outfit`` sequences
    (amplitude, speed, side and start phase drawn per sequence) plus ``heldout_sequences`` of the
    held-out motions (the unseen-pose test). ``unseen_subjects`` more subjects wear outfits of
    their own in ``unseen_outfit_sequences`` sequences each, of the training motions: new bodies
    in new garments, never trained on. Simulated on ``sim_body`` and stored on ``out_body`` (D
    transferred barycentrically in the canonical pose)."""

    subjects: int = 8
    sequences_per_outfit: int = 26
    heldout_sequences: int = 2
    unseen_subjects: int = 2
    unseen_outfit_sequences: int = 6
    frames: int = 8
    batch: int = 32
    fps: float = 15.0
    seed: int = 0
    sim_body: str = "openbody-7k"
    out_body: str = "openbody-2k"

    def __post_init__(self):
        for name in ("subjects", "sequences_per_outfit", "frames", "batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"SynthSpec.{name} must be ≥ 1, got {getattr(self, name)}")
        for name in ("heldout_sequences", "unseen_subjects", "unseen_outfit_sequences"):
            if getattr(self, name) < 0:
                raise ValueError(f"SynthSpec.{name} must be ≥ 0, got {getattr(self, name)}")

    @property
    def outfits(self) -> int:
        """Outfits in all (seen and unseen): one per clothing type per subject."""
        return (self.subjects + self.unseen_subjects) * len(CLOTHING_TYPES)

    @property
    def sequences(self) -> int:
        n = len(CLOTHING_TYPES)
        return (self.subjects * n * (self.sequences_per_outfit + self.heldout_sequences)
                + self.unseen_subjects * n * self.unseen_outfit_sequences)

    @staticmethod
    def from_profile(profile=None, seed: int = 0) -> "SynthSpec":
        p = get_profile(profile)
        return SynthSpec(subjects=p.synth_subjects, sequences_per_outfit=p.synth_sequences,
                         heldout_sequences=p.synth_heldout_sequences, unseen_subjects=p.synth_unseen_subjects,
                         unseen_outfit_sequences=p.synth_unseen_sequences, frames=p.synth_frames,
                         batch=p.synth_batch, seed=seed, out_body=p.model_body)


def transfer_weights(src: BodyModel, dst: BodyModel):
    """How a field on ``src`` is carried to ``dst`` (the drape is simulated on one body and stored
    on another): each dst template vertex's closest point on the src template, as (N_dst, 3)
    src vertex indices and barycentric weights; ``(w[..., None] * f[..., idx, :]).sum(-2)``."""
    return barycentric_closest_points(src.v_template.double().cpu().numpy(), src.faces.cpu().numpy(),
                                      dst.v_template.double().cpu().numpy())


def _subjects_and_outfits(spec: SynthSpec, rng):
    """Every subject's body shape and every outfit's garment factors: (betas (S, 10), outfits:
    [{'outfit_id', 'subject', 'type', 'factors'}]); subjects ``spec.subjects`` and on are unseen."""
    S = spec.subjects + spec.unseen_subjects
    betas = np.zeros((S, 10))
    betas[:, :4] = rng.normal(0, [1.0, 1.0, 0.8, 0.5], size=(S, 4))
    betas = np.clip(betas, -2.5, 2.5)
    outfits = [dict(outfit_id=s * len(CLOTHING_TYPES) + k, subject=s, type=o, factors=sample_factors(o, rng))
               for s in range(S) for k, o in enumerate(CLOTHING_TYPES)]
    return betas, outfits


def outfits(spec: SynthSpec, seen: bool = True) -> list:
    """The set's outfits, as the generator draws them: dicts {'outfit_id', 'subject', 'type',
    'factors', 'betas'} of the seen subjects' outfits (``seen=False``: the unseen subjects')."""
    betas, outs = _subjects_and_outfits(spec, np.random.default_rng(spec.seed))
    return [dict(o, betas=betas[o["subject"]]) for o in outs if (o["subject"] < spec.subjects) == seen]


def _sequence_plan(spec: SynthSpec):
    """Every sequence's subject, outfit and motion, drawn from one seeded RNG. Each seen outfit
    performs every training motion — each motion in turn once, then again, in a shuffled order, so
    that with twice as many sequences as motions every motion is performed twice — and the held-out
    motions in turn; an unseen outfit performs a shuffled selection of the training motions. The side
    of a one-sided motion is drawn once per outfit and motion (its repeats differ in amplitude, speed
    and start phase, drawn per sequence): the deliberate randomness of the set, all of it in the pose."""
    from .splits import DEFAULT_HELDOUT_MOTIONS
    rng = np.random.default_rng(spec.seed)
    betas, outfits = _subjects_and_outfits(spec, rng)
    train_motions = [m for m in sorted(MOTIONS) if m not in DEFAULT_HELDOUT_MOTIONS]
    plan = []
    for o in outfits:
        seen = o["subject"] < spec.subjects
        n = spec.sequences_per_outfit if seen else spec.unseen_outfit_sequences
        reps = -(-n // len(train_motions))
        motions = [str(m) for _ in range(reps) for m in rng.permutation(train_motions)][:n]
        if seen:
            motions += [DEFAULT_HELDOUT_MOTIONS[k % len(DEFAULT_HELDOUT_MOTIONS)] for k in range(spec.heldout_sequences)]
        sides = {m: str(rng.choice(["left", "right", "both"])) if MOTIONS[m].sided else "both" for m in sorted(set(motions))}
        for m in motions:
            plan.append(dict(outfit=o["type"], outfit_id=o["outfit_id"], subject=o["subject"],
                             betas=betas[o["subject"]], factors=o["factors"], motion=m, side=sides[m],
                             # each sequence covers most of a motion cycle, whatever its length
                             amplitude=float(rng.uniform(0.7, 1.1)),
                             speed=float(rng.uniform(0.55, 0.95)) * spec.fps / max(spec.frames - 1, 1),
                             phase0=float(rng.uniform(0, 1))))
    return plan


def synthesize(spec: SynthSpec, progress: bool = True, params=None, warm_start: bool = True) -> dict:
    """Simulate SynthCAPE: returns the arrays for :func:`pack` (on ``spec.out_body``) and a
    quality report. Deterministic on CPU for a given spec. ``params``: the drape's
    :class:`~cape_lite.data.drape.DrapeParams` (default ones when None; for experiments — the cache
    key assumes the defaults). ``warm_start=False`` drapes every frame from rest at its pose
    (:meth:`~cape_lite.data.drape.Draper.drape`): history-free by construction, at about twice the
    cost — what a measure of history scores on clothing that has none (notebook 02)."""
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
    made = {}  # one garment per outfit, worn in all of its sequences
    warm_cold = None
    for s0 in range(0, len(plan), spec.batch):
        part = plan[s0:s0 + spec.batch]
        for q in part:
            if q["outfit_id"] not in made:
                made[q["outfit_id"]] = make_garment(sim, q["betas"], q["factors"])
        garments = [made[q["outfit_id"]] for q in part]
        poses = np.stack([motion_sequence(q["motion"], T, fps=spec.fps, cycles_per_second=q["speed"],
                                          amplitude=q["amplitude"], side=q["side"], phase0=q["phase0"]) for q in part])
        betas = np.stack([q["betas"] for q in part])
        r = draper.drape(garments, betas, poses, progress=False, warm_start=warm_start)
        if s0 == 0 and warm_start:  # is the drape quasi-static? the first sequences draped again, every frame from rest
            k = min(len(part), 8)
            c = draper.drape(garments[:k], betas[:k], poses[:k], progress=False, warm_start=False)
            both = (r.covered[:k] & c.covered).to(r.disp.dtype)
            warm_cold = float(1000 * ((r.disp[:k] - c.disp).norm(dim=-1) * both).sum() / both.sum().clamp_min(1))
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
        outfit_id=np.repeat([q["outfit_id"] for q in plan], T),
        subject=np.repeat([q["subject"] for q in plan], T),
        templates=_templates(out, plan),
        seq_id=np.repeat(np.arange(S), T),
        motion=np.repeat([q["motion"] for q in plan], T),
        frame=np.tile(np.arange(T), S),
        garment_factors={k: np.repeat([q["factors"].as_dict()[k] for q in plan], T) for k in plan[0]["factors"].as_dict()},
    )
    spikes, clipped = np.concatenate(spikes), np.concatenate(clipped)
    step = np.linalg.norm(np.diff(arrays["disp"].reshape(S, T, -1, 3), axis=1), axis=-1)
    report = {"frames": S * T, "sequences": S, "subjects": spec.subjects + spec.unseen_subjects,
              "outfits": len(made), "heldout_subjects": list(range(spec.subjects, spec.subjects + spec.unseen_subjects)),
              "clipped_spikes": int(clipped.sum()), "spikes": int(spikes.sum()),
              "frames_with_spikes": int((spikes > 0).sum()),
              # mean over covered vertices and every frame (the first, draped from rest either way,
              # included) of |D warm − D cold| on the first (up to 8) sequences
              "warm_cold_mm": round(warm_cold, 3) if warm_start else 0.0,
              "frame_to_frame_change_mm": {"mean": round(float(step.mean() * 1000), 3),
                                           "p99": round(float(np.percentile(step, 99) * 1000), 2)} if T > 1 else None}
    return {"arrays": arrays, "report": report, "plan": plan, "body": out}


def _templates(out: BodyModel, plan) -> np.ndarray:
    """(subjects, N, 3): each subject's minimal body in the canonical zero pose on ``out`` (what
    CAPE's packed data calls the subject's template), from the plan's body shapes."""
    shapes = {q["subject"]: q["betas"] for q in plan}
    betas = np.stack([shapes[k] for k in range(len(shapes))])
    with torch.no_grad():
        v = out.shaped(torch.as_tensor(betas, dtype=out.dtype, device=out.device))
    return v.double().cpu().numpy().astype(np.float32)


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
         covered=a["covered"], outfit_id=a["outfit_id"], subject=a["subject"], templates=a["templates"],
         meta={"generator": "cape_lite SynthCAPE", "version": SYNTH_VERSION, "spec": spec.__dict__,
               "drape": asdict(DrapeParams()), "seed": spec.seed, "heldout_subjects": res["report"]["heldout_subjects"],
               "quality": res["report"]})
    return path, load(path, res["body"])


def _in_memory(a: dict, report: dict) -> ClothingData:
    """The arrays of :func:`synthesize` as a :class:`ClothingData` without writing them."""
    return ClothingData(disp=a["disp"], pose=a["pose"].astype(np.float32),
                        rot=pose_condition(torch.as_tensor(a["pose"])).numpy().astype(np.float32),
                        clo_label=clothing_one_hot(list(a["outfit"])).numpy().astype(np.float32),
                        betas=a["betas"].astype(np.float32), seq_id=a["seq_id"].astype(np.int64),
                        motion=np.asarray(a["motion"]), frame=a["frame"].astype(np.int64), covered=a["covered"],
                        outfit_id=a["outfit_id"].astype(np.int64), subject=a["subject"].astype(np.int64),
                        templates=a["templates"],
                        meta={"generator": {"quality": report, "heldout_subjects": report["heldout_subjects"]}})


SAMPLE_PATH = data_path("synthcape", "synthcape-sample.npz")


def load_sample() -> ClothingData:
    """The small SynthCAPE sample shipped in ``data_samples/synthcape/`` (the ``ci`` spec on
    openbody-2k, simulated on openbody-7k), with its quality report
    in ``meta['generator']['quality']``: notebooks can start without simulating."""
    return load(SAMPLE_PATH, load_body_cached("openbody-2k"))
