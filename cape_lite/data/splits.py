"""Train / test / unseen-pose / unseen-outfit splits of a packed dataset, by whole sequence.

Taught in ``notebooks/02_clothing_as_displacements.ipynb``. Adjacent frames of a captured or
simulated motion differ by about 0.25 mm, far below any model's error, so a split inside a
sequence leaks. CAPE's test set is held-out sequences of the subjects and outfits it trains on
('test'); whole motion types are held out for the unseen-pose test; whole subjects, in their own
outfits, for the unseen-outfit test (a generalisation the paper does not report).
"""
from __future__ import annotations

import numpy as np

from .datasets import ClothingData, DatasetError
from ..body.poses import MOTIONS

__all__ = ["DEFAULT_HELDOUT_MOTIONS", "HELDOUT_SPLITS", "split", "heldout_frames"]

#: the splits no network trains on
HELDOUT_SPLITS = ("test", "unseen_pose", "unseen_outfit")

#: Motion types held out for the unseen-pose test by default (from ``poses.MOTIONS``): punches
#: (arms forward, elbows bent) and lunges (one leg forward, one back) combine joint angles the
#: other motions reach only separately.
DEFAULT_HELDOUT_MOTIONS = ("punch", "lunge")
assert all(m in MOTIONS for m in DEFAULT_HELDOUT_MOTIONS)


def split(data: ClothingData, test_fraction: float = 0.2, heldout_motions=None, seed: int = 0,
          heldout_subjects=None) -> dict:
    """Train / test / unseen-pose / unseen-outfit split by whole sequence. Taught in notebook 02.

    Returns {'train', 'test', 'unseen_pose', 'unseen_outfit'}: sorted int64 index arrays into
    ``data``. 'unseen_outfit' holds every frame of the ``heldout_subjects`` (subject ids; None:
    those the generator names in ``meta['generator']['heldout_subjects']``, none for data that
    names none, e.g. CAPE's): new bodies in new garments.
    'unseen_pose' holds every frame of the ``heldout_motions`` (motion types never seen in
    training: CAPE's held-out-pose test). None (the default) means those of
    ``DEFAULT_HELDOUT_MOTIONS`` that occur in the data (a small dataset may lack some); motions
    named explicitly must occur, and ``()`` holds none out. Of the other sequences, ``round(test_fraction · n)``
    of the n sequences of each outfit go to 'test' (at least one, and at least one left
    for training, when an outfit has two or more sequences and test_fraction > 0), the rest to
    'train' — an outfit is a garment (``data.outfit_id``) where the data records which, else a
    clothing type. Where garments are recorded, the test sequences are other takes of motions
    the outfit also performs in training, one per motion, while it has such repeats (CAPE's test
    set: held-out sequences of subjects and outfits, in motions they also trained on). Deterministic given ``seed`` (each outfit draws from its own generator, so
    adding an outfit does not reshuffle the others).

    Why whole sequences: adjacent frames of a captured or simulated motion differ by about
    0.25 mm, far below the model's error, so a test frame whose neighbours are in the
    training set measures memorisation, not generalisation.
    """
    if not 0 <= test_fraction < 1:
        raise DatasetError(f"test_fraction must be in [0, 1), got {test_fraction}")
    if isinstance(heldout_motions, str):
        heldout_motions = (heldout_motions,)
    present = sorted(set(data.motion.tolist()))
    if heldout_motions is None:
        heldout_motions = [m for m in DEFAULT_HELDOUT_MOTIONS if m in present]
    heldout = tuple(heldout_motions)
    absent = [m for m in heldout if m not in present]
    if absent:
        raise DatasetError(f"held-out motions {absent} do not occur in the data; it has {present} "
                           "(pass heldout_motions=... with some of those, or () for no unseen-pose split)")
    if heldout_subjects is None:
        gen = (data.meta or {}).get("generator")
        heldout_subjects = (gen.get("heldout_subjects") if isinstance(gen, dict) else None) or ()
    heldout_subjects = np.asarray(list(heldout_subjects), np.int64)
    if heldout_subjects.size and data.subject is None:
        raise DatasetError(f"held-out subjects {heldout_subjects.tolist()} asked for, but the data records no subjects")
    outfit_mask = (np.isin(data.subject, heldout_subjects) if heldout_subjects.size
                   else np.zeros(len(data), dtype=bool))
    unseen_mask = (np.isin(data.motion, heldout) if heldout else np.zeros(len(data), dtype=bool)) & ~outfit_mask
    outfit = data.outfit
    garment = data.outfit_id if data.outfit_id is not None else outfit
    seqs = data.sequences()
    test_mask = np.zeros(len(data), dtype=bool)
    by_outfit = {}
    for sid, idx in seqs.items():
        if len(set(data.motion[idx].tolist())) > 1 or len(set(outfit[idx].tolist())) > 1:
            raise DatasetError(f"sequence {sid} mixes motions or outfits: cannot split by whole sequence")
        if not unseen_mask[idx[0]] and not outfit_mask[idx[0]]:
            by_outfit.setdefault(int(garment[idx[0]]), []).append(sid)
    for o, ids in sorted(by_outfit.items()):
        n = len(ids)
        if n == 0:
            continue
        n_test = int(round(test_fraction * n))
        if test_fraction > 0 and n >= 2:
            n_test = min(max(n_test, 1), n - 1)
        rng = np.random.default_rng([int(seed), o])
        order = np.asarray(sorted(ids))[rng.permutation(n)]
        for sid in (_held_out_sequences(order, data.motion, seqs, n_test) if data.outfit_id is not None else order[:n_test]):
            test_mask[seqs[int(sid)]] = True
    train_mask = ~unseen_mask & ~test_mask & ~outfit_mask
    return {k: np.where(m)[0].astype(np.int64) for k, m in
            (("train", train_mask), ("test", test_mask), ("unseen_pose", unseen_mask), ("unseen_outfit", outfit_mask))}


def heldout_frames(parts: dict) -> np.ndarray:
    """The sorted frame indices of a :func:`split` that no network trains on (:data:`HELDOUT_SPLITS`)."""
    return np.sort(np.concatenate([np.asarray(parts.get(k, ()), np.int64) for k in HELDOUT_SPLITS]))


def _held_out_sequences(order, motion, seqs, n_test: int) -> list:
    """``n_test`` of one outfit's sequences (``order``: its sequence ids, shuffled) for the test
    split, each of a motion the outfit also performs in a sequence left for training where the
    outfit has such repeats (CAPE's test set: other takes of motions its subjects also trained on),
    one per motion first; the rest in the shuffled order."""
    left = {}
    for sid in order:
        left.setdefault(str(motion[seqs[int(sid)][0]]), []).append(int(sid))
    picked, chosen_motions = [], set()
    for sid in order:  # first: one take of each repeated motion, keeping a take for training
        m = str(motion[seqs[int(sid)][0]])
        if len(picked) < n_test and m not in chosen_motions and len(left[m]) >= 2:
            picked.append(int(sid))
            chosen_motions.add(m)
            left[m].remove(int(sid))
    for sid in order:  # then whatever is needed, in the shuffled order
        if len(picked) >= n_test:
            break
        if int(sid) not in picked:
            picked.append(int(sid))
    return picked
