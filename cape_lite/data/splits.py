"""Train / test / unseen-pose splits of a packed dataset, by whole sequence.

Taught in ``notebooks/02_clothing_as_displacements.ipynb``. Adjacent frames of a captured or
simulated motion differ by about 0.25 mm, far below any model's error, so a split inside a
sequence leaks; whole motion types are held out for the unseen-pose test, as CAPE holds out
sequences.
"""
from __future__ import annotations

import numpy as np

from .clothing import CLOTHING_TYPES
from .datasets import ClothingData, DatasetError
from ..body.poses import MOTIONS

__all__ = ["DEFAULT_HELDOUT_MOTIONS", "split"]

#: Motion types held out for the unseen-pose test by default (from ``poses.MOTIONS``): punches
#: (arms forward, elbows bent) and lunges (one leg forward, one back) combine joint angles the
#: other motions reach only separately.
DEFAULT_HELDOUT_MOTIONS = ("punch", "lunge")
assert all(m in MOTIONS for m in DEFAULT_HELDOUT_MOTIONS)


def split(data: ClothingData, test_fraction: float = 0.2, heldout_motions=None, seed: int = 0) -> dict:
    """Train / test / unseen-pose split by whole sequence. Taught in notebook 02.

    Returns {'train', 'test', 'unseen_pose'}: sorted int64 index arrays into ``data``.
    'unseen_pose' holds every frame of the ``heldout_motions`` (motion types never seen in
    training: CAPE's held-out-pose test). None (the default) means those of
    ``DEFAULT_HELDOUT_MOTIONS`` that occur in the data (a small dataset may lack some); motions
    named explicitly must occur, and ``()`` holds none out. Of the other sequences, ``round(test_fraction · n)``
    of the n sequences of each outfit type go to 'test' (at least one, and at least one left
    for training, when an outfit has two or more sequences and test_fraction > 0), the rest to
    'train'. Deterministic given ``seed`` (each outfit type draws from its own generator, so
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
    unseen_mask = np.isin(data.motion, heldout) if heldout else np.zeros(len(data), dtype=bool)
    outfit = data.outfit
    seqs = data.sequences()
    test_mask = np.zeros(len(data), dtype=bool)
    by_outfit = {o: [] for o in range(len(CLOTHING_TYPES))}
    for sid, idx in seqs.items():
        if len(set(data.motion[idx].tolist())) > 1 or len(set(outfit[idx].tolist())) > 1:
            raise DatasetError(f"sequence {sid} mixes motions or outfits: cannot split by whole sequence")
        if not unseen_mask[idx[0]]:
            by_outfit[int(outfit[idx[0]])].append(sid)
    for o, ids in by_outfit.items():
        n = len(ids)
        if n == 0:
            continue
        n_test = int(round(test_fraction * n))
        if test_fraction > 0 and n >= 2:
            n_test = min(max(n_test, 1), n - 1)
        rng = np.random.default_rng([int(seed), o])
        for sid in np.asarray(sorted(ids))[rng.permutation(n)[:n_test]]:
            test_mask[seqs[int(sid)]] = True
    train_mask = ~unseen_mask & ~test_mask
    return {k: np.where(m)[0].astype(np.int64) for k, m in
            (("train", train_mask), ("test", test_mask), ("unseen_pose", unseen_mask))}
