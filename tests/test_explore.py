"""cape_lite.sample.explore.LatentExplorer in Python (no browser): the state object and its checks,
the frames handed to the views, the cache that keeps pose-only and shape-only changes cheap,
throttling of slider storms, widget wiring, error messages that keep the last good state, the
served app's stateless per-session answers, and the static PNG a saved notebook carries."""
import asyncio
import base64
import io

import numpy as np
import pytest
import torch

from cape_lite import load_body
from cape_lite.sample.explore import ExplorerError, LatentExplorer, explorer
from cape_lite.sample.explore_view import decode_array
from cape_lite.nn.model import CAPE, model_config
from cape_lite.sample.generate import posterior_axes


@pytest.fixture(scope="module")
def ex():
    torch.manual_seed(0)
    model = CAPE(model_config("ci")).eval()
    with torch.no_grad():
        model.out_bias.normal_(0, 0.01)
        for p in model.from_z.parameters():
            p.mul_(50)   # an untrained decoder barely reacts to z: make z visible
    mu = np.random.default_rng(0).normal(size=(50, model.config.nz)) * np.linspace(2, 0.1, model.config.nz)
    e = LatentExplorer(model, load_body("openbody-2k"), posterior=mu, n_axes=4, n_frames=6, window_size=(240, 200))
    yield e
    e.close()


