"""The Mesh-VAE-GAN (cape_lite.nn.model): shapes through every module, conditioning, input checks,
configs, the discriminator's locality and the paper configuration."""
import re

import numpy as np
import pytest
import torch

from cape_lite.nn import model
from cape_lite.mesh.graph import ChebConv, ResBlock
from cape_lite.mesh.mesh_sampling import mesh_sampling
from cape_lite.nn.model import CAPE, N_CLOTHING, POSE_DIM, ModelConfig, PatchDiscriminator, model_config
from cape_lite import config
from cape_lite.body.smpl import load_body_cached

B = 3


def _sampling(cfg):
    body = load_body_cached(cfg.body)
    return mesh_sampling(body.v_template, body.faces, cfg.sampling_factors)


@pytest.fixture(scope="module", params=["ci", "nz64", "release"])
def cfg(request):
    base = model_config("ci")
    if request.param == "release":  # the release's layout: plain encoder, narrow decoder input; and q(z | x, c)
        return model_config(base, encoder_residual=False, narrow_decoder=True, condition_encoder=True)
    return base if request.param == "ci" else model_config(base, nz=64)


@pytest.fixture(scope="module")
def nets(cfg):
    torch.manual_seed(0)
    s = _sampling(cfg)
    return cfg, s, CAPE(cfg, s).eval(), PatchDiscriminator(cfg, s).eval()


def _inputs(n, batch=B, seed=0):
    g = torch.Generator().manual_seed(seed)
    disp = 0.01 * torch.randn(batch, n, 3, generator=g)
    rot = torch.randn(batch, POSE_DIM, generator=g)
    clo = torch.eye(N_CLOTHING)[torch.arange(batch) % N_CLOTHING]
    return disp, rot, clo


def _shapes(module, run):
    """Output shapes of every direct child that is called, in call order (forward hooks)."""
    seen = []
    top = re.compile(r"^(\w+|(enc|dec|enc_pool|dec_unpool|convs|pools)\.\d+)$")
    hooks = [m.register_forward_hook(lambda m, i, o, name=name: seen.append((name, tuple(o.shape))))
             for name, m in module.named_modules() if top.match(name)]
    try:
        with torch.no_grad():
            run()
    finally:
        for h in hooks:
            h.remove()
    return seen


def test_encoder_shapes_every_layer(nets):
    cfg, s, net, _ = nets
    disp, rot, clo = _inputs(net.num_vertices)
    seen = dict(_shapes(net, lambda: net.encode(disp, rot, clo)))
    level = 0
    cond = cfg.nz_cond + cfg.nz_cond2
    first = net.enc[0].conv1 if cfg.encoder_residual else net.enc[0].conv
    assert first.in_channels == 3 + (cond if cfg.condition_encoder else 0)
    for i, f in enumerate(cfg.filters):
        assert seen[f"enc.{i}"] == (B, s.sizes[level], f)
        if i in cfg.pool_after:
            level += 1
            assert seen[f"enc_pool.{i}"] == (B, s.sizes[level], f)
    assert level == len(cfg.pool_after) and net.n_coarse == s.sizes[level]
    assert seen["reduce"] == (B, net.n_coarse, cfg.reduction)
    assert seen["to_mu"] == seen["to_logvar"] == (B, cfg.nz)
    mu, logvar = net.encode(disp, rot, clo)
    assert mu.shape == logvar.shape == (B, cfg.nz)


