"""Does the clothing follow the pose? CAPE's title claim and its Fig. 6 ("local deformation
changes along with pose"), measured against the drape's own answer.

For fresh outfits of every clothing type, the drape (:class:`cape_lite.data.drape.Draper`, the
generator of SynthCAPE) carries each garment from the A-pose along a *ramp* to another pose and
holds it there, so that it settles; its change of displacements ΔD = D(end) − D(start) is the
ground truth. The model encodes the start frame (μ) and decodes that code under both poses. Per
ramp, clothing type and region (every vertex covered at both ends, the garment's hem, elbows,
knees, armpits):

* ``data_mm`` / ``model_mm``: mean |ΔD| per vertex (mm) of the drape and of the model;
* ``ratio``: model_mm / data_mm — 1 when the model moves the clothing as much as the drape;
* ``correlation``: Σ ⟨ΔD_model, ΔD_data⟩ / (‖ΔD_model‖ ‖ΔD_data‖) over the region's vertices (the
  cosine of the two stacked change fields, uncentred): 1 when the model moves it the same way;
* ``correlation_low``: the same against the drape's change without its fold texture (the low band
  of the graph spectrum, :mod:`cape_lite.data.detail`), and ``low_ceiling`` the correlation of
  that low band with the whole change — what a model that got the garment-scale change exactly
  right and the folds not at all would score as ``correlation``;
* ``low_band_correlation`` / ``high_band_correlation``: the model's change against the drape's
  within each band of the graph spectrum — the garment-scale change and the fold texture's change
  (both changes split the same way, over the region's vertices). Together with ``low_ceiling``
  they say where a correlation is lost;
* ``bare_mm`` / ``bare_data_mm``: mean |ΔD| of the model and of the drape on the skin the drape
  leaves bare at both ends (the clothed region: head, hands and feet are not scored). The drape
  does not move bare skin, so a model that does puts cloth where there is none — the fault a
  measure over covered vertices alone cannot see (shorts that read as trousers once the arms go
  up). They are per group of outfits (a clothing type, all, one outfit), so every region's row of
  a group repeats them; NaN for a group the drape leaves no bare skin on.

:func:`linear_response` gives the same measure a reference to stand beside a model: a ridge
regression from the pose features to the displacements fitted on training frames, one per
clothing type (the pose part of Table 2's pose-linear row) or one per garment.

The drape is quasi-static (a frame draped through its ramp is within a fraction of a millimetre of
the same frame draped alone); each ramp still holds the A-pose before it and its end pose after it,
and the two held frames are compared. A region the ramp does not move in the drape (mean |ΔD| under
``MIN_DATA_MM``: the knees in an elbow curl) has no response to measure and gets no row. Taught in
notebook 06 (Fig. 6).
"""
from __future__ import annotations

import numpy as np
import torch

from ..body.poses import NAMED_POSES
from ..body.smpl import JOINT_NAMES, load_body_cached
from ..data.clothing import CLOTHING_TYPES
from ..data.detail import spectral_basis
from ..data.drape import Draper
from ..data.garments import make_garment, sample_factors
from ..data.synthcape import transfer_weights
from ..nn.model import clothed_region_mask
from ..nn.baselines import PoseLinearBaseline, _pose_features
from .generate import dress, encode, posterior_codes

__all__ = ["RAMPS", "REGIONS", "MIN_DATA_MM", "ramp_poses", "ramp_targets", "pose_response", "linear_response",
           "fig6_beside_drape"]

#: a region whose drape moves by less than this (mean |ΔD|, mm) along a ramp has nothing to follow
MIN_DATA_MM = 0.05


def _end_pose(**joints) -> np.ndarray:
    """The A-pose with some joints' axis-angle rotations replaced (radians)."""
    p = NAMED_POSES["a-pose"].copy().reshape(24, 3)
    for name, rot in joints.items():
        p[JOINT_NAMES.index(name)] = rot
    return p.reshape(72)


#: ramp name → the pose it ends in (each starts in the A-pose)
RAMPS = {
    "arms up": NAMED_POSES["arms-up"].reshape(72).copy(),
    # the squat's legs and spine with the A-pose's arms: the ramp moves what a squat moves
    "squat": _end_pose(**{name: NAMED_POSES["squat"][j] for j, name in enumerate(JOINT_NAMES)
                          if name not in ("left_shoulder", "right_shoulder") and NAMED_POSES["squat"][j].any()}),
    "elbow curl": _end_pose(left_elbow=(0, -1.6, 0), right_elbow=(0, 1.6, 0)),
    "forward bend": _end_pose(spine1=(0.35, 0, 0), spine2=(0.3, 0, 0), spine3=(0.2, 0, 0)),
    "leg swing": _end_pose(left_hip=(-0.9, 0, 0)),
    "torso twist": _end_pose(spine1=(0, 0.25, 0), spine2=(0, 0.25, 0), spine3=(0, 0.2, 0)),
}

