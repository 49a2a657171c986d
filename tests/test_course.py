"""cape_lite.course: the notebooks' shared helpers, and the second path of notebook 05
(``TRAIN_FROM_SCRATCH = True``; the nbval run under ``ci`` executes the default, loading path)."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

from cape_lite.course import Checker, bootstrap_mean_ci, epoch_printer, fitted_range, show_widget, with_floor

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


# --- Checker ----------------------------------------------------------------------------------
def test_checker_verdict_and_error(capsys):
    check = Checker(default_tol=1e-6)
    check("same", np.ones(3), np.ones(3) + 1e-9)
    check("different", np.ones(3), np.zeros(3))
    check("shapes", np.ones(3), np.ones(4))
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("True") and out[1].endswith("False") and out[2].endswith("False")
    assert check.errors["same"] == pytest.approx(1e-9, abs=1e-12)
    assert check.errors["different"] == 1.0 and check.errors["shapes"] == float("inf")


def test_answer_none_correct_wrong(capsys):
    check = Checker()
    assert check.answer("ex", None, 3.0) is None
    assert "not answered yet" in capsys.readouterr().out
    assert check.answer("ex", 3.0 + 1e-9, 3.0) is True
    assert check.answer("ex", ("ci", "course"), ("ci", "course")) is True
    assert check.answer("ex", (1.0, 2.0), np.array([1.0, 2.0 + 1e-8])) is True
    with pytest.raises(AssertionError, match="ex"):
        check.answer("ex", 3.1, 3.0)
    with pytest.raises(AssertionError):
        check.answer("ex", ("ci",), ("ci", "course"))
    with pytest.raises(AssertionError):
        check.answer("ex", "paper", "course")


# --- bootstrap over sequences ---------------------------------------------------------------------
def test_bootstrap_ci_contains_mean_and_is_seeded():
    rng = np.random.default_rng(0)
    seq = np.repeat(np.arange(40), 10)
    values = rng.normal(0, 1, 40)[seq] + rng.normal(0, 0.1, len(seq)) + 5.0
    m, lo, hi = bootstrap_mean_ci(values, seq)
    assert lo < m < hi and m == pytest.approx(values.mean())
    assert (m, lo, hi) == bootstrap_mean_ci(values, seq)            # seeded
    # one sequence-level draw per sequence: the CI is about ±1.96/√40 wide, not ±1.96/√400
    assert 0.4 < hi - lo < 0.9
    _, lo_f, hi_f = bootstrap_mean_ci(values, np.arange(len(values)))   # pretending frames are independent
    assert hi_f - lo_f < 0.5 * (hi - lo)
    # a constant difference has a zero-width interval at that value
    assert bootstrap_mean_ci(np.full(20, 0.3), np.repeat(np.arange(4), 5)) == pytest.approx((0.3, 0.3, 0.3))


def test_bootstrap_ci_weights_frames():
    # two sequences with 1 and 3 frames: the mean is the frame mean (as Table 2 averages)
    m, lo, hi = bootstrap_mean_ci([0.0, 1.0, 1.0, 1.0], [7, 9, 9, 9], n_boot=500)
    assert m == pytest.approx(0.75) and lo == pytest.approx(0.0) and hi == pytest.approx(1.0)


@pytest.mark.parametrize("values, groups, kw, match", [
    ([1.0, 2.0], [0], {}, "one entry per frame"),
    ([], [], {}, "at least one"),
    ([1.0, np.nan], [0, 1], {}, "NaN"),
    ([1.0, 2.0], [0, 1], {"level": 1.5}, "level"),
])
def test_bootstrap_ci_bad_input(values, groups, kw, match):
    with pytest.raises(ValueError, match=match):
        bootstrap_mean_ci(values, groups, **kw)


# --- pictures ---------------------------------------------------------------------------------------
def test_with_floor_lifts_and_extends():
    faces = np.array([[0, 1, 2]])
    a = np.array([[0.0, -1.0, 0.0], [1.0, -0.5, 0.0], [0.0, 0.5, 1.0]])
    b = a + [0.0, 3.0, 0.0]
    meshes, f, rgb, scal = with_floor([a, b], faces, scalars=[np.arange(3.0), None])
    assert len(meshes) == 2 and all(m.shape == (7, 3) for m in meshes)
    for m in meshes:
        assert m[:3, 1].min() == pytest.approx(0.0)                  # each body stands at y = 0
        assert np.all(m[3:, 1] < 0) and np.all(m[3:, 1] > -0.01)     # the floor just below
        assert m[3:, 0].min() < m[:3, 0].min() and m[3:, 2].max() > m[:3, 2].max()   # wider than the body
    assert f.shape == (3, 3) and f.max() == 6
    assert rgb is None and np.isnan(scal[0][3:]).all() and scal[1] is None
    _, _, rgb2, _ = with_floor([a], faces)                          # no colours given: skin + grey floor
    assert rgb2[0].shape == (7, 3) and rgb2[0].dtype == np.uint8
    _, _, rgb3, _ = with_floor([a], faces, rgb=[np.zeros((3, 3), np.uint8)])
    assert (rgb3[0][3:] == 214).all()


def test_with_floor_bad_input():
    faces = np.array([[0, 1, 2]])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        with_floor([np.zeros((3, 2))], faces)
    with pytest.raises(ValueError, match="vertex count"):
        with_floor([np.zeros((3, 3)), np.zeros((4, 3))], faces)
    with pytest.raises(ValueError, match=r"\(F, 3\)"):
        with_floor([np.zeros((3, 3))], np.array([0, 1, 2]))


def test_fitted_range(capsys):
    x = np.arange(101.0)
    assert fitted_range(x, 0, 90, name="err", unit="mm") == pytest.approx([0.0, 90.0])
    out = capsys.readouterr().out
    assert "err" in out and "mm" in out and "100" in out              # prints the data's full range too
    assert fitted_range([x - 50, None], 0, 100, symmetric=True, show=False) == pytest.approx([-50.0, 50.0])
    assert fitted_range([np.array([1.0, np.nan])], show=False) == pytest.approx([1.0, 1.0 + 1e-12])
    assert fitted_range(x + 5, 0, 50, from_zero=True, show=False) == pytest.approx([0.0, 55.0])
    with pytest.raises(ValueError, match="finite"):
        fitted_range(np.array([np.nan]))


def test_show_widget_displays_both(capsys):
    class W:
        def __repr__(self):
            return "<the widget>"

    class Pic:
        def __repr__(self):
            return "<the picture>"

    show_widget(W(), Pic())
    out = capsys.readouterr().out
    assert out.index("<the widget>") < out.index("<the picture>")


def test_epoch_printer(capsys):
    class T:
        step = 12

    cb = epoch_printer(10)
    cb(T(), {"epoch": 3, "step": 12, "total": 0.5, "val_recon_mm": 1.234})
    cb(T(), {"epoch": 4, "step": 16})
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("epoch   3/10") and "held-out 1.23 mm" in lines[0] and "loss 0.5000" in lines[0]
    assert lines[1].startswith("epoch   4/10") and "held-out" not in lines[1]


# --- notebook 05: both paths ---------------------------------------------------------------------
NB05 = NOTEBOOKS / "05_training_and_evaluation.ipynb"
SWITCH = "TRAIN_FROM_SCRATCH = False"


def _cells(nb):
    return ["".join(c["source"]) for c in nb["cells"]]


def test_notebook05_default_loads_the_shipped_run():
    """The committed switch is False, so nbval (CI) and the saved outputs run the loading path."""
    src = _cells(json.loads(NB05.read_text()))
    assert sum(s.startswith(SWITCH) for s in src) == 1
    nb = json.loads(NB05.read_text())
    outs = "".join("".join(o.get("text", "")) for c in nb["cells"] for o in c.get("outputs", []))
    assert "loaded the shipped run" in outs          # the committed outputs come from that path


@pytest.mark.slow
def test_notebook05_train_from_scratch_path(tmp_path):
    """TRAIN_FROM_SCRATCH = True under ci, up to the first evaluation of the model it trained
    (the cells after it use the shipped model on both paths)."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(str(NB05), as_version=4)
    src = _cells(nb)
    i_switch = next(i for i, s in enumerate(src) if s.startswith(SWITCH))
    i_last = next(i for i, s in enumerate(src) if "per-vertex errors equal the library's" in s)
    nb.cells[i_switch].source = nb.cells[i_switch].source.replace(SWITCH, "TRAIN_FROM_SCRATCH = True")
    nb.cells = nb.cells[: i_last + 1]
    env = dict(os.environ, CAPE_LITE_PROFILE="ci", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", MPLBACKEND="Agg")
    old = dict(os.environ)
    os.environ.update(env)
    try:
        client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                         resources={"metadata": {"path": str(NOTEBOOKS)}})
        client.execute()
    finally:
        os.environ.clear()
        os.environ.update(old)
    text = "".join("".join(o.get("text", "")) for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "trained here:" in text and "loaded the shipped run" not in text
    assert "epoch   1/" in text                                   # the per-epoch lines of epoch_printer
    assert "per-vertex errors equal the library's: True" in text
    assert "this run, held-out sequences" in text


def test_scorecard_verdicts_come_from_the_interval():
    from cape_lite.course import Claim, Scorecard
    better = Claim("CAPE beats PCA", paper="5.54 vs 5.65 mm", value=-0.13, interval=(-0.17, -0.09), unit="mm")
    worse = Claim("the discriminator helps", paper="5.54 vs 5.65 mm", value=0.37, interval=(0.35, 0.39), unit="mm")
    unsure = Claim("edge loss helps", paper="5.54 vs 5.93 mm", value=-0.30, interval=(-0.5, 0.1), unit="mm")
    fools = Claim("samples fool raters", paper="35 %", value=0.05, interval=(0.03, 0.07), holds_if=">", threshold=0.2)
    untested = Claim("real scans", paper="Table 2", why="needs the CAPE scans")
    card = Scorecard("chapter 05", [better, worse, unsure, fools, untested])
    assert [c.verdict for c in card.claims] == ["reproduced", "reversed", "inconclusive", "reversed", "not testable here"]
    assert card.counts() == {"reproduced": 1, "reversed": 2, "inconclusive": 1, "not testable here": 1}
    md = card._repr_markdown_()
    assert md.count("\n|") == 7  # header, rule, five claims
    assert "**reversed**" in md and "[-0.17, -0.09]" in md
    assert "needs the CAPE scans" in str(card)
    # the point value alone never decides: a point on the paper's side with a straddling interval is inconclusive
    assert Claim("c", "p", value=-0.2, interval=(-0.4, 0.0)).verdict == "inconclusive"


def test_scorecard_rejects_claims_it_cannot_judge():
    from cape_lite.course import Claim, Scorecard
    with pytest.raises(ValueError, match="interval"):
        Claim("c", "p", value=1.0)
    with pytest.raises(ValueError, match="why"):
        Claim("c", "p")
    with pytest.raises(ValueError, match="holds_if"):
        Claim("c", "p", value=1.0, interval=(0, 2), holds_if="=")
    with pytest.raises(ValueError, match="finite"):
        Claim("c", "p", value=float("nan"), interval=(0, 1))
    with pytest.raises(ValueError, match="low ≤ high"):
        Claim("c", "p", value=1.0, interval=(2, 0))
    with pytest.raises(TypeError, match="Claim"):
        Scorecard("x", [])
