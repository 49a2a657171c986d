"""Real SMPL + real CAPE, end to end: the SMPL body → the packed CAPE dataset → the mesh sampling
of SMPL's 6890-vertex topology → training → Table 2 → dressing.

With your own licensed files::

    python scripts/real_data_end_to_end.py --smpl ~/smpl/SMPL_MALE.pkl --cape ~/data/cape_release \\
        --out runs/real --profile paper --max-steps 2000

With fabricated stand-ins (what CI runs; never the real files)::

    python scripts/real_data_end_to_end.py --fabricate --out /tmp/real-e2e --profile ci --max-steps 4

Fabricated stand-ins: a pickle in SMPL's format and size (6890 vertices, 13776 faces, 24 joints,
10 shape and 207 pose directions; built from the open body ``openbody-7k``, 6889 vertices, with
one face split at its centroid, so nothing of SMPL is in it) and a mini dataset in CAPE's raw
layout whose frames follow the official release's convention (``v_cano`` = minimal body + D;
``v_posed`` = SMPL's posing of it, which adds B_P(θ)).

Every step is a library call; the script prints what each produced. Training a real run is
better done with the CLI on the files this script writes (the body .npz and the packed
dataset), e.g. ``torchrun --nproc-per-node 4 -m cape_lite train --profile paper --body
<out>/body/smpl.npz --data <out>/cape.npz --checkpoint-every-minutes 15``.
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np


# --------------------------------------------------------------------------------------
# step 1: the body
# --------------------------------------------------------------------------------------

def part_labels_from_weights(body) -> np.ndarray:
    """(N,) labels indexing ``body.PART_NAMES`` from the skinning weights: each vertex takes the
    part of the joint that moves it most (a real SMPL file carries no part labels, and the
    losses need them to mask head, hands and feet)."""
    from cape_lite.body.smpl import JOINT_NAMES, PART_NAMES
    from cape_lite.body.openbody import JOINT_PART, _joint_key
    joint_part = np.array([PART_NAMES.index(JOINT_PART[_joint_key(n)]) for n in JOINT_NAMES])
    W = body.weights.detach().double().cpu().numpy()
    return (W @ np.eye(len(PART_NAMES))[joint_part]).argmax(1)


def prepare_body(smpl_path, out_dir) -> Path:
    """Read an SMPL .pkl (or .npz), add part labels when it has none, write it as the SMPL-key
    .npz the dataset and the network are built on. Returns that path."""
    from cape_lite.body.smpl import load_body
    body = load_body(smpl_path, dtype="float64")
    if body.part_labels is None:
        body.part_labels = part_labels_from_weights(body)
    out = Path(out_dir) / "body" / f"{Path(smpl_path).stem.lower()}.npz"
    out.parent.mkdir(parents=True, exist_ok=True)
    body.meta = {**(body.meta or {}), "source": str(smpl_path), "part_labels": "argmax of the skinning weights' parts"}
    return body.save_npz(out)


# --------------------------------------------------------------------------------------
# fabricated stand-ins for the licensed files
# --------------------------------------------------------------------------------------

def fabricate_smpl_pickle(path, seed=0) -> Path:
    """An SMPL-format pickle of 6890 vertices made from openbody-7k (6889) by splitting one face
    at its centroid; the arrays of the new vertex are the means of its face's three. Plain
    numpy arrays, SMPL's keys, its (2, 24) kintree_table with the root's parent 2³²−1."""
    from cape_lite.body.smpl import load_body
    d = load_body("openbody-7k", dtype="float64").smpl_dict()
    f = np.asarray(d["f"], dtype=np.int64)
    n0 = len(d["v_template"])
    k = int(np.random.default_rng(seed).integers(len(f)))
    a, b, c = f[k]
    new = n0
    mean3 = lambda x: x[[a, b, c]].mean(0, keepdims=True)  # noqa: E731
    out = {"v_template": np.concatenate([d["v_template"], mean3(d["v_template"])]),
           "shapedirs": np.concatenate([d["shapedirs"], mean3(d["shapedirs"])]),
           "posedirs": np.concatenate([d["posedirs"], mean3(d["posedirs"])]),
           "weights": np.concatenate([d["weights"], mean3(d["weights"])]),
           "J_regressor": np.concatenate([d["J_regressor"], np.zeros((24, 1))], axis=1),
           "f": np.concatenate([np.delete(f, k, 0), [[a, b, new], [b, c, new], [c, a, new]]]).astype(np.uint32),
           "kintree_table": np.asarray(d["kintree_table"], dtype=np.int64).copy()}
    out["kintree_table"][0, 0] = 2**32 - 1
    assert len(out["v_template"]) == 6890 and len(out["f"]) == 13776
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(out, protocol=2))
    return path


def fabricate_cape_root(root, body, subjects=("00032", "00096"), motions=("hips", "ATUsquat", "punch"), frames=3,
                        seed=0) -> Path:
    """CAPE's raw layout with every outfit type: per subject a minimal body, per sequence frames
    with pose (72,), v_cano (release convention), v_posed and transl."""
    from cape_lite.data.cape_raw import _pose_cano
    from cape_lite.data.clothing import CLOTHING_TYPES
    rng = np.random.default_rng(seed)
    root = Path(root)
    T = body.v_template.detach().double().numpy()
    N = len(T)
    labels = np.asarray(body.part_labels)
    for subj in subjects:
        minimal = T + rng.normal(0, 0.002, (N, 3))
        (root / "minimal_body_shape" / subj).mkdir(parents=True, exist_ok=True)
        np.save(root / "minimal_body_shape" / subj / f"{subj}_minimal.npy", minimal)
        for o, cloth in enumerate(CLOTHING_TYPES):
            # a garment: an outward offset on a few parts, its size set by the outfit
            normal = T - T.mean(0)
            normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-9
            covered = np.isin(labels, [2, 3, 4, 7] + ([5] if o in (2, 3) else []) + ([8] if o in (0, 3) else []))
            base = 0.01 * (1 + o) * covered[:, None] * normal
            for m in motions:
                folder = root / "sequences" / subj / f"{cloth}_{m}"
                folder.mkdir(parents=True, exist_ok=True)
                for t in range(frames):
                    pose = rng.normal(0, 0.2, 72)
                    pose[:3] = 0
                    D = base * (1 + 0.1 * rng.normal()) + rng.normal(0, 1e-3, (N, 3)) * covered[:, None]
                    bp = body.pose_blend_shapes(pose[None]).numpy()[0]
                    transl = rng.normal(0, 0.3, 3)
                    v_posed = _pose_cano(body, minimal + bp + D, pose, minimal) + transl
                    np.savez(folder / f"{cloth}_{m}.{10 + t:06d}.npz", pose=pose, v_cano=minimal + D,
                             v_posed=v_posed, transl=transl)
    return root


# --------------------------------------------------------------------------------------
# the walk-through
# --------------------------------------------------------------------------------------

def run(smpl, cape, out, profile="ci", max_steps=4, progress=False, log=print) -> dict:
    """Every step in order; returns what each produced (paths, sizes, the Table 2 rows, the
    dressed meshes' shape)."""
    import torch
    from cape_lite import config
    from cape_lite.data import datasets
    from cape_lite.train import evaluate
    from cape_lite.sample import generate as sample
    from cape_lite.data import splits
    from cape_lite.train import table2
    from cape_lite.nn.baselines import PCABaseline
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.data.cape_raw import pack_cape_raw
    from cape_lite.train.checkpoint import load_checkpoint
    from cape_lite.mesh.mesh_sampling import mesh_sampling
    from cape_lite.nn.model import clothed_region_mask
    from cape_lite.body.poses import named_pose
    from cape_lite.train.trainer import Trainer
    out = Path(out)
    res, t0 = {}, time.perf_counter()

    body_path = prepare_body(smpl, out)                                            # 1. the body
    body = load_body_cached(str(body_path))
    log(f"1. body {body_path}: {body.num_vertices} vertices, {len(body.faces)} faces")
    packed = pack_cape_raw(cape, out / "cape.npz", body, progress=progress)      # 2. the data
    data = datasets.load(packed, body)
    log(f"2. packed {packed}: {len(data)} frames, v_cano convention(s) {sorted(set(data.meta['generator']['v_cano']))}")
    mc = config.model_config(profile, body=str(body_path))                        # 3. the sampling
    ms = mesh_sampling(body.v_template, body.faces, mc.sampling_factors)
    log(f"3. mesh sampling of that topology: levels {ms.sizes}")
    parts = splits.split(data)
    tc = config.train_config(profile, max_steps=max_steps, batch_size=min(8, len(parts["train"])))
    tr = Trainer(mc, tc, data, parts["train"], out / "run", val_idx=parts["test"], progress=progress)
    history = tr.fit(resume=True)                                                  # 4. training
    log(f"4. trained {tr.step} steps: held-out {history[-1].get('val_recon_mm', float('nan')):.2f} mm")
    model, info = load_checkpoint(tr.checkpoint_path, data=data)
    mask = clothed_region_mask(body)                                               # 5. Table 2
    rows = evaluate.evaluate_models({"PCA": evaluate.pca_reconstructor(PCABaseline(min(mc.nz, len(parts["train"]) - 1))
                                                                       .fit(data.disp[parts["train"]])),
                                     "CAPE": evaluate.model_reconstructor(model)}, data, parts, mask,
                                    split_names=[s for s in evaluate.SPLITS if len(parts.get(s, ()))])  # CAPE's own data: no held-out subjects unless named
    md = table2.table2_markdown(rows)
    log("5. Table 2 on this data:\n" + md)
    dressed = sample.dress(body, torch.zeros(10), named_pose("a-pose")[0], "longlong", n=2, model=model,  # 6. dress
                           generator=torch.Generator().manual_seed(0))
    log(f"6. dressed: {tuple(dressed.vertices.shape)} vertices on {len(dressed.faces)} faces")
    res.update(body=str(body_path), num_vertices=body.num_vertices, packed=str(packed), frames=len(data),
               conventions=data.meta["generator"]["v_cano"], sampling_sizes=list(ms.sizes), steps=tr.step,
               checkpoint=str(tr.checkpoint_path), rows=rows, dressed_shape=list(dressed.vertices.shape),
               dressed_finite=bool(torch.isfinite(dressed.vertices).all()), seconds=time.perf_counter() - t0)
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--smpl", help="your SMPL .pkl (6890 vertices)")
    p.add_argument("--cape", help="your CAPE release folder (sequences/, minimal_body_shape/)")
    p.add_argument("--fabricate", action="store_true", help="make and use fabricated stand-ins instead (CI)")
    p.add_argument("--out", required=True, help="folder for the body, the packed data and the run")
    p.add_argument("--profile", default="ci", help="model and training profile (default: ci)")
    p.add_argument("--max-steps", type=int, default=4)
    a = p.parse_args(argv)
    out = Path(a.out)
    if a.fabricate:
        smpl = fabricate_smpl_pickle(out / "fabricated" / "SMPL_FAKE.pkl")
        from cape_lite.body.smpl import load_body
        ref = load_body(prepare_body(smpl, out / "fabricated"), dtype="float64")
        cape = fabricate_cape_root(out / "fabricated" / "cape", ref)
    elif a.smpl and a.cape:
        smpl, cape = Path(a.smpl), Path(a.cape)
    else:
        p.error("give --smpl and --cape, or --fabricate")
    res = run(smpl, cape, out, profile=a.profile, max_steps=a.max_steps, progress=True)
    res["conventions"] = sorted(set(res["conventions"]))
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
