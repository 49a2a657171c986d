import json
import zipfile

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from cape_lite.data import datasets as ds, cape_raw, splits
from cape_lite.body.smpl import PARENTS, BodyModel
from cape_lite.data.datasets import DatasetError
from cape_lite.body.poses import pose_condition
from cape_lite.data import synthcape  # noqa: F401
from cape_lite.body.smpl import body_hash
from cape_lite.data.clothing import CLOTHING_TYPES, ClothingTypeError, clothing_label


# --------------------------------------------------------------------------------------
# a small fake SMPL-format body (N ≠ 6890: nothing may assume CAPE's or the open body's size)
# --------------------------------------------------------------------------------------

def fake_body_arrays(seed=0, subdivisions=3):
    rng = np.random.default_rng(seed)
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(mesh.vertices) * np.array([0.3, 0.9, 0.2])
    N = len(v)
    joints = v[rng.choice(N, 24, replace=False)] * 0.7
    d = np.linalg.norm(v[None] - joints[:, None], axis=-1)  # (24, N)
    J_reg = np.zeros((24, N))
    for j in range(24):
        near = np.argsort(d[j])[:6]
        J_reg[j, near] = rng.uniform(0.5, 1.0, 6)
    J_reg /= J_reg.sum(1, keepdims=True)
    w = np.exp(-d.T / 0.05)
    w /= w.sum(1, keepdims=True)
    return dict(v_template=v, faces=np.asarray(mesh.faces), shapedirs=rng.normal(0, 0.01, (N, 3, 10)),
                posedirs=rng.normal(0, 0.002, (N, 3, 207)), J_regressor=J_reg, weights=w)


def make_body(seed=0, name="fakebody", dtype=torch.float32, **kw):
    a = fake_body_arrays(seed, **kw)
    return BodyModel(a["v_template"], a["faces"], a["shapedirs"], a["posedirs"], a["J_regressor"], a["weights"],
                     parents=PARENTS, name=name, dtype=dtype)


@pytest.fixture(scope="module")
def body():
    return make_body()


def fake_arrays(N, n_seq=6, T=4, seed=0, motions=("walk", "squat", "punch"), with_extras=True):
    """A synthetic packed dataset: n_seq sequences of T frames."""
    rng = np.random.default_rng(seed)
    M = n_seq * T
    seq = np.repeat(np.arange(n_seq) * 10 + 3, T)
    out = dict(
        disp=rng.normal(0, 0.01, (M, N, 3)),
        pose=rng.normal(0, 0.3, (M, 72)),
        betas=np.repeat(rng.normal(0, 1, (n_seq, 10)), T, 0),
        outfit=np.repeat(np.asarray(CLOTHING_TYPES)[np.arange(n_seq) % 4], T),
        seq_id=seq,
        motion=np.repeat(np.asarray(motions)[np.arange(n_seq) % len(motions)], T),
        frame=np.tile(np.arange(T), n_seq),
    )
    if with_extras:
        out["garment_factors"] = {"looseness": rng.uniform(0, 0.03, M), "sleeve": rng.uniform(0, 1, M)}
        out["covered"] = rng.random((M, N)) < 0.5
    return out


@pytest.fixture
def packed(tmp_path, body):
    a = fake_arrays(body.num_vertices)
    p = ds.pack(tmp_path / "synth.npz", body=body, meta={"seed": 7, "generator": "test", "np": np.float64(0.5)}, **a)
    return p, a


# --------------------------------------------------------------------------------------
# labels
# --------------------------------------------------------------------------------------

def test_clo_label_is_one_hot_in_outfits_order():
    lab = clothing_label(["shortlong", "longlong", "shortshort", "longshort"])
    assert lab.dtype == np.float32 and lab.shape == (4, 4)
    np.testing.assert_array_equal(lab, np.eye(4)[[0, 3, 1, 2]])
    np.testing.assert_array_equal(clothing_label(np.array([2, 0])), np.eye(4)[[2, 0]])
    with pytest.raises(ClothingTypeError, match=r"unknown clothing type 'tshirt'.*shortlong.*longlong"):
        clothing_label(["shortlong", "tshirt"])
    with pytest.raises(ClothingTypeError, match="unknown clothing type 4"):
        clothing_label([4])