#: named regions: (joints, radius m) — vertices of the rest body within the radius of the joints
REGIONS = {"elbows": (("left_elbow", "right_elbow"), 0.08), "knees": (("left_knee", "right_knee"), 0.09),
           "armpits": (("left_shoulder", "right_shoulder"), 0.10)}


def ramp_poses(end, frames: int = 20, hold: int = 6) -> np.ndarray:
    """(frames, 72): the A-pose held for ``hold`` frames, carried linearly (in axis-angle) to
    ``end`` over the frames between, and ``end`` held for the last ``hold`` frames. The drape is
    compared at frame ``hold − 1`` (settled in the A-pose) and at the last frame (settled at the end)."""
    if hold < 1 or frames - 2 * hold < 1:
        raise ValueError(f"hold must be ≥ 1 and leave a ramp between the two holds (frames − 2·hold ≥ 1), got "
                         f"hold={hold}, frames={frames}")
    start, end = NAMED_POSES["a-pose"].reshape(72), np.asarray(end, np.float64).reshape(72)
    t = np.clip((np.arange(frames) - (hold - 1)) / (frames - 2 * hold + 1), 0, 1)[:, None]
    return (1 - t) * start + t * end


def ramp_targets(out_body, types=CLOTHING_TYPES, outfits_per_type: int = 2, ramps=None, frames: int = 20,
                 hold: int = 6, seed: int = 0, sim_body=None, progress: bool = False, outfits=None) -> dict:
    """The drape's ground truth: fresh outfits (``outfits_per_type`` of each type, factors drawn
    with ``seed``, average shape) draped on ``sim_body`` (default the out body) through every
    ramp and transferred to ``out_body`` as SynthCAPE is. Returns {'types': [S], 'hem': (S, N)
    bool, 'betas': (S, 10) the bodies' shapes, ramp: {'pose': (2, 72), 'disp': (S, 2, N, 3) start and end, 'covered': (S, 2, N)}}.

    ``outfits``: instead of fresh ones, these outfits — dicts with 'type', 'factors' and 'betas'
    (the subject's shape), e.g. :func:`cape_lite.data.synthcape.outfits` of a training set: the
    model's outfits in poses it never saw them in."""
    ramps = RAMPS if ramps is None else ramps
    sim = sim_body if sim_body is not None else out_body
    if outfits is None:
        rng = np.random.default_rng(seed)
        outfits = [dict(type=t, factors=sample_factors(t, rng), betas=np.zeros(10))
                   for t in types for _ in range(outfits_per_type)]
    for o in outfits:
        if o.get("type") not in CLOTHING_TYPES:
            raise ValueError(f"outfit type must be one of {CLOTHING_TYPES}, got {o.get('type')!r}")
    kinds = [o["type"] for o in outfits]
    shapes = np.stack([np.asarray(o.get("betas", np.zeros(10)), np.float64).reshape(10) for o in outfits])
    garments = [make_garment(sim, b, o["factors"]) for o, b in zip(outfits, shapes)]
    idx, w = transfer_weights(sim, out_body) if sim is not out_body else (None, None)
    to_out = (lambda a: np.einsum("nk,...nkc->...nc", w, a[..., idx, :])) if idx is not None else (lambda a: a)
    hem = np.stack([g.hem for g in garments]).astype(np.float64)[..., None]
    out = {"types": kinds, "hem": to_out(hem)[..., 0] >= 0.5, "betas": shapes}
    draper = Draper(sim)
    for name, end in ramps.items():
        poses = ramp_poses(end, frames, hold)
        r = draper.drape(garments, shapes, np.repeat(poses[None], len(garments), 0), progress=progress)
        ends = [hold - 1, frames - 1]  # both settled: a drape's first frames still carry its start
        D = r.disp[:, ends].double().cpu().numpy()
        cov = r.covered[:, ends].cpu().numpy().astype(np.float64)[..., None]
        out[name] = {"pose": poses[ends], "disp": to_out(D), "covered": to_out(cov)[..., 0] >= 0.5}
    return out


def _cos(a, b) -> float:
    d = np.linalg.norm(a) * np.linalg.norm(b)
    return float((a * b).sum() / d) if d > 0 else float("nan")


def _ramp_names(targets) -> list:
    return [k for k in targets if k not in ("types", "hem", "betas")]