def test_updates_hand_new_frames_to_the_views(ex):
    seen = []
    ex.listeners.append(lambda e: seen.append(e.last_frame))
    try:
        before = ex.last_frame
        t = ex.set(sliders=[2.0, 0, 0, 0])
    finally:
        ex.listeners.pop()
    assert len(seen) == 1 and seen[0] is ex.last_frame and seen[0] is not before
    assert np.abs(ex.last_frame.posed - before.posed).max() > 1e-4           # new points
    assert set(t) == {"decode_ms", "pose_ms", "push_ms", "render_ms", "total_ms"} and t["total_ms"] > 0
    assert ex.last_frame.disp_mm.max() > 0 and "decode" in ex.status()["details"]
    geo = ex.last_frame.payload()
    n = ex.body.num_vertices
    assert {k: decode_array(v).size for k, v in geo.items()} == {"p": 3 * n, "n": 3 * n, "c": 3 * n, "q": 3 * n,
                                                                  "m": 3 * n, "d": n}
    np.testing.assert_allclose(decode_array(geo["p"]).reshape(-1, 3), ex.last_frame.posed, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(ex.last_frame.posed_normals, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(ex.z, ex.posterior["mean"] + 2.0 * ex.posterior["std"][0] * ex.posterior["axes"][0], atol=1e-5)


def test_state_is_a_checked_value(ex):
    s = ex.state
    before = (s.clothing, s.frame, s.betas.copy())
    t = s.changed(clothing=1, frame=2, betas=[0.5])
    assert (t.clothing, t.frame, float(t.betas[0])) == ("shortshort", 2, 0.5)
    assert (s.clothing, s.frame) == before[:2] and np.array_equal(s.betas, before[2])   # s itself unchanged
    back = s.from_dict(t.to_dict())
    assert back.clothing == t.clothing and back.frame == t.frame
    np.testing.assert_allclose(back.betas[:3], t.betas[:3])
    with pytest.raises(ExplorerError, match="unknown clothing type"):
        s.from_dict(dict(t.to_dict(), clothing="skirt"))


def test_pose_and_shape_changes_reuse_decodes(ex):
    ex.set(z=np.zeros(ex.nz), clothing="shortlong", motion="arm_raise", frame=0)
    n = ex.n_decodes
    ex.set(frame=3)
    assert ex.n_decodes == n + 1                # a new pose: the decoder is pose-conditioned
    p3 = ex.last_frame.posed.copy()
    ex.set(frame=0)
    ex.set(frame=3)
    assert ex.n_decodes == n + 1                # back and forth through frames: cached
    np.testing.assert_allclose(ex.last_frame.posed, p3)
    ex.set(betas=[1.5, -1.0])
    assert ex.n_decodes == n + 1                # β: skinning only
    assert np.abs(ex.last_frame.posed - p3).max() > 1e-3
    ex.set(betas=[0.0, 0.0], pose="arms-up")
    assert ex.pose_name == "arms-up" and ex.n_decodes == n + 2


def test_bad_input_is_refused_and_keeps_the_state(ex):
    ex.set(z=np.zeros(ex.nz), clothing="longlong", frame=1)
    good = ex.last_frame
    cases = [(dict(z=np.zeros(ex.nz + 1)), r"z must have shape \(%d,\)" % ex.nz),
             (dict(z=np.full(ex.nz, np.nan)), "NaN"),
             (dict(clothing="skirt"), "unknown clothing type 'skirt'"),
             (dict(motion="moonwalk"), "unknown motion 'moonwalk'"),
             (dict(pose="yoga"), "unknown pose 'yoga'"),
             (dict(frame=99), r"frame must be an integer in \[0, 5\]"),
             (dict(sliders=[1.0]), "sliders must be 4 finite numbers"),
             (dict(betas=[np.inf]), "betas must be"),
             (dict(temperature=-1), "temperature must be")]
    for kw, msg in cases:
        with pytest.raises(ExplorerError, match=msg):
            ex.set(**kw)
        assert ex.clothing == "longlong" and ex.frame == 1
    assert ex.last_frame is good                                     # the views keep the last good frame


def test_model_for_another_body_is_refused(ex):
    with pytest.raises(ExplorerError, match=r"trained on a body of 1998 vertices .* has 6889"):
        LatentExplorer(ex.model, load_body("openbody-7k"))
    with pytest.raises(ExplorerError, match=r"posterior axes must be"):
        LatentExplorer(ex.model, ex.body, posterior={"mean": np.zeros(3), "axes": np.eye(3), "std": np.ones(3),
                                                      "explained": np.ones(3)})


def test_widgets_drive_the_explorer_and_show_errors(ex):
    c = ex.controls()
    n = ex.n_updates
    before = ex.last_frame
    c["z0"].value = -2.5                               # no running event loop: flushed at once
    assert ex.n_updates == n + 1 and np.abs(ex.last_frame.posed - before.posed).max() > 1e-4
    c["clothing"].value = "shortshort"
    assert ex.clothing == "shortshort" and ex.n_updates == n + 2
    c["pose"].value = "squat"
    assert ex.pose_name == "squat" and c["motion"].value == "(named pose)"
    c["frame"].value = 2
    assert ex.pose_name is None and ex.frame == 2
    c["random"].click()
    assert c["z0"].value == 0.0 and ex.n_updates > n + 3
    ex.state.pose_name = "not-a-pose"                  # a broken state: a message, not a dead widget
    ex.request()
    assert "not applied" in c["status"].value and "not-a-pose" in c["status"].value
    ex.state.pose_name = None
    c["reset"].click()
    np.testing.assert_allclose(ex.z, ex.posterior["mean"])
    assert "decode" in c["status"].value and "cape-details" in c["status"].value   # timings behind a toggle
    assert "PC1" in c["z0"].description and "% of variance" in c["z0"].description


def test_slider_storms_collapse_in_a_live_loop(ex):
    async def storm():
        n = ex.n_updates
        for i in range(30):                          # 30 slider events within a few ms
            ex.set(sliders=[0.1 * i, 0, 0, 0], now=False)
        await asyncio.sleep(3 * ex.min_interval + 0.5)
        return ex.n_updates - n
    n = asyncio.run(storm())
    assert 1 <= n <= 3 and ex.settled
    np.testing.assert_allclose(ex.sliders[0], 2.9, atol=1e-6)   # the last state won


def test_static_png_for_saved_notebooks(ex):
    from PIL import Image
    pic = ex.snapshot()
    assert pic.size == (240, 200)
    im = np.asarray(pic.pil)
    assert (im.min(axis=-1) < 200).mean() > 0.02               # the body is drawn on white
    bundle = ex._repr_mimebundle_()
    png = Image.open(io.BytesIO(base64.b64decode(bundle["image/png"])))
    assert png.size == (240, 200) and "text/plain" in bundle


def test_a_snapshot_shows_the_state_as_set_not_the_first_picture(ex):
    """A second snapshot after a change of pose (frame) and garment draws the new frame: the
    off-screen plotter is rendered before its pixels are read, not read back from the last picture."""
    ex.set(frame=0, clothing="shortlong")
    first = np.asarray(ex.snapshot().pil).astype(int)
    ex.set(frame=ex.n_frames - 1, clothing="longlong")
    moved = np.asarray(ex.snapshot().pil).astype(int)
    assert np.abs(moved - first).max(axis=-1).mean() > 0.01   # a share of the pixels changed
    ex.set(frame=0, clothing="shortlong")
    np.testing.assert_array_equal(np.asarray(ex.snapshot().pil), first)   # and back again


def test_one_explorer_reused_across_cell_reruns(ex):
    a = explorer(ex.model, ex.body, n_axes=2, n_frames=3, window_size=(120, 100), show_disp=False)
    b = explorer(ex.model, ex.body)
    assert a is b
    a.close()
    c = explorer(ex.model, ex.body, n_axes=2, n_frames=3, window_size=(120, 100), show_disp=False)
    assert c is not a
    c.close()


def test_posterior_axes_units(ex):
    ax = posterior_axes(np.random.default_rng(1).normal(size=(30, ex.nz)))
    assert ax["axes"].shape == (ex.nz, ex.nz) and (np.diff(ax["std"]) <= 1e-6).all()


def test_cli_explore_refuses_a_missing_or_foreign_checkpoint(tmp_path, capsys):
    from cape_lite.cli import main
    assert main(["explore", "--checkpoint", str(tmp_path / "nope.pt")]) == 2
    assert "no pretrained model at" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["explore", "--checkpoint", str(bad)]) == 2
    assert "not a readable cape_lite checkpoint" in capsys.readouterr().err


def test_temperature_rescales_the_random_draw(ex):
    ex.random()
    z1 = ex.z.copy()
    ex.set(temperature=0.0)                    # the same draw, no offset: the type's mean code
    z0 = ex.z.copy()
    ex.set(temperature=2.0)
    z2 = ex.z.copy()
    assert np.abs(z1 - z0).max() > 1e-3 and np.allclose(z2 - z0, 2 * (z1 - z0), atol=1e-4)
    ex.set(z=np.zeros(ex.nz))                  # a code set directly: T has nothing to rescale
    ex.set(temperature=1.0)
    np.testing.assert_allclose(ex.z, 0.0)


def test_app_answers_each_session_from_its_own_state(ex):
    from cape_lite.sample.explore_app import answer
    n = ex.n_updates
    a = answer(ex, dict(ex.state.to_dict(), clothing="longlong", frame=2))
    b = answer(ex, dict(ex.state.to_dict(), clothing="shortshort", frame=0))
    assert "longlong" in a["caption"] and "shortshort" in b["caption"] and a["state"] is None
    assert ex.n_updates == n and ex.state.clothing != "skirt"       # the explorer's own state is untouched
    r = answer(ex, ex.state.to_dict(), "random")
    assert r["state"]["draw"] is not None and r["state"]["sliders"] == [0.0] * ex.n_axes
    bad = answer(ex, dict(ex.state.to_dict(), clothing="skirt"))
    assert "geo" not in bad and "not applied" in bad["status"] and "skirt" in bad["status"]
    bad = answer(ex, dict(ex.state.to_dict(), sliders=[float("nan")] * ex.n_axes))
    assert "not applied" in bad["status"]


def test_state_set_from_python_shows_in_the_widgets(ex):
    c = ex.controls()
    n = ex.n_updates
    ex.set(sliders=[1.5, 0, 0, -1.0], clothing=2, betas=[0.5], frame=4)
    assert c["z0"].value == 1.5 and c["z3"].value == -1.0 and c["clothing"].value == "longshort"
    assert c["beta0"].value == 0.5 and c["frame"].value == 4
    assert ex.n_updates == n + 1             # syncing the widgets did not fire them


def test_random_draws_from_the_latent_mixture(ex):
    from cape_lite.nn.latent import GaussianMixtureArrays, LatentDensity
    nz = ex.nz
    far = GaussianMixtureArrays(np.ones(1), np.full((1, nz), 5.0), np.eye(nz)[None] * 1e-6)
    e = LatentExplorer(ex.model, ex.body, gmm=LatentDensity(far), n_axes=2, n_frames=3, window_size=(120, 100),
                       show_disp=False)
    e.random()
    np.testing.assert_allclose(e.z, 5.0, atol=0.05)            # from the mixture, not N(0, I)
    e.close()
    plain = LatentExplorer(ex.model, ex.body, gmm=False, n_axes=2, n_frames=3, window_size=(120, 100), show_disp=False,
                           temperature=0.0)
    plain.random()
    assert np.abs(plain.z).max() == 0                          # N(0, T² I) with T = 0
    plain.close()
    with pytest.raises(ExplorerError, match="mixture is 3-dimensional"):
        LatentExplorer(ex.model, ex.body, gmm=LatentDensity(GaussianMixtureArrays(np.ones(1), np.zeros((1, 3)),
                                                                                 np.eye(3)[None])))
