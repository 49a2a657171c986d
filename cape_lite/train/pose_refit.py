"""The pose blend shapes fitted in closed form after training (a departure from the paper, notebook 05).

Trained end to end, the course generator's blend shapes respond to the pose like one linear map per
clothing type: along the arms-up ramp its change correlates +0.65 with the drape's, where a ridge
regression bilinear in the pose and the network's own code reaches +0.78 (notebook 06). The
optimiser does not find that map — neither at a higher rank nor with a ridge penalty on the blend
shapes (notebook A5) — while least squares does, in seconds. So the course fits it after training:

1. encode every training frame to its μ and decode it under its own pose: the residual
   ``D − G(μ, θ, c)`` is what the trained network misses;
2. regress that residual, by ridge regression, on the blend shapes' own features (R(θ) − I) ⊗ [c, μ]
   (:func:`cape_lite.nn.model.pose_blend_features`: zero at the rest pose, so the code-only part of
   the residual is left to the network). The penalty α is chosen by cross-validation over the
   training *sequences* (whole sequences held out, never frames of one sequence on both sides);
3. add the fitted map to the network's own blend shapes and store the sum at rank ``rank`` (the
   rank-r map closest to it on the training frames' features: reduced-rank regression) as the
   blend shapes of a code-reading generator (``pose_blend_code=True``).

The encoder, the decoder and the condition networks are kept as they were trained. Under several
processes (data-parallel training) the processes share the work: each encodes its share of the
frames and cross-validates its share of the folds, the sums are added, and every process gets the
same generator (rank 0 stores it); ``load_checkpoint`` gives every reader the refitted one.
Most of the fit's time is step 1, one forward pass of the network per frame; the linear algebra
(one eigendecomposition of the K × K Gram matrix per fold, K = 126 · (4 + nz)) is the rest.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from ..nn.model import CAPE, N_CLOTHING, POSE_DIM, pose_blend_features

__all__ = ["refit_pose_blend", "refit_state", "report_from_state", "with_refit", "DEFAULT_ALPHAS"]

#: the ridge penalties the cross-validation chooses from (standardised displacement units)
DEFAULT_ALPHAS = (10.0, 100.0, 1000.0, 10000.0)


def _check(model, data, idx, alphas, rank, folds):
    if not isinstance(model, CAPE):
        raise TypeError(f"refit_pose_blend needs a cape_lite CAPE generator, got {type(model).__name__}")
    if not model.config.conditional:
        raise ValueError("refit_pose_blend needs a conditional generator (the blend shapes read the pose condition)")
    if model.config.pose_local or model.config.coverage:
        raise ValueError("refit_pose_blend fits the global pose blend shapes of an ungated decoder; this generator's "
                         "pose path is local (pose_local) or its output gated (coverage): train it with pose_refit_rank=0")
    if not (isinstance(rank, int) and rank >= 1):
        raise ValueError(f"rank must be a positive integer, got {rank!r}")
    alphas = tuple(alphas)
    if not alphas or any(not (isinstance(a, (int, float)) and a > 0 and np.isfinite(a)) for a in alphas):
        raise ValueError(f"alphas must be positive finite ridge penalties, got {alphas!r}")
    if not (isinstance(folds, int) and folds >= 2):
        raise ValueError(f"folds must be an integer ≥ 2, got {folds!r}")
    if data.num_vertices != model.num_vertices:
        raise ValueError(f"the data has {data.num_vertices} vertices per frame, the generator {model.num_vertices}")
    idx = np.asarray(idx, dtype=np.int64)
    if idx.ndim != 1 or len(idx) == 0:
        raise ValueError(f"train_idx must be a non-empty 1-D index array, got shape {idx.shape}")
    if len(np.unique(np.asarray(data.seq_id)[idx])) < folds:
        raise ValueError(f"cross-validating over {folds} folds of sequences needs at least {folds} training "
                         f"sequences, got {len(np.unique(np.asarray(data.seq_id)[idx]))}")
    return idx, alphas


@torch.no_grad()
def _features_and_residual(model, data, idx, batch):
    """X (M, K) the blend shapes' features with the frames' own μ, and Y (M, 3N) the residual the
    trained network leaves, in its standardised units."""
    dev = model.out_bias.device
    X, Y = [], []
    for i in range(0, len(idx), batch):
        j = idx[i:i + batch]
        disp = torch.as_tensor(np.asarray(data.disp[j]), dtype=torch.float32, device=dev)
        rot = torch.as_tensor(np.asarray(data.rot[j]), dtype=torch.float32, device=dev)
        clo = torch.as_tensor(np.asarray(data.clo_label[j]), dtype=torch.float32, device=dev)
        mu, _ = model.encode(disp, rot, clo)
        res = model.normalize(disp) - model.normalize(model.decode(mu, rot, clo))
        X.append(pose_blend_features(rot.double(), torch.cat([clo, mu], -1).double()).cpu().numpy())
        Y.append(res.reshape(len(j), -1).double().cpu().numpy())
    return np.concatenate(X), np.concatenate(Y)


def _summed(ranks, a: np.ndarray, what: str) -> np.ndarray:
    """The sum of the float64 array ``a`` over the processes of ``ranks`` (``a`` itself alone)."""
    if ranks is None or ranks.world_size == 1:
        return a
    return ranks.all_reduce(torch.from_numpy(np.ascontiguousarray(a)), what).numpy()


def refit_pose_blend(model: CAPE, data, train_idx, *, alphas=DEFAULT_ALPHAS, rank: int = 256, folds: int = 4,
                     seed: int = 0, batch: int = 16, ranks=None) -> tuple[CAPE, dict]:
    """A copy of the trained ``model`` whose blend shapes read the code, fitted in closed form on the
    residual it leaves on the training frames ``train_idx`` of ``data`` (a
    :class:`~cape_lite.data.datasets.ClothingData`); see the module's text for the three steps.

    ``alphas``: the ridge penalties to choose from by ``folds``-fold cross-validation over the
    training sequences (``seed`` shuffles them into folds); ``rank``: the blend shapes' rank;
    ``batch``: frames per forward pass (16 is the fastest per frame on a 2-core CPU; larger
    batches are slower); ``ranks``: under data-parallel training, the
    :class:`~cape_lite.train.distributed.Ranks` of a process — every process must call it, each
    encodes its share of the frames and cross-validates its share of the folds, and each gets the
    same generator.
    Returns (the new generator, in eval mode; a report: 'alpha' (chosen), 'cv_mm' {α: the held-out
    residual's mean per-vertex error in mm}, 'cv_se_mm' (the best one's standard error over the folds; the
    strongest penalty within it is chosen), 'residual_mm' (the trained network's own on those
    frames), 'rank', 'kept' (the fraction of the map's squared norm on those features that the rank keeps), 'frames')."""
    idx, alphas = _check(model, data, train_idx, alphas, rank, folds)
    me, world = (0, 1) if ranks is None else (ranks.rank, ranks.world_size)
    c = model.config
    N, K = model.num_vertices, POSE_DIM * (N_CLOTHING + c.nz)
    # every process encodes its share of the frames; the shares are summed into the whole X, Y
    # (each row is written by one process, zeros elsewhere: the sum is exact)
    share = np.array_split(np.arange(len(idx)), world)[me]
    was_training = model.training
    model.eval()
    try:
        Xs, Ys = _features_and_residual(model, data, idx[share], batch)
    finally:
        model.train(was_training)
    if world > 1:
        X, Y = np.zeros((len(idx), K)), np.zeros((len(idx), 3 * N))
        X[share], Y[share] = Xs, Ys
        del Xs, Ys
        X, Y = _summed(ranks, X, "gathering the pose refit's features"), _summed(ranks, Y, "gathering the pose refit's residuals")
    else:
        X, Y = Xs, Ys
    if not (np.isfinite(X).all() and np.isfinite(Y).all()):
        raise ValueError("the generator's codes or reconstructions of the training frames are not finite")
    scale = (model.disp_scale.expand(N, 3) if model.disp_scale.ndim else model.disp_scale.repeat(N, 3)).reshape(-1)
    scale_mm = 1000.0 * scale.double().cpu().numpy()

    def err_sum_mm(res):  # a standardised residual (M, 3N) as its per-vertex distances' sum in mm
        return float(np.linalg.norm((res * scale_mm).reshape(len(res), N, 3), axis=-1).mean(-1).sum())

    seqs = np.asarray(data.seq_id)[idx]
    order = np.unique(seqs)
    np.random.default_rng(seed).shuffle(order)
    held_out = [np.flatnonzero(np.isin(seqs, held)) for held in np.array_split(order, folds)]
    mine = [f for f in range(folds) if f % world == me]
    # the folds' own Gram blocks (each process its folds'); their sums are the whole XᵀX and XᵀY
    blocks = {f: (X[held_out[f]].T @ X[held_out[f]], X[held_out[f]].T @ Y[held_out[f]]) for f in mine}
    XtX = _summed(ranks, sum(b[0] for b in blocks.values()) if blocks else np.zeros((K, K)), "the pose refit's XᵀX")
    XtY = _summed(ranks, sum(b[1] for b in blocks.values()) if blocks else np.zeros((K, 3 * N)), "the pose refit's XᵀY")
    cv = np.zeros((len(alphas), folds))            # held-out error sums (mm · frames), per penalty and fold
    for f in mine:
        m = held_out[f]
        # one eigendecomposition per fold serves every penalty: W(α) = Q (Λ + α)⁻¹ Qᵀ B
        lam, Q = np.linalg.eigh(XtX - blocks[f][0])
        QtB, XQ = Q.T @ (XtY - blocks[f][1]), X[m] @ Q
        for i, a in enumerate(alphas):
            cv[i, f] = err_sum_mm(Y[m] - (XQ / (np.maximum(lam, 0.0) + a)) @ QtB)
    del blocks
    cv = _summed(ranks, cv, "the pose refit's cross-validation")
    sizes = np.asarray([len(m) for m in held_out], dtype=np.float64)
    cv_mm = {a: float(cv[i].sum() / len(idx)) for i, a in enumerate(alphas)}
    # the one-standard-error rule: the strongest penalty whose held-out error is within one standard
    # error (over the folds) of the best; the ramps leave the training poses, where a weaker
    # penalty's map overshoots (notebook A5's α sweep)
    best = min(range(len(alphas)), key=lambda i: cv_mm[alphas[i]])
    se = float((cv[best] / sizes).std(ddof=1) / np.sqrt(folds))
    alpha = max(a for a in alphas if cv_mm[a] <= cv_mm[alphas[best]] + se)
    eye = np.eye(K)
    W = np.linalg.solve(XtX + alpha * eye, XtY)                     # (K, 3N)

    total = W.T.copy()                                              # (3N, K): the map in the model's layout
    if model.blend_out is not None:                                 # + the trained blend shapes
        own = (model.blend_out.weight.detach().double() @ model.blend_in.weight.detach().double()).cpu().numpy()
        total[:, :own.shape[1]] += own                              # the clothing part leads both layouts
    # the best rank-r map for the training frames' features (reduced-rank regression): the SVD of
    # the map seen through the features' covariance Σ = LLᵀ, not of its weights alone — its right
    # singular vectors and values from the (K, K) Gram AᵀA of A = total·L (K < 3N: cheaper than
    # the SVD of A itself, and exact to float64's precision for the leading directions kept)
    L = np.linalg.cholesky(XtX / len(X) + 1e-6 * np.trace(XtX / len(X)) / K * eye)
    A = total @ L
    S2, V = np.linalg.eigh(A.T @ A)
    S2, V = np.maximum(S2[::-1], 0.0), V[:, ::-1]                   # descending
    r = min(rank, K)
    kept = float(S2[:r].sum() / max(S2.sum(), 1e-300))
    w_in = np.zeros((rank, K))
    w_out = np.zeros((3 * N, rank))
    w_in[:r], w_out[:, :r] = np.linalg.solve(L.T, V[:, :r]).T, A @ V[:, :r]   # U S = A V
    dtype = model.out_bias.dtype
    new = with_refit(model, {"rank": rank, "blend_in": torch.as_tensor(w_in, dtype=dtype),
                             "blend_out": torch.as_tensor(w_out, dtype=dtype)})
    report = {"alpha": float(alpha), "cv_mm": cv_mm, "cv_se_mm": se, "residual_mm": err_sum_mm(Y) / len(Y), "rank": rank,
              "kept": kept, "frames": int(len(idx))}
    return new.eval(), report


def refit_state(refitted: CAPE, report: dict, step: int, recipe: dict | None = None) -> dict:
    """What a checkpoint stores of a refit (beside the trained weights it was made from): the blend
    shapes, their rank, the step of the weights they were fitted to, the report (cv_mm as [α, mm]
    pairs: a checkpoint's dicts hold string keys) and the ``recipe`` (alphas, folds, seed) a reuse must
    share."""
    rep = {k: v for k, v in report.items() if k != "cv_mm"}
    rep["cv_mm"] = [[float(a), float(v)] for a, v in report["cv_mm"].items()]
    return {"rank": int(refitted.config.pose_blend), "step": int(step), "report": rep, "recipe": dict(recipe or {}),
            "blend_in": refitted.blend_in.weight.detach().cpu().clone(),
            "blend_out": refitted.blend_out.weight.detach().cpu().clone()}


def report_from_state(state: dict) -> dict:
    """The report of a stored refit (:func:`refit_state`), with 'cv_mm' as {α: mm} again."""
    rep = dict(state["report"])
    rep["cv_mm"] = {float(a): float(v) for a, v in rep.get("cv_mm", [])}
    return rep


def with_refit(model: CAPE, state: dict) -> CAPE:
    """The trained ``model`` with the stored refit ``state`` (:func:`refit_state`) in place of its
    blend shapes: the generator the refit made. ValueError when the state does not fit the model."""
    try:
        rank, w_in, w_out = int(state["rank"]), state["blend_in"], state["blend_out"]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"the stored pose refit is incomplete (expected rank, blend_in, blend_out): {e!r}") from e
    K = POSE_DIM * (N_CLOTHING + model.config.nz)
    if not (torch.is_tensor(w_in) and torch.is_tensor(w_out)) or tuple(w_in.shape) != (rank, K) \
            or tuple(w_out.shape) != (3 * model.num_vertices, rank):
        raise ValueError(f"the stored pose refit's blend shapes do not fit this generator: expected ({rank}, {K}) and "
                         f"({3 * model.num_vertices}, {rank}), got {getattr(w_in, 'shape', None)} and {getattr(w_out, 'shape', None)}")
    with torch.random.fork_rng(devices=[]):  # the copy's initial weights are replaced: leave the caller's RNG alone
        new = CAPE(replace(model.config, pose_blend=rank, pose_blend_code=True), model.sampling)
    new = new.to(model.out_bias.device)
    state_dict = {k: v for k, v in model.state_dict().items() if not k.startswith(("blend_in.", "blend_out."))}
    state_dict.update({"blend_in.weight": w_in, "blend_out.weight": w_out})
    new.load_state_dict(state_dict)
    return new.train(model.training)