def _region_masks(body, hem) -> dict:
    """name → (N,) or (S, N) bool vertex masks (the hem is per garment)."""
    with torch.no_grad():
        J = body.rest_joints(torch.zeros(1, body.num_betas, dtype=body.dtype))[0].cpu().numpy()
    v = body.v_template.detach().cpu().numpy()
    masks = {"covered": None, "hem": hem}
    for name, (joints, radius) in REGIONS.items():
        m = np.zeros(len(v), bool)
        for j in joints:
            c = J[JOINT_NAMES.index(j)]
            near = np.linalg.norm(v - c, axis=1) < radius
            m |= near & (v[:, 1] < c[1]) if name == "armpits" else near
        masks[name] = m
    return masks


def pose_response(model, targets: dict | None = None, body=None, per_outfit: bool = False, fields: dict | None = None,
                  **target_kw) -> list:
    """Rows {'ramp', 'clothing', 'outfit', 'region', 'vertices', 'data_mm', 'model_mm', 'ratio',
    'correlation', 'correlation_low', 'low_ceiling', 'low_band_correlation', 'high_band_correlation',
    'bare_mm', 'bare_data_mm'} per ramp × clothing type × region that the drape moves (by
    ``MIN_DATA_MM`` or more), and per ramp over every type (``clothing='all'``); ``outfit`` is None in
    these. With ``per_outfit`` also the rows of each outfit alone (``outfit``: its index in the
    targets, ``clothing``: its type) — the unit to bootstrap over; ``MIN_DATA_MM`` then applies to
    each outfit's own change. ``targets`` from :func:`ramp_targets` (made here with ``target_kw``
    when None, on the model's body). The model encodes each outfit's start frame (μ) and decodes it
    under the ramp's start and end poses. ``fields``: instead of a model's decodes, any predictor's
    displacements at both ends, {ramp: (S, 2, N, 3)} (e.g. :func:`linear_response`); ``model`` is
    then not used and ``body`` is needed."""
    if fields is None or body is None:
        if model is None:
            raise ValueError("pose_response needs a model, or fields= and body=")
        body = body if body is not None else load_body_cached(model.config.body)
    if targets is None:
        targets = ramp_targets(body, **target_kw)
    kinds = targets["types"]
    S = len(kinds)
    regions = _region_masks(body, targets["hem"])
    scored = clothed_region_mask(body)
    basis = spectral_basis(body.faces.cpu().numpy(), body.num_vertices)
    groups = [(c, None, [s for s in range(S) if c in ("all", kinds[s])]) for c in list(dict.fromkeys(kinds)) + ["all"]]
    if per_outfit:
        groups += [(kinds[s], s, [s]) for s in range(S)]
    mean_mm = lambda d: 1000 * float(np.linalg.norm(d, axis=1).mean()) if len(d) else float("nan")  # noqa: E731
    rows = []
    for name in _ramp_names(targets):
        t = targets[name]
        D = t["disp"]                                              # (S, 2, N, 3)
        if fields is None:
            mu, _ = encode(model, D[:, 0], np.repeat(t["pose"][:1], S, 0), kinds)
            pose = np.repeat(t["pose"][None], S, 0).reshape(2 * S, 72)
            dec = dress(body, torch.zeros(10), pose, [k for k in kinds for _ in range(2)], z=mu.repeat_interleave(2, 0),
                        model=model).disp.double().numpy().reshape(S, 2, -1, 3)
        else:
            if name not in fields:
                raise ValueError(f"fields has no ramp {name!r}: it holds {sorted(fields)}")
            dec = np.asarray(fields[name], np.float64)
            if dec.shape != D.shape:
                raise ValueError(f"fields[{name!r}] must have the targets' shape {D.shape} (outfit, start/end, N, 3), "
                                 f"got {dec.shape}")
        d_data, d_model = D[:, 1] - D[:, 0], dec[:, 1] - dec[:, 0]
        both = t["covered"][:, 0] & t["covered"][:, 1]              # (S, N)
        bare = ~t["covered"][:, 0] & ~t["covered"][:, 1] & scored[None]
        # the drape's change without its fold texture (the graph spectrum's low band)
        low, high = basis.split(d_data * both[..., None])
        m_low, m_high = basis.split(d_model * both[..., None])
        for clothing, outfit, rows_s in groups:
            on_skin = {"bare_mm": mean_mm(d_model[rows_s][bare[rows_s]]), "bare_data_mm": mean_mm(d_data[rows_s][bare[rows_s]])}
            for region, m in regions.items():
                sel = both[rows_s] if m is None else both[rows_s] & (m[rows_s] if m.ndim == 2 else m[None])
                a, b, lo = d_model[rows_s][sel], d_data[rows_s][sel], low[rows_s][sel]
                if len(a) == 0:
                    continue
                data_mm, model_mm = mean_mm(b), mean_mm(a)
                if data_mm < MIN_DATA_MM:
                    continue
                denom = np.linalg.norm(a) * np.linalg.norm(b)
                rows.append({"ramp": name, "clothing": clothing, "outfit": outfit, "region": region,
                             "vertices": int(sel.sum()), "data_mm": data_mm, "model_mm": model_mm,
                             "ratio": float(model_mm / data_mm),
                             "correlation": float((a * b).sum() / denom) if denom > 0 else float("nan"),
                             "correlation_low": _cos(a, lo), "low_ceiling": _cos(lo, b),
                             "low_band_correlation": _cos(m_low[rows_s][sel], lo),
                             "high_band_correlation": _cos(m_high[rows_s][sel], high[rows_s][sel]), **on_skin})
    return rows