def test_decoder_shapes_every_layer(nets):
    cfg, s, net, _ = nets
    _, rot, clo = _inputs(net.num_vertices)
    z = torch.randn(B, cfg.nz)
    seen = _shapes(net, lambda: net.decode(z, rot, clo))
    d = dict(seen)
    cond = cfg.nz_cond + cfg.nz_cond2
    assert d["cond"] == (B, cond)
    if cfg.reduction and cfg.narrow_decoder:  # a narrow linear layer, then a 1 × 1 layer widens it (the release's decoder)
        assert d["from_z"] == (B, net.n_coarse * cfg.reduction)
        assert d["expand"] == (B, net.n_coarse, cfg.filters[-1])
        assert net.from_z[0].in_features == cfg.nz + cond
    else:
        assert d["from_z"] == (B, net.n_coarse * cfg.filters[-1])
        assert net.from_z.in_features == cfg.nz + cond
    level = len(cfg.pool_after)
    for k, i in enumerate(reversed(range(len(cfg.filters)))):
        if i in cfg.pool_after:
            level -= 1
            assert d[f"dec_unpool.{i}"][1] == s.sizes[level]
        assert d[f"dec.{k}"] == (B, s.sizes[level], cfg.filters[i])
        # the condition features join every block's input
        block = net.dec[k]
        cin = block.lin1.in_channels if cfg.residual else block.conv.in_channels
        assert cin == (cfg.filters[-1] if k == 0 else cfg.filters[i + 1]) + cond
    assert level == 0
    assert d["out"] == (B, net.num_vertices, 3)
    assert net.out_bias.shape == (net.num_vertices, 3)


def test_forward_sample_and_discriminator_shapes(nets):
    cfg, s, net, disc = nets
    disp, rot, clo = _inputs(net.num_vertices)
    rec, mu, logvar = net(disp, rot, clo)
    assert rec.shape == disp.shape and mu.shape == logvar.shape == (B, cfg.nz)
    g = torch.Generator().manual_seed(1)
    smp = net.sample(rot, clo, generator=g)
    assert smp.shape == (B, net.num_vertices, 3)
    assert torch.equal(smp, net.sample(rot, clo, generator=torch.Generator().manual_seed(1)))  # seeded
    logits = disc(disp, rot, clo)
    assert logits.shape == (B, s.sizes[len(cfg.disc_filters)]) == (B, disc.n_patches)
    assert torch.isfinite(logits).all() and torch.isfinite(rec).all()