# --------------------------------------------------------------------------------------
# pack / load
# --------------------------------------------------------------------------------------

def test_pack_load_round_trip(packed, body):
    p, a = packed
    d = ds.load(p, body=body)
    assert len(d) == a["disp"].shape[0] and d.num_vertices == body.num_vertices
    np.testing.assert_array_equal(d.disp, a["disp"].astype(np.float32))
    assert d.disp.dtype == np.float32 and d.pose.shape == (len(d), 72)
    np.testing.assert_array_equal(d.pose, a["pose"].astype(np.float32))
    np.testing.assert_array_equal(d.betas, a["betas"].astype(np.float32))
    np.testing.assert_array_equal(d.seq_id, a["seq_id"])
    np.testing.assert_array_equal(d.frame, a["frame"])
    np.testing.assert_array_equal(d.motion, a["motion"])
    np.testing.assert_array_equal(d.outfit_names, a["outfit"])
    np.testing.assert_array_equal(d.clo_label, clothing_label(a["outfit"]))
    np.testing.assert_array_equal(d.covered, a["covered"])
    assert d.covered.dtype == bool
    assert set(d.factors) == {"looseness", "sleeve"}
    np.testing.assert_array_equal(d.factors["sleeve"], a["garment_factors"]["sleeve"].astype(np.float32))
    assert d.rot.shape == (len(d), 126) and d.rot.dtype == np.float32
    np.testing.assert_allclose(d.rot, pose_condition(torch.as_tensor(d.pose, dtype=torch.float64)).numpy(), atol=1e-6)
    m = d.meta
    assert m["format"] == ds.FORMAT and m["format_version"] == ds.FORMAT_VERSION
    assert m["body"]["name"] == "fakebody" and m["body"]["content_hash"] == body_hash(body)
    assert m["N"] == body.num_vertices and m["generator"] == {"seed": 7, "generator": "test", "np": 0.5}
    assert len(m["sha256"]) == 64
    assert "fakebody" in repr(d) and "6 sequences" in repr(d)


def test_sequences_select_and_save(packed, body, tmp_path):
    d = ds.load(packed[0])
    seqs = d.sequences()
    assert sorted(seqs) == [3, 13, 23, 33, 43, 53]
    for sid, idx in seqs.items():
        assert (d.seq_id[idx] == sid).all() and (np.diff(d.frame[idx]) > 0).all()
    sub = d.select(d.seq_id == 13)
    assert len(sub) == 4 and set(sub.seq_id) == {13} and sub.factors["looseness"].shape == (4,)
    sub2 = ds.load(sub.save(tmp_path / "sub.npz", body), body=body)
    np.testing.assert_array_equal(sub2.disp, sub.disp)
    assert sub2.meta["generator"] == d.meta["generator"]


def test_body_identity_is_dtype_independent_and_mismatch_is_refused(packed, body):
    p, _ = packed
    ds.load(p, body=body.double())  # the same body in float64 is the same body
    other = make_body(seed=1, name="otherbody")
    with pytest.raises(DatasetError, match=r"made for another body.*'fakebody'.*'otherbody'"):
        ds.load(p, body=other)
    # a tiny change of one blend shape is another body too
    a = fake_body_arrays(0)
    a["posedirs"][0, 0, 0] += 1e-3
    changed = BodyModel(a["v_template"], a["faces"], a["shapedirs"], a["posedirs"], a["J_regressor"], a["weights"],
                        name="fakebody")
    with pytest.raises(DatasetError, match="another body"):
        ds.load(p, body=changed)


def test_missing_truncated_and_corrupt_files(packed, tmp_path):
    p, _ = packed
    with pytest.raises(DatasetError, match="no dataset file"):
        ds.load(tmp_path / "nope.npz")
    raw = p.read_bytes()
    half = tmp_path / "half.npz"
    half.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        ds.load(half)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        ds.load(junk)