def _bilinear_features(rot, g) -> np.ndarray:
    """[R(θ) − I, (R(θ) − I) ⊗ g, g] per frame: a map linear in these is bilinear in pose and code."""
    f = _pose_features(rot)
    return np.concatenate([f, (f[:, :, None] * g[:, None, :]).reshape(len(f), -1), g], 1)


def linear_response(targets: dict, data, train_idx, by: str = "type", outfit_ids=None, alpha: float = 10.0,
                    model=None) -> dict:
    """A reference for :func:`pose_response` (its ``fields=``): what a linear map from the pose
    features R(θ) − I to the displacements makes of the ramps, fitted by ridge regression (penalty
    ``alpha``) on the training frames ``train_idx`` of ``data`` (a
    :class:`cape_lite.data.datasets.ClothingData`).

    * ``by='type'``: one map per clothing type, fitted on all its garments
      (:class:`cape_lite.nn.baselines.PoseLinearBaseline`'s pose part);
    * ``by='outfit'``: one map per garment, fitted on that garment's own frames (``outfit_ids``: each
      target outfit's ``outfit_id`` in ``data``, as :func:`cape_lite.data.synthcape.outfits` gives them);
    * ``by='code'``: one map bilinear in R(θ) − I and [c, μ], μ the code ``model`` encodes each
      frame to — the form of the blend shapes that read the code (``ModelConfig.pose_blend_code``),
      fitted in closed form; at a ramp, μ of its start frame, as :func:`pose_response` decodes.

    Returns {ramp: (S, 2, N, 3)}: the predictions at each ramp's start and end pose."""
    from ..body.poses import pose_condition
    from ..data.clothing import clothing_label, clothing_one_hot
    if by not in ("type", "outfit", "code"):
        raise ValueError(f"by must be 'type', 'outfit' or 'code', got {by!r}")
    if not (isinstance(alpha, (int, float)) and alpha > 0 and np.isfinite(alpha)):
        raise ValueError(f"alpha (the ridge penalty) must be a positive finite number, got {alpha!r}")
    kinds = targets["types"]
    idx = np.asarray(train_idx, dtype=np.int64)
    ramps = _ramp_names(targets)
    rot_of = lambda name: pose_condition(torch.as_tensor(targets[name]["pose"], dtype=torch.float64)).numpy()  # noqa: E731
    if by == "code":
        from sklearn.linear_model import Ridge
        if model is None:
            raise ValueError("by='code' needs the model whose codes the map reads (model=)")
        g = np.concatenate([np.asarray(data.clo_label, np.float64)[idx], posterior_codes(model, data, idx)], 1)
        y = np.asarray(data.disp[idx], np.float64).reshape(len(idx), -1)
        fit = Ridge(alpha=alpha).fit(_bilinear_features(data.rot[idx], g), y)
        out = {}
        for name in ramps:
            D = targets[name]["disp"]
            z0 = encode(model, D[:, 0], np.repeat(targets[name]["pose"][:1], len(kinds), 0), kinds)[0].double().numpy()
            g0 = np.concatenate([clothing_label(kinds).astype(np.float64), z0], 1)          # (S, 4 + nz)
            rot = rot_of(name)
            out[name] = np.stack([fit.predict(_bilinear_features(rot, np.repeat(g0[s:s + 1], 2, 0))).reshape(2, *D.shape[2:])
                                  for s in range(len(kinds))])
        return out
    if by == "type":
        groups = [idx[np.asarray(data.clo_label)[idx].argmax(1) == CLOTHING_TYPES.index(k)] for k in kinds]
    else:
        if getattr(data, "outfit_id", None) is None:
            raise ValueError("by='outfit' needs data with outfit_id (which garment each frame wears)")
        if outfit_ids is None or len(outfit_ids) != len(kinds):
            raise ValueError(f"by='outfit' needs outfit_ids, one per target outfit ({len(kinds)}), got {outfit_ids!r}")
        groups = [idx[np.asarray(data.outfit_id)[idx] == o] for o in outfit_ids]
    fits = {}
    for s, g in enumerate(groups):
        key = kinds[s] if by == "type" else int(outfit_ids[s])
        if len(g) < 2:
            raise ValueError(f"no training frames to fit outfit {s}'s linear response on ({by} {key!r}): got {len(g)}")
        if key not in fits:
            fits[key] = PoseLinearBaseline(nz=1, alpha=alpha).fit(data.disp[g], data.rot[g], data.clo_label[g])
    out = {}
    for name in ramps:
        rot = rot_of(name)                                                     # (2, 126)
        N = targets[name]["disp"].shape[2]
        out[name] = np.stack([fits[kinds[s] if by == "type" else int(outfit_ids[s])].pose_prediction(rot, clothing_one_hot(kinds[s], 2))
                              .reshape(2, N, 3) for s in range(len(kinds))])
    return out