def test_decoder_depends_on_the_conditions(nets):
    cfg, _, net, disc = nets
    disp, rot, clo = _inputs(net.num_vertices)
    z = torch.randn(B, cfg.nz, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        base = net.decode(z, rot, clo)
        other_rot = net.decode(z, rot + 0.5, clo)
        other_clo = net.decode(z, rot, clo.roll(1, dims=1))
        d0, d1 = disc(disp, rot, clo), disc(disp, rot, clo.roll(1, dims=1))
    assert (other_rot - base).abs().max() > 1e-6
    assert (other_clo - base).abs().max() > 1e-6
    assert (d1 - d0).abs().max() > 1e-6


def test_conditioned_encoder_sees_the_conditions():
    cfg = model_config("ci", condition_encoder=True)
    torch.manual_seed(0)
    net = CAPE(cfg, _sampling(cfg)).eval()
    disp, rot, clo = _inputs(net.num_vertices)
    with torch.no_grad():
        mu, _ = net.encode(disp, rot, clo)
        mu_other, _ = net.encode(disp, rot, clo.roll(1, dims=1))
    assert (mu - mu_other).abs().max() > 1e-6        # q(z | x, c): the clothing type changes μ
    with pytest.raises(ValueError, match="condition_encoder"):
        net.encode(disp)
    with pytest.raises(ValueError, match="clo"):
        net.encode(disp, rot, clo[:, :3])
    with pytest.raises(ValueError, match="conditional"):
        CAPE(model_config("ci", condition_encoder=True, conditional=False))
    # the default encoder (as the paper) ignores them
    plain = CAPE(model_config("ci"), _sampling(cfg)).eval()
    with torch.no_grad():
        assert torch.equal(plain.encode(disp)[0], plain.encode(disp, rot, clo.roll(1, dims=1))[0])


def test_unconditional_model_ignores_conditions():
    cfg = model_config("ci", conditional=False, residual=False, variational=False)
    torch.manual_seed(0)
    net = CAPE(cfg, _sampling(cfg)).eval()
    assert net.cond is None and net.from_z.in_features == cfg.nz
    disp, rot, clo = _inputs(net.num_vertices)
    z = torch.randn(B, cfg.nz)
    with torch.no_grad():
        a = net.decode(z)
        b = net.decode(z, rot, clo)
        rec, mu, logvar = net(disp)
    assert torch.equal(a, b)
    assert logvar is None and rec.shape == disp.shape
    assert net.sample(n=2).shape == (2, net.num_vertices, 3)
    with pytest.raises(ValueError, match="number of samples n"):
        net.sample()
    assert all(isinstance(blk, model._Plain) for blk in net.dec)
    disc = PatchDiscriminator(cfg, _sampling(cfg))
    assert disc.cond is None and disc.convs[0].in_channels == 3
    assert disc(disp).shape == (B, disc.n_patches)


def test_eval_mode_gives_z_equal_mu(nets):
    cfg, _, net, _ = nets
    disp, rot, clo = _inputs(net.num_vertices)
    with torch.no_grad():
        mu, _ = net.encode(disp, rot, clo)
        rec1, _, _ = net.eval()(disp, rot, clo)
        rec2, _, _ = net(disp, rot, clo)
        assert torch.equal(rec1, rec2)
        assert torch.allclose(rec1, net.decode(mu, rot, clo), atol=1e-6)
        torch.manual_seed(3)
        r_train, _, _ = net.train()(disp, rot, clo)
        torch.manual_seed(4)
        r_train2, _, _ = net(disp, rot, clo)
    net.eval()
    assert (r_train - r_train2).abs().max() > 1e-7  # training mode draws z = μ + σ ε
    assert (r_train - rec1).abs().max() > 1e-7


def test_bad_input_is_refused_with_the_expected_shape(nets):
    cfg, _, net, disc = nets
    n = net.num_vertices
    disp, rot, clo = _inputs(n)
    with pytest.raises(ValueError, match=rf"\(B, {n}, 3\)"):
        net(disp[:, :-1], rot, clo)
    with pytest.raises(ValueError, match=rf"\(B, {n}, 3\)"):
        disc(disp[:, :, :2], rot, clo)
    with pytest.raises(ValueError, match=r"rot must have shape \(B, 126\)"):
        net(disp, rot[:, :72], clo)
    with pytest.raises(ValueError, match=r"rot must have shape \(B, 126\)"):
        net.decode(torch.zeros(B, cfg.nz), rot.reshape(B, 14, 9), clo)
    with pytest.raises(ValueError, match=r"clo must have shape \(B, 4\)"):
        net(disp, rot, clo[:, :3])
    with pytest.raises(ValueError, match=r"clo must have shape \(B, 4\)"):
        disc(disp, rot, clo[:, 0])
    with pytest.raises(TypeError, match="floating point"):
        net(disp.to(torch.int64), rot, clo)
    with pytest.raises(TypeError, match="clo must be floating point"):
        net(disp, rot, clo.long())
    with pytest.raises(TypeError, match="rot must be a"):
        net(disp, rot.numpy(), clo)
    with pytest.raises(ValueError, match=r"needs the pose condition rot \(B, 126\)"):
        net(disp)
    with pytest.raises(ValueError, match=r"needs the pose condition rot \(B, 126\)"):
        net.decode(torch.zeros(B, cfg.nz), rot)
    with pytest.raises(ValueError, match=r"needs the pose condition"):
        disc(disp)
    with pytest.raises(ValueError, match=rf"z must be a \(B, {cfg.nz}\)"):
        net.decode(torch.zeros(B, cfg.nz + 1), rot, clo)
    with pytest.raises(ValueError, match="batch sizes differ"):
        net(disp, rot[:2], clo[:2])
    with pytest.raises(ValueError, match="batch sizes differ"):
        net.decode(torch.zeros(B + 1, cfg.nz), rot, clo)


def test_config_round_trip_and_unknown_fields():
    for c in [p.model for p in config.PROFILES.values()] + [model_config("ci", nz=64, reduction=None)]:
        d = c.to_dict()
        assert all(not isinstance(v, tuple) for v in d.values())  # JSON-friendly
        assert ModelConfig.from_dict(d) == c
    with pytest.raises(ValueError, match="unknown model-config fields.*'nz_bogus'"):
        ModelConfig.from_dict({**model_config("ci").to_dict(), "nz_bogus": 3})
    assert model_config("course", nz=64).nz == 64 and model_config("course", nz=64).filters == config.PROFILES["course"].model.filters


def test_discriminator_receptive_field_is_local():
    cfg = model_config("ci")
    s = _sampling(cfg)
    torch.manual_seed(0)
    disc = PatchDiscriminator(cfg, s).double()
    disp, rot, clo = _inputs(disc.num_vertices, batch=1)
    disp = disp.double().requires_grad_(True)
    logits = disc(disp, rot.double(), clo.double())
    p = 0
    logits[0, p].backward()
    g = disp.grad[0].abs().sum(1)
    v = s.vertices[0]
    centre = s.vertices[len(cfg.disc_filters)][p]
    dist = np.linalg.norm(v - centre, axis=1)
    field = g.numpy() > 0
    assert field.sum() > 0 and field.sum() < 0.2 * len(v)   # a patch, not the body
    assert dist[field].max() < 0.5 * dist.max()
    far = dist > 0.5                                         # half a metre away: untouched
    assert far.sum() > 0 and g[torch.as_tensor(far)].max() == 0


def test_paper_config_builds_on_7k():
    cfg = model_config("paper")
    assert cfg.body == "openbody-7k"
    net = CAPE(cfg)
    assert len(net.enc) == 8 and len(net.dec) == 8
    assert [b.conv.out_channels for b in net.enc] == [64, 64, 128, 128, 256, 256, 512, 512]
    assert all(isinstance(b, ResBlock) for b in net.dec)   # residual decoder, plain encoder (the release's default)
    assert not any(isinstance(b, ResBlock) for b in net.enc)
    assert sorted(int(k) for k in net.enc_pool) == [1, 3, 5]
    sizes = [net.num_vertices] + [p.n_out for _, p in sorted(net.enc_pool.items())]
    assert net.num_vertices == load_body_cached("openbody-7k").num_vertices
    assert all(abs(a / b - 2) < 0.05 for a, b in zip(sizes, sizes[1:]))   # three ×2 down-samplings
    assert all(isinstance(m, ChebConv) and m.K == 2 for m in [net.enc[0].conv, net.out])
    assert net.to_mu.in_features == net.n_coarse * cfg.reduction and net.to_mu.out_features == 18


def test_untrained_decoder_outputs_millimetres(nets):
    cfg, _, net, _ = nets
    _, rot, clo = _inputs(net.num_vertices)
    with torch.no_grad():
        out = net.decode(torch.randn(B, cfg.nz, generator=torch.Generator().manual_seed(0)), rot, clo)
    assert 1e-4 < out.abs().mean().item() < 0.05   # the data's scale (mm to cm), not ~1 m


def test_release_switches():
    """The release's encoder activation, condition before the output conv, Kd and the shared
    condition networks: each changes the network the way it says, and the defaults don't."""
    base = model_config("ci", encoder_residual=False)
    s = _sampling(base)
    torch.manual_seed(0)
    plain = CAPE(base, s)
    assert isinstance(plain.enc[0].act, torch.nn.ELU) and plain.out.in_channels == base.filters[0]
    rel = model_config(base, encoder_activation="leaky_relu", condition_output=True, disc_K=3,
                       disc_shared_condition=True)
    G = CAPE(rel, s)
    assert isinstance(G.enc[0].act, torch.nn.LeakyReLU)
    assert G.out.in_channels == base.filters[0] + base.nz_cond + base.nz_cond2
    disp, rot, clo = _inputs(G.num_vertices)
    G.eval()
    out = G.decode(torch.zeros(B, rel.nz), rot, clo)
    assert out.shape == (B, G.num_vertices, 3)
    with pytest.raises(ValueError, match="condition_nets=generator.cond"):
        PatchDiscriminator(rel, s)
    D = PatchDiscriminator(rel, s, condition_nets=G.cond)
    assert all(c.K == 3 for c in D.convs) and D.logit.K == rel.K == 2   # the logit layer at G's K, as the release
    # G's condition networks are used by D but are not D's parameters nor in its state dict
    g_ids = {id(p) for p in G.cond.parameters()}
    assert not g_ids & {id(p) for p in D.parameters()}
    assert not any(k.startswith("cond") for k in D.state_dict())
    logits = D(disp, rot, clo)
    logits.sum().backward()
    assert G.cond.pose[0].weight.grad is not None and G.cond.pose[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="unknown activation"):
        CAPE(model_config(base, encoder_activation="tanh"), s)


def test_paper_profile_uses_the_release_switches():
    c = model_config("paper")
    assert (c.encoder_activation, c.condition_output, c.disc_K, c.disc_shared_condition) == ("leaky_relu", True, 3, True)
    assert len(c.disc_filters) == 4   # four graph-conv + down-sampling blocks, as the paper's text
    # course: the release's discriminator (it learns; the first one did not), the generator's switches off
    co = model_config("course")
    assert (co.disc_K, co.disc_shared_condition, len(co.disc_filters)) == (3, True, 4)
    assert (co.encoder_activation, co.condition_output, co.normalization) == ("elu", False, "global")


def test_old_train_configs_read_as_the_squared_edge_form():
    from cape_lite.config import LossWeights, TrainConfig, train_config
    old = train_config("course").to_dict()
    del old["loss_weights"]["edge_form"]
    assert TrainConfig.from_dict(old).loss_weights.edge_form == "squared"
    assert LossWeights().edge_form == "paper"
    with pytest.raises(ValueError, match="edge_form"):
        LossWeights(edge_form="cubic")


def test_per_vertex_normalization():
    base = model_config("ci")
    s = _sampling(base)
    rng = np.random.default_rng(0)
    n = s.sizes[0]
    disp = rng.normal(0, 1, (40, n, 3)) * np.where(np.arange(n) < n // 2, 0.01, 0.0001)[None, :, None]
    g, v = CAPE(base, s), CAPE(model_config(base, normalization="per_vertex"), s)
    g.set_normalization(disp)
    v.set_normalization(disp)
    assert g.disp_scale.shape == () and v.disp_scale.shape == (n, 3)
    x = torch.as_tensor(disp, dtype=torch.float32)
    z = v.normalize(x)
    # per vertex: the loose half in units of its own std; the near-constant half floored
    assert abs(float(z[:, : n // 2].std()) - 1) < 0.1
    assert float(v.disp_scale[n // 2:].min()) >= 0.1 * g.scale_m - 1e-9
    assert v.scale_m < g.scale_m * 1.01
    with pytest.raises(ValueError, match="normalization"):
        CAPE(model_config(base, normalization="minmax"), s)


def test_pose_blend_shapes_are_linear_per_type_and_vanish_at_rest():
    """pose_blend = r: the decoder adds a rank-r linear map of R(θ) − I, one per clothing type;
    it starts at zero (the paper's decoder), gives zero at the rest pose once trained, is linear in
    the rotations, differs between types, and survives a checkpoint's config round trip."""
    cfg = model_config("ci", pose_blend=8)
    torch.manual_seed(0)
    G = CAPE(cfg, _sampling(cfg)).eval()
    paper = CAPE(model_config("ci"), _sampling(cfg)).eval()
    paper.load_state_dict({k: v for k, v in G.state_dict().items() if not k.startswith("blend_")})
    z, rot = torch.randn(B, cfg.nz), torch.randn(B, POSE_DIM)
    clo = torch.eye(N_CLOTHING)[[0, 1, 2]]
    with torch.no_grad():
        torch.testing.assert_close(G.decode(z, rot, clo), paper.decode(z, rot, clo))  # zero-initialised
        G.blend_out.weight.normal_()
        rest = torch.eye(3).reshape(9).repeat(POSE_DIM // 9).expand(B, -1)
        assert G.pose_blend(rest, clo).abs().max() == 0
        a, b = G.pose_blend(rot, clo), G.pose_blend(2 * rot - rest, clo)
        torch.testing.assert_close(b, 2 * a)                                  # linear in R − I
        same = torch.eye(N_CLOTHING)[[0, 0, 0]]
        assert not torch.allclose(G.pose_blend(rot, same)[1], a[1])           # each type its own map
        moved = G.decode(z, rot, clo) - paper.decode(z, rot, clo)
        torch.testing.assert_close(moved, a * G.disp_scale)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg and model_config("ci").pose_blend == 0
    with pytest.raises(ValueError, match="conditional"):
        CAPE(model_config("ci", pose_blend=4, conditional=False), _sampling(cfg))


def test_pose_blend_shapes_that_read_the_code_are_each_garments_own():
    """pose_blend_code: the blend shapes' coefficients are linear in R(θ) − I times [c, z], so two
    codes of one type get different correctives (the type-only map gives both the same), they
    still vanish at the rest pose, the decoder passes its z, and a missing z or a model without
    blend shapes is refused."""
    cfg = model_config("ci", pose_blend=8, pose_blend_code=True)
    torch.manual_seed(0)
    G = CAPE(cfg, _sampling(cfg)).eval()
    assert G.blend_in.in_features == POSE_DIM * (N_CLOTHING + cfg.nz)
    z, rot = torch.randn(B, cfg.nz), torch.randn(1, POSE_DIM).expand(B, -1)    # one pose for every row
    clo = torch.eye(N_CLOTHING)[[1, 1, 1]]
    rest = torch.eye(3).reshape(9).repeat(POSE_DIM // 9).expand(B, -1)
    with torch.no_grad():
        G.blend_out.weight.normal_()
        a = G.pose_blend(rot, clo, z)
        assert not torch.allclose(a[0], a[1])                                 # one type, one pose, two codes, two maps
        assert not torch.allclose(a, G.pose_blend(rot, clo, 0 * z))           # the code itself moves them
        type_only = CAPE(model_config("ci", pose_blend=8), _sampling(cfg)).eval()
        type_only.blend_out.weight.normal_()
        b = type_only.pose_blend(rot, clo)
        torch.testing.assert_close(b[0], b[1])                                # without the code: one map per type
        assert G.pose_blend(rest, clo, z).abs().max() == 0
        torch.testing.assert_close(G.pose_blend(rot, clo, 2 * z) - G.pose_blend(rot, clo, z),
                                   G.pose_blend(rot, 0 * clo, z))            # linear in the code
        full, w = G.decode(z, rot, clo), G.blend_out.weight.clone()
        G.blend_out.weight.zero_()
        without = G.decode(z, rot, clo)
        G.blend_out.weight.copy_(w)
        torch.testing.assert_close(full - without, a * G.disp_scale)         # the decoder adds them for its z
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg and model_config("ci").pose_blend_code is False
    with pytest.raises(ValueError, match="pass z"):
        G.pose_blend(rot, clo)
    with pytest.raises(ValueError, match="pose_blend > 0"):
        CAPE(model_config("ci", pose_blend_code=True), _sampling(cfg))


def test_joint_supports_reach_the_bones_a_joint_moves_and_no_arm_joint_reaches_a_leg():
    """joint_supports: (14, N) in [0, 1], the skinning weights of a joint's own bone, its parent's
    and children's; a shoulder and a collar have no weight on the thighs and shins, a knee none on
    the forearms; a body without skinning weights is refused."""
    from cape_lite.body.smpl import CLOTHING_JOINTS, PART_NAMES
    body = load_body_cached("openbody-2k")
    S = model.joint_supports(body)
    assert S.shape == (len(CLOTHING_JOINTS), body.num_vertices) and S.min() >= 0 and S.max() <= 1
    part = lambda *names: np.isin(body.part_labels, [PART_NAMES.index(n) for n in names])  # noqa: E731
    legs, forearms = part("thigh", "shin"), part("forearm")
    for j in (13, 14, 16, 17):                      # collars and shoulders: the arms-up ramp's joints
        row = S[CLOTHING_JOINTS.index(j)]
        assert row[legs].max() == 0 and row[part("upper_arm")].max() > 0.5
    for j in (4, 5):                                 # knees
        row = S[CLOTHING_JOINTS.index(j)]
        assert row[forearms].max() == 0 and row[part("shin")].max() > 0.5
    assert (S > 0).sum(1).min() > 0.05 * body.num_vertices  # no joint's support is empty
    with pytest.raises(ValueError, match="skinning weights"):
        model.joint_supports(object())


def test_local_pose_correctives_vanish_at_rest_and_never_move_what_the_joint_does_not_reach():
    """pose_local = r with decoder_pose=False: rotating the shoulders changes no thigh or shin vertex
    however the correctives are set (the decoder reads the label alone); the correctives vanish at
    the rest pose, are linear in R − I and read the code; the config is refused without a pose path
    or beside the global blend shapes."""
    from cape_lite.body.smpl import CLOTHING_JOINTS, PART_NAMES
    cfg = model_config("ci", pose_local=4, decoder_pose=False)
    torch.manual_seed(0)
    G = CAPE(cfg, _sampling(cfg)).eval()
    body = load_body_cached(cfg.body)
    legs = np.isin(body.part_labels, [PART_NAMES.index(n) for n in ("thigh", "shin")])
    z, clo = torch.randn(B, cfg.nz), torch.eye(N_CLOTHING)[[0, 1, 3]]
    rest = torch.eye(3).reshape(9).repeat(POSE_DIM // 9).expand(B, -1).clone()
    raised = rest.clone()
    for j in (16, 17, 13, 14):
        k = CLOTHING_JOINTS.index(j)
        raised[:, 9 * k:9 * k + 9] += 0.4 * torch.randn(B, 9)
    with torch.no_grad():
        G.local_pose.out.normal_()
        g = torch.cat([clo, z], -1)
        assert G.local_pose(rest, g).abs().max() == 0
        a = G.local_pose(raised, g)
        torch.testing.assert_close(G.local_pose(2 * raised - rest, g), 2 * a)       # linear in R − I
        assert not torch.allclose(a, G.local_pose(raised, torch.cat([clo, 0 * z], -1)))  # reads the code
        moved = G.decode(z, raised, clo) - G.decode(z, rest, clo)
        assert moved[:, ~legs].abs().max() > 1e-3 and moved[:, legs].abs().max() == 0
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="pose_local"):
        CAPE(model_config("ci", decoder_pose=False), _sampling(cfg))
    with pytest.raises(ValueError, match="pose_blend=0"):
        CAPE(model_config("ci", pose_local=4, pose_blend=4), _sampling(cfg))


def test_the_coverage_output_gates_the_displacements_in_metres():
    """coverage=True: decode multiplies the metre displacements by the coverage probability, so a
    vertex the logit calls bare gets exactly no cloth (the standardisation's mean included), and
    ``coverage`` returns that probability; a model without the output refuses to give logits."""
    cfg = model_config("ci", coverage=True)
    torch.manual_seed(0)
    G = CAPE(cfg, _sampling(cfg)).eval()
    with torch.no_grad():
        G.disp_mean.fill_(0.01)
        z, rot = torch.randn(B, cfg.nz), torch.randn(B, POSE_DIM)
        clo = torch.eye(N_CLOTHING)[[0, 1, 2]]
        y, logit = G.decode(z, rot, clo, coverage_logits=True)
        assert logit.shape == (B, G.num_vertices)
        torch.testing.assert_close(G.coverage(z, rot, clo), torch.sigmoid(logit))
        G.coverage_out.weight.zero_()
        G.coverage_bias.zero_()
        G.coverage_out.bias.fill_(-60.0)                      # bare everywhere
        assert G.decode(z, rot, clo).abs().max() < 1e-20
        G.coverage_out.bias.fill_(60.0)                       # covered everywhere: the ungated decoder
        ungated = CAPE(model_config("ci"), _sampling(cfg)).eval()
        ungated.load_state_dict({k: v for k, v in G.state_dict().items() if not k.startswith("coverage_")})
        torch.testing.assert_close(G.decode(z, rot, clo), ungated.decode(z, rot, clo))
    with pytest.raises(ValueError, match="coverage"):
        ungated.decode(z, rot, clo, coverage_logits=True)