def _rewrite(src, dst, change):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    np.savez_compressed(dst, **arrays)
    return dst


def test_edited_arrays_and_meta_are_detected(packed, tmp_path):
    p, _ = packed

    def edit_disp(a):
        a["disp"] = a["disp"].copy()
        a["disp"][3, 5, 1] += 1e-4
    with pytest.raises(DatasetError, match="content hash mismatch"):
        ds.load(_rewrite(p, tmp_path / "e1.npz", edit_disp))

    def edit_meta(a):
        m = json.loads(str(a["meta"]))
        m["body"]["content_hash"] = "0" * 64  # pretend it was made for another body
        a["meta"] = np.array(json.dumps(m))
    with pytest.raises(DatasetError, match="content hash mismatch"):
        ds.load(_rewrite(p, tmp_path / "e2.npz", edit_meta))

    def drop_rot(a):
        del a["rot"]
    with pytest.raises(DatasetError, match=r"lacks the fields \['rot'\]"):
        ds.load(_rewrite(p, tmp_path / "e3.npz", drop_rot))

    def flip_a_byte(src, dst):  # a bit flip inside the compressed data: zip CRC or zlib error
        raw = bytearray(src.read_bytes())
        with zipfile.ZipFile(src) as z:
            info = z.getinfo("disp.npy")
        raw[info.header_offset + 100 + info.compress_size // 2] ^= 0xFF
        dst.write_bytes(bytes(raw))
        return dst
    with pytest.raises(DatasetError):
        ds.load(flip_a_byte(p, tmp_path / "e4.npz"))


def test_bad_inputs_get_clear_errors(tmp_path, body):
    N = body.num_vertices
    out = tmp_path / "bad.npz"

    def pack_with(**change):
        a = fake_arrays(N, with_extras=False)
        a.update(change)
        return ds.pack(out, body=body, **a)
    M = fake_arrays(N)["disp"].shape[0]
    with pytest.raises(DatasetError, match=rf"disp must have shape \(M, {N}, 3\)"):
        pack_with(disp=np.zeros((M, N + 1, 3)))
    with pytest.raises(DatasetError, match=rf"pose must have shape \({M}, 72\)"):
        pack_with(pose=np.zeros((M, 71)))
    with pytest.raises(DatasetError, match=rf"betas must have shape \({M}, B\)"):
        pack_with(betas=np.zeros((M - 1, 10)))
    with pytest.raises(DatasetError, match=r"seq_id must have shape"):
        pack_with(seq_id=np.zeros(M - 1, dtype=int))
    with pytest.raises(DatasetError, match="seq_id must be integers"):
        pack_with(seq_id=np.zeros(M))
    nan = fake_arrays(N)["disp"]
    nan[5, 2, 0] = np.nan
    with pytest.raises(DatasetError, match=r"disp contains 1 NaN.*frame 5"):
        pack_with(disp=nan)
    pose = fake_arrays(N)["pose"]
    pose[1, 0] = np.inf
    with pytest.raises(DatasetError, match="pose contains"):
        pack_with(pose=pose)
    with pytest.raises(ClothingTypeError, match="unknown clothing type 'poncho'"):
        pack_with(outfit=np.array(["poncho"] * M))
    mixed = fake_arrays(N)["outfit"].copy()
    mixed[0] = "longlong" if mixed[0] != "longlong" else "shortlong"
    with pytest.raises(DatasetError, match="mixes outfits"):
        pack_with(outfit=mixed)
    with pytest.raises(DatasetError, match="holds frame 0 twice"):
        pack_with(frame=np.zeros(M, dtype=int))
    with pytest.raises(DatasetError, match=rf"covered must have shape \({M}, {N}\)"):
        pack_with(covered=np.zeros((M, N - 1), dtype=bool))
    with pytest.raises(DatasetError, match="garment factor 'loose'"):
        pack_with(garment_factors={"loose": np.zeros(M - 2)})
    with pytest.raises(DatasetError, match="JSON-serialisable"):
        pack_with(meta={"f": object()})
    assert not out.exists()  # nothing was written by any of them


def test_interrupted_write_leaves_the_old_file(packed, monkeypatch, body):
    p, a = packed
    before = p.read_bytes()

    def broken(f, arrays):
        f.write(b"PK\x03\x04 half an archive")
        raise KeyboardInterrupt("power cut")
    monkeypatch.setattr(ds, "_write_npz_deterministic", broken)
    b = fake_arrays(body.num_vertices, seed=5)
    with pytest.raises(KeyboardInterrupt):
        ds.pack(p, body=body, **b)
    monkeypatch.undo()
    assert p.read_bytes() == before
    assert [q.name for q in p.parent.iterdir()] == [p.name]  # no temporary file left behind
    np.testing.assert_array_equal(ds.load(p, body=body).disp, a["disp"].astype(np.float32))


# --------------------------------------------------------------------------------------
# splits
# --------------------------------------------------------------------------------------

def split_data(N, n_per_outfit=20, T=3):
    """4 outfits × n_per_outfit sequences; motions cycle over 5 types."""
    motions = ("walk", "squat", "arm_raise", "punch", "lunge")
    n_seq = 4 * n_per_outfit
    M = n_seq * T
    outfit = np.repeat(np.arange(n_seq) % 4, T)
    motion = np.repeat(np.asarray(motions)[(np.arange(n_seq) // 4) % 5], T)
    z = np.zeros
    return ds.ClothingData(disp=z((M, N, 3), np.float32), pose=z((M, 72), np.float32), rot=z((M, 126), np.float32),
                           clo_label=clothing_label(outfit), betas=z((M, 10), np.float32),
                           seq_id=np.repeat(np.arange(n_seq) + 100, T), motion=motion, frame=np.tile(np.arange(T), n_seq))


def test_split_by_whole_sequence():
    d = split_data(5)
    s = splits.split(d, test_fraction=0.2, heldout_motions=("punch", "lunge"), seed=0)
    assert set(s) == {"train", "test", "unseen_pose", "unseen_outfit"} and len(s["unseen_outfit"]) == 0
    allidx = np.concatenate(list(s.values()))
    assert len(allidx) == len(d) and len(np.unique(allidx)) == len(d)  # a partition
    seq_sets = {k: set(d.seq_id[v].tolist()) for k, v in s.items()}
    assert not seq_sets["train"] & seq_sets["test"]
    assert not seq_sets["train"] & seq_sets["unseen_pose"] and not seq_sets["test"] & seq_sets["unseen_pose"]
    held = np.isin(d.motion, ["punch", "lunge"])
    np.testing.assert_array_equal(np.sort(s["unseen_pose"]), np.where(held)[0])
    for k in ("train", "test"):
        assert not np.isin(d.motion[s[k]], ["punch", "lunge"]).any()
    for o in range(4):  # per outfit: 12 non-held-out sequences, round(0.2 · 12) = 2 in test
        seqs_o = {sid for sid, idx in d.sequences().items() if d.outfit[idx[0]] == o and not held[idx[0]]}
        share = len(seqs_o & seq_sets["test"]) / len(seqs_o)
        assert abs(share - 0.2) < 0.05, (o, share)
    # deterministic given the seed; another seed picks other sequences
    s2 = splits.split(d, test_fraction=0.2, heldout_motions=("punch", "lunge"), seed=0)
    for k in s:
        np.testing.assert_array_equal(s[k], s2[k])
    s3 = splits.split(d, test_fraction=0.2, heldout_motions=("punch", "lunge"), seed=1)
    assert not np.array_equal(s3["test"], s["test"])
    # the default holds out those of DEFAULT_HELDOUT_MOTIONS that occur
    s5 = splits.split(d, seed=0)
    np.testing.assert_array_equal(s5["unseen_pose"], s["unseen_pose"])
    no_lunge = d.select(d.motion != "lunge")
    s6 = splits.split(no_lunge)
    assert set(no_lunge.motion[s6["unseen_pose"]].tolist()) == {"punch"}
    assert not np.isin(no_lunge.motion[np.concatenate([s6["train"], s6["test"]])], ["punch"]).any()
    # no held-out motions: nothing unseen
    s4 = splits.split(d, heldout_motions=())
    assert len(s4["unseen_pose"]) == 0 and len(s4["train"]) + len(s4["test"]) == len(d)


def test_split_errors_and_small_outfits():
    d = split_data(5, n_per_outfit=10)
    with pytest.raises(DatasetError, match=r"held-out motions \['jumping_jacks'\] do not occur"):
        splits.split(d, heldout_motions=("jumping_jacks",))
    with pytest.raises(DatasetError, match="test_fraction"):
        splits.split(d, test_fraction=1.0)
    tiny = split_data(5, n_per_outfit=2)  # 2 sequences per outfit: 1 test, 1 train each
    s = splits.split(tiny, heldout_motions=())
    for o in range(4):
        assert len(set(tiny.seq_id[s["test"]][tiny.outfit[s["test"]] == o])) == 1
        assert len(set(tiny.seq_id[s["train"]][tiny.outfit[s["train"]] == o])) == 1


def subjects_data(N=5, subjects=3, seqs=10, T=2, heldout=(2,)):
    """SynthCAPE v4's layout: subjects × 4 outfits (outfit_id = 4·subject + type) × seqs
    sequences; every fifth sequence of an outfit is a punch (a held-out motion)."""
    motions = ("walk", "squat", "arm_raise", "elbow_curl", "punch")
    rows = [(s, o, k) for s in range(subjects) for o in range(4) for k in range(seqs)]
    n_seq, M = len(rows), len(rows) * T
    subject = np.repeat([r[0] for r in rows], T)
    outfit = np.repeat([r[1] for r in rows], T)
    z = np.zeros
    return ds.ClothingData(disp=z((M, N, 3), np.float32), pose=z((M, 72), np.float32), rot=z((M, 126), np.float32),
                           clo_label=clothing_label(outfit), betas=z((M, 10), np.float32),
                           seq_id=np.repeat(np.arange(n_seq), T), motion=np.repeat([motions[r[2] % 5] for r in rows], T),
                           frame=np.tile(np.arange(T), n_seq), subject=subject, templates=z((subjects, N, 3), np.float32),
                           outfit_id=4 * subject + outfit, meta={"generator": {"heldout_subjects": list(heldout)}})


def test_split_holds_out_sequences_of_each_outfit_and_whole_subjects():
    """CAPE's test split: held-out sequences of every outfit seen in training; unseen_outfit: every
    frame of the generator's held-out subjects; unseen_pose: the held-out motions of seen outfits."""
    d = subjects_data()
    s = splits.split(d, seed=0)
    allidx = np.concatenate(list(s.values()))
    assert len(allidx) == len(d) and len(np.unique(allidx)) == len(d)  # a partition
    np.testing.assert_array_equal(s["unseen_outfit"], np.where(d.subject == 2)[0])
    assert not np.isin(d.subject[np.concatenate([s["train"], s["test"], s["unseen_pose"]])], [2]).any()
    assert set(d.motion[s["unseen_pose"]].tolist()) == {"punch"}
    for oid in np.unique(d.outfit_id[d.subject != 2]):  # 8 non-punch sequences each: 2 to test, 6 to train
        test_seqs = set(d.seq_id[s["test"]][d.outfit_id[s["test"]] == oid].tolist())
        train_seqs = set(d.seq_id[s["train"]][d.outfit_id[s["train"]] == oid].tolist())
        assert len(test_seqs) == 2 and len(train_seqs) == 6 and not test_seqs & train_seqs
        # each held-out take is of a motion the outfit also trains on, one take per motion
        first = {q: idx[0] for q, idx in d.sequences().items()}
        test_motions = [d.motion[first[q]] for q in test_seqs]
        assert len(set(test_motions)) == 2 and set(test_motions) <= {d.motion[first[q]] for q in train_seqs}
    # held-out subjects named explicitly; none; and data without subjects cannot hold one out
    assert set(d.subject[splits.split(d, heldout_subjects=[0])["unseen_outfit"]].tolist()) == {0}
    assert len(splits.split(d, heldout_subjects=())["unseen_outfit"]) == 0
    with pytest.raises(DatasetError, match="records no subjects"):
        splits.split(split_data(5), heldout_subjects=[0])


def test_outfit_ids_round_trip_and_are_checked(tmp_path, body):
    N = body.num_vertices
    d = subjects_data(N=N, subjects=2, seqs=2, T=2, heldout=(1,))
    p = d.save(tmp_path / "v4.npz", body)
    back = ds.load(p, body)
    np.testing.assert_array_equal(back.outfit_id, d.outfit_id)
    np.testing.assert_array_equal(back.subject, d.subject)
    assert back.meta["generator"]["heldout_subjects"] == [1]
    # which garment each frame is enters the plan (two files that differ only there split differently)
    other = ds.ClothingData(**{**back.__dict__, "outfit_id": back.outfit_id[::-1].copy()})
    assert ds.plan_hash(other) != ds.plan_hash(back)
    kw = dict(disp=d.disp, pose=d.pose, betas=d.betas, outfit=d.outfit, seq_id=d.seq_id, motion=d.motion,
              frame=d.frame, body=body)
    mixed = d.outfit_id.copy()
    mixed[1] += 1  # the second frame of sequence 0 in another garment
    with pytest.raises(DatasetError, match="mixes outfit ids"):
        ds.pack(tmp_path / "bad.npz", outfit_id=mixed, **kw)
    one_id = np.zeros(len(d), np.int64)  # one garment of every clothing type
    with pytest.raises(DatasetError, match="an outfit is of one clothing type"):
        ds.pack(tmp_path / "bad.npz", outfit_id=one_id, **kw)
    with pytest.raises(DatasetError, match="outfit_id must have shape"):
        ds.pack(tmp_path / "bad.npz", outfit_id=d.outfit_id[:-1], **kw)
    with pytest.raises(DatasetError, match="outfit_id must be ≥ 0"):
        ds.pack(tmp_path / "bad.npz", outfit_id=d.outfit_id - 100, **kw)
    shared = d.outfit_id % 4  # subject 1 wearing subject 0's garments
    with pytest.raises(DatasetError, match="is worn by subjects 0 and 1"):
        ds.pack(tmp_path / "bad.npz", outfit_id=shared, subject=d.subject, templates=d.templates, **kw)


# --------------------------------------------------------------------------------------
# torch Dataset
# --------------------------------------------------------------------------------------

def test_dataset_items(packed, body):
    d = ds.load(packed[0])
    s = splits.split(d, heldout_motions=("punch",))
    dset = ds.ClothingDataset(d, s["train"])
    assert len(dset) == len(s["train"])
    it = dset[0]
    N = body.num_vertices
    shapes = {"disp": (N, 3), "pose": (72,), "rot": (126,), "clo_label": (4,), "betas": (10,)}
    for k, shp in shapes.items():
        assert it[k].shape == shp and it[k].dtype == torch.float32, k
    assert isinstance(it["seq_id"], int) and isinstance(it["frame"], int) and isinstance(it["outfit"], int)
    assert it["covered"].shape == (N,) and it["covered"].dtype == torch.bool
    j = int(s["train"][0])
    np.testing.assert_array_equal(it["disp"].numpy(), d.disp[j])
    assert it["seq_id"] == d.seq_id[j] and it["frame"] == d.frame[j]
    assert ds.ClothingDataset(d, s["test"], dtype=torch.float64)[0]["disp"].dtype == torch.float64
    batch = next(iter(torch.utils.data.DataLoader(dset, batch_size=3)))
    assert batch["disp"].shape == (3, N, 3) and batch["seq_id"].shape == (3,)
    assert len(ds.ClothingDataset(d)) == len(d)
    with pytest.raises(DatasetError, match="out of range"):
        ds.ClothingDataset(d, [len(d)])


# --------------------------------------------------------------------------------------
# the real CAPE raw layout, fabricated
# --------------------------------------------------------------------------------------

def np_pose_blend(posedirs_n3p, pose):
    """B_P(θ) computed independently: scipy rotations, SMPL's (N, 3, 207) posedirs layout."""
    R = Rotation.from_rotvec(pose.reshape(24, 3)[1:]).as_matrix()
    feats = (R - np.eye(3)).reshape(-1)
    return np.einsum("nkp,p->nk", posedirs_n3p, feats)


def make_cape_root(root, arrays, subjects=("00032", "00096"), clothes=("shortlong", "longshort"),
                   seqs=("hips", "ATUsquat"), T=3, seed=0):
    """CAPE's raw layout with known displacements; returns {(subject, folder, frame): D}."""
    rng = np.random.default_rng(seed)
    N = len(arrays["v_template"])
    truth = {}
    for subj in subjects:
        minimal = arrays["v_template"] + rng.normal(0, 0.01, (N, 3))
        (root / "minimal_body_shape" / subj).mkdir(parents=True)
        np.save(root / "minimal_body_shape" / subj / f"{subj}_minimal.npy", minimal)
        for cloth in clothes:
            for seq in seqs:
                folder = root / "sequences" / subj / f"{cloth}_{seq}"
                folder.mkdir(parents=True)
                for t in range(T):
                    fnum = 10 + 5 * t  # CAPE numbers frames in the file name
                    pose = rng.normal(0, 0.3, 72)
                    D = rng.normal(0, 0.01, (N, 3))
                    v_cano = minimal + np_pose_blend(arrays["posedirs"], pose) + D
                    np.savez(folder / f"{cloth}_{seq}.{fnum:06d}.npz", pose=pose, v_cano=v_cano,
                             v_posed=v_cano + 1.0, transl=np.zeros(3))
                    truth[(subj, f"{cloth}_{seq}", fnum)] = D
    return truth


def test_pack_cape_raw(tmp_path, body):
    arrays = fake_body_arrays(0)
    truth = make_cape_root(tmp_path / "cape", arrays)
    out = cape_raw.pack_cape_raw(tmp_path / "cape", tmp_path / "cape.npz", body, progress=False)
    d = ds.load(out, body=body)
    assert len(d) == 2 * 2 * 2 * 3 and len(d.sequences()) == 8
    names = d.meta["generator"]["sequences"]
    for i in range(len(d)):
        subj, folder = names[d.seq_id[i]].split("/")
        np.testing.assert_allclose(d.disp[i], truth[(subj, folder, d.frame[i])], atol=2e-6)
        assert d.outfit_names[i] == folder.split("_")[0] and d.motion[i] == folder.split("_", 1)[1]
        assert d.meta["generator"]["subjects"][d.subject[i]] == subj
    assert set(d.motion) == {"hips", "ATUsquat"} and set(d.outfit_names) == {"shortlong", "longshort"}
    assert (d.betas == 0).all() and d.betas.shape == (len(d), 10)
    assert d.templates.shape == (2, body.num_vertices, 3)
    minimal = np.load(tmp_path / "cape" / "minimal_body_shape" / "00096" / "00096_minimal.npy")
    np.testing.assert_allclose(d.templates[1], minimal, atol=1e-6)
    # the clothed canonical mesh comes back from template + B_P + D
    i = 7
    recon = d.templates[d.subject[i]] + body.pose_blend_shapes(d.pose[i:i + 1]).numpy()[0] + d.disp[i]
    subj, folder = names[d.seq_id[i]].split("/")
    f = tmp_path / "cape" / "sequences" / subj / folder / f"{folder}.{d.frame[i]:06d}.npz"
    np.testing.assert_allclose(recon, np.load(f)["v_cano"], atol=1e-5)
    # subsets
    sub = ds.load(cape_raw.pack_cape_raw(tmp_path / "cape", tmp_path / "sub.npz", body, subjects=["00096"],
                                   outfits=["longshort"], every_nth=2, progress=False))
    assert len(sub) == 2 * 2 and set(sub.outfit_names) == {"longshort"}
    assert sorted(set(sub.frame.tolist())) == [10, 20]
    assert splits.split(sub, heldout_motions=("hips",))["unseen_pose"].size == 2


def test_cape_raw_errors(tmp_path, body):
    with pytest.raises(DatasetError, match="is not a CAPE folder"):
        cape_raw.pack_cape_raw(tmp_path, tmp_path / "x.npz", body)
    arrays = fake_body_arrays(0)
    root = tmp_path / "cape"
    make_cape_root(root, arrays, subjects=("00032",), clothes=("shortlong",), seqs=("hips",), T=2)
    with pytest.raises(DatasetError, match=r"subjects \['00145'\] are not in"):
        cape_raw.pack_cape_raw(root, tmp_path / "x.npz", body, subjects=["00145"])
    with pytest.raises(ClothingTypeError, match="unknown clothing type 'poncho'"):
        cape_raw.pack_cape_raw(root, tmp_path / "x.npz", body, outfits=["poncho"])
    # a body of another size: CAPE needs the SMPL model
    small = make_body(subdivisions=2, name="small")
    with pytest.raises(DatasetError, match=rf"CAPE data has {body.num_vertices} vertices.*'small' has "
                                           rf"{small.num_vertices}.*load your SMPL model"):
        cape_raw.pack_cape_raw(root, tmp_path / "x.npz", small)
    # a sequence folder whose prefix is not a clothing type
    (root / "sequences" / "00032" / "tshirt_hips").mkdir()
    with pytest.raises(DatasetError, match=r"tshirt_hips.*<cloth>_<seq>.*shortlong"):
        cape_raw.pack_cape_raw(root, tmp_path / "x.npz", body)
    (root / "sequences" / "00032" / "tshirt_hips").rmdir()
    # a frame without v_cano
    f = next((root / "sequences" / "00032" / "shortlong_hips").glob("*.npz"))
    np.savez(f, pose=np.zeros(72))
    with pytest.raises(DatasetError, match=r"lacks the keys \['v_cano'\]"):
        cape_raw.pack_cape_raw(root, tmp_path / "x.npz", body, progress=False)
    assert not (tmp_path / "x.npz").exists()


def test_same_arrays_give_the_same_bytes(tmp_path, body):
    a = fake_arrays(body.num_vertices, seed=3)
    ds.pack(tmp_path / "a.npz", body=body, **a)
    import time
    time.sleep(1.1)  # zip entries would carry a different timestamp
    ds.pack(tmp_path / "b.npz", body=body, **a)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


def test_shipped_sample_loads_and_meets_the_quality_targets():
    data = synthcape.load_sample()
    spec = synthcape.SynthSpec.from_profile("ci")
    assert len(data) == spec.sequences * spec.frames and data.num_vertices == 1998
    q = data.meta["generator"]["quality"]
    assert q["front_hem_rise_cm_mean"] >= 2.0          # a shirt rises with raised arms
    assert q["inside_body_fraction"] < 0.01            # < 1 % of garment vertices inside the body
    assert q["flipped_triangle_fraction"] < 0.03       # < 3 % flipped garment triangles
    parts = splits.split(data, heldout_motions=())
    assert sum(len(v) for v in parts.values()) == len(data)


def test_plan_hash_sees_which_frames_not_their_last_bits(tmp_path):
    from cape_lite.body.smpl import load_body_cached
    from cape_lite.data.synthcape import load_sample
    from _regenerated import regenerated_copy
    body, d = load_body_cached("openbody-2k"), load_sample()
    again = regenerated_copy(d, tmp_path / "again.npz", body)
    assert again.meta["sha256"] != d.meta["sha256"] and not np.array_equal(again.disp, d.disp)
    assert ds.plan_hash(again) == ds.plan_hash(d)
    assert ds.plan_hash(regenerated_copy(d, tmp_path / "shapes.npz", body, betas_shift=0.1)) != ds.plan_hash(d)
    assert ds.plan_hash(regenerated_copy(d, tmp_path / "v99.npz", body, version=99)) != ds.plan_hash(d)
    assert ds.plan_hash(d.select(d.seq_id != d.seq_id[0])) != ds.plan_hash(d)