def fig6_beside_drape(model, body, targets: dict, outfit: int = 0, ramp: str = "arms up", clim_mm: float = 20.0,
                      window_size=(1400, 520), path=None):
    """CAPE's Fig. 6 with its ground truth beside it: one outfit of ``targets`` (from
    :func:`ramp_targets`) at the ramp's end pose, as the drape made it and as the model decodes the
    code μ of its start frame; then |ΔD| (mm, end − start) of the drape and of the model on the
    canonical body, **on one fixed colour scale** 0 … ``clim_mm`` (an automatic scale would make any
    change look large). Returns (Picture, {'data_mm', 'model_mm': (N,) |ΔD| per vertex, 'covered':
    (N,) bool, 'data', 'model': (N, 3) ΔD in metres, 'hem': (N,) bool})."""
    from ..viz import render_meshes
    if ramp not in targets:
        raise ValueError(f"no ramp {ramp!r} in the targets: they hold {_ramp_names(targets)}")
    if not 0 <= outfit < len(targets["types"]):
        raise ValueError(f"outfit must index the targets' {len(targets['types'])} outfits, got {outfit}")
    if not (isinstance(clim_mm, (int, float)) and clim_mm > 0):
        raise ValueError(f"clim_mm must be a positive number of millimetres, got {clim_mm!r}")
    t, kind = targets[ramp], targets["types"][outfit]
    betas = torch.as_tensor(targets.get("betas", np.zeros((len(targets["types"]), 10)))[outfit], dtype=torch.float32)
    D = t["disp"][outfit]                                                     # (2, N, 3)
    mu, _ = encode(model, D[:1], t["pose"][:1], [kind])
    dec = dress(body, betas, t["pose"], [kind, kind], z=mu.repeat(2, 1), model=model)
    cov = t["covered"][outfit, 0] & t["covered"][outfit, 1]
    d_data = (D[1] - D[0]) * cov[:, None]
    d_model = (dec.disp[1] - dec.disp[0]).double().numpy() * cov[:, None]
    with torch.no_grad():
        end = torch.as_tensor(t["pose"][1:], dtype=torch.float32)
        drape_end = body(betas[None], end, displacements=torch.as_tensor(D[1:], dtype=torch.float32)).vertices[0]
        cano = body(betas[None], torch.zeros(1, 72)).vertices[0]
    mm = lambda d: 1000 * np.linalg.norm(d, axis=1)  # noqa: E731
    from ..viz import clothing_rgb
    pic = render_meshes([drape_end, dec.vertices[1], cano, cano], dec.faces,
                        titles=[f"{kind}, {ramp}: the drape", "the model (code of the start frame)",
                                "|ΔD| of the drape (mm)", "|ΔD| of the model (mm)"],
                        scalars=[None, None, mm(d_data), mm(d_model)],
                        rgb=[clothing_rgb(body.part_labels, torch.as_tensor(D[1])), clothing_rgb(body.part_labels, dec.disp[1]),
                             None, None],
                        clim=(0.0, float(clim_mm)), cmap="viridis", scalar_bar_title="|ΔD| (mm)",
                        window_size=window_size, path=path)
    return pic, {"data_mm": mm(d_data), "model_mm": mm(d_model), "covered": cov, "data": d_data, "model": d_model,
                 "hem": np.asarray(targets["hem"][outfit], bool)}
