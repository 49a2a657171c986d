"""The committed notebooks: what nbval and readers need from them (no test here executes them;
``make test`` runs them under nbval, ``make notebooks`` under the course profile)."""
import json
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("[0-9A-Z][0-9]_*.ipynb"))


@pytest.fixture(params=NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def notebook(request):
    return request.param, json.loads(request.param.read_text())


def _code(nb):
    return [("".join(c["source"]), c) for c in nb["cells"] if c["cell_type"] == "code"]


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 6


def test_no_display_handles(notebook):
    # nbval cannot follow update_display_data messages: a cell that updates a display handle
    # times out under nbval ("Timeout … waiting for output"), so notebooks redraw in place
    # with clear_output(wait=True) or draw once at the end instead
    path, nb = notebook
    bad = [src.splitlines()[0] for src, _ in _code(nb) if "update_display" in src or "display_id" in src]
    assert not bad, f"{path.name}: cells use display handles: {bad}"


def test_committed_with_outputs_and_no_errors(notebook):
    path, nb = notebook
    cells = _code(nb)
    assert all(c.get("execution_count") for _, c in cells), f"{path.name}: not every code cell was executed"
    errors = [o.get("ename") for _, c in cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors, f"{path.name}: committed with errors {errors}"
    assert path.stat().st_size < 3.2e6, f"{path.name} is {path.stat().st_size / 1e6:.1f} MB (keep ≤ ~3 MB)"


def test_stock_kernel(notebook):
    # a kernelspec unknown to the machine fails nbval with NoSuchKernel
    path, nb = notebook
    assert nb["metadata"].get("kernelspec", {}).get("name") == "python3", path.name


# what a lesson must not carry: the project's history (issue numbers, commits, versions of the
# course's own generator or network) — a student needs what is true now; history is git's
_HISTORY = [
    (r"\bissue #?\d+", "an issue number"),
    (r"\bcommit `?[0-9a-f]{7,40}\b", "a commit"),
    (r"\bSynthCAPE v\d\b|\bv\d of the generator\b|\bthe v\d generator\b|\bv\d-era\b", "a version of the course's data generator"),
    (r"\bthe course's first (discriminator|network)\b", "an earlier state of the course"),
]


def test_no_project_history_in_the_lessons(notebook):
    import re
    path, nb = notebook
    found = []
    for i, c in enumerate(nb["cells"]):
        src = "".join(c["source"])
        for pat, what in _HISTORY:
            for m in re.finditer(pat, src, re.I):
                found.append(f"cell {i}: {what}: {src[max(0, m.start() - 30):m.end() + 30]!r}")
    assert not found, f"{path.name} tells the project's history:\n" + "\n".join(found)


def _stamp(nb):
    from cape_lite.course import STAMP_PREFIX
    first = _code(nb)[0][1]
    text = "".join("".join(o.get("text", "")) for o in first.get("outputs", []) if o.get("output_type") == "stream")
    return [line for line in text.splitlines() if line.startswith(STAMP_PREFIX)]


def test_every_notebook_prints_which_library_made_its_outputs(notebook):
    path, nb = notebook
    src = _code(nb)[0][0]
    assert "print(library_stamp())" in src, f"{path.name}: its first code cell must print course.library_stamp()"
    assert len(_stamp(nb)) == 1, f"{path.name}: its committed first cell shows {len(_stamp(nb))} library stamps, not 1"


def test_all_committed_outputs_come_from_one_library_and_the_course_profile():
    stamps = {p.name: _stamp(json.loads(p.read_text())) for p in NOTEBOOKS}
    lines = {s[0] if s else None for s in stamps.values()}
    assert len(lines) == 1, ("the notebooks were executed by different libraries (re-run `make notebooks`): "
                             + "; ".join(f"{k}: {v[0] if v else 'none'}" for k, v in stamps.items()))
    assert "profile 'course'" in next(iter(lines)), "the committed outputs must be a `course` run"


def test_no_views_of_dead_servers(notebook):
    # an iframe to a kernel's local trame server is dead once the kernel stops (make notebooks strips them)
    path, nb = notebook
    import re
    assert not re.search(r"<iframe src='http://(127\.0\.0\.1|localhost):\d+", json.dumps(nb)), \
        f"{path.name}: a saved output or widget state embeds a view of a local server (python scripts/strip_dead_views.py)"


def test_every_number_in_the_prose_is_printed_beside_it(notebook):
    # a sentence that quotes a measured number must stay true when its cells are re-run: the
    # number comes from an output of its section, or is declared as the paper's / a setting
    from _notebook_numbers import problems
    path, nb = notebook
    found = problems(nb)
    assert not found, f"{path.name}: prose numbers no output beside them prints:\n" + "\n".join(found)


def _nb(*cells):
    out = []
    for kind, src, printed in cells:
        c = {"cell_type": kind, "source": src, "metadata": {}}
        if kind == "code":
            c["outputs"] = [{"output_type": "stream", "name": "stdout", "text": printed}]
        out.append(c)
    return {"cells": out}


def test_the_number_check_sees_stale_rounded_declared_and_sectioned_numbers():
    from _notebook_numbers import problems
    ok = _nb(("markdown", "## Table 2", ""), ("code", "", "CAPE 2.4812 mm, fooling 0.157"),
             ("markdown", "CAPE: 2.48 mm, raters fooled 15.7 % of the time (95 % interval).", ""))
    assert problems(ok) == []
    stale = _nb(("markdown", "## Table 2", ""), ("code", "", "CAPE 2.4812 mm"), ("markdown", "CAPE: 2.44 mm.", ""))
    assert len(problems(stale)) == 1 and "2.44" in problems(stale)[0]
    # precision: 2.5 mm is what 2.4812 rounds to, 2.4 mm is not
    assert problems(_nb(("code", "", "2.4812"), ("markdown", "about 2.5 mm", ""))) == []
    assert len(problems(_nb(("code", "", "2.4812"), ("markdown", "about 2.4 mm", "")))) == 1
    # another section's output does not count
    other = _nb(("code", "", "CAPE 2.48 mm"), ("markdown", "## Next", ""), ("markdown", "CAPE: 2.48 mm.", ""))
    assert len(problems(other)) == 1
    # declared numbers pass only with a reason and only while the text still quotes them
    cited = "<!-- not measured here: 5.54 mm (the paper's Table 2) -->\nThe paper: 5.54 mm."
    assert problems(_nb(("markdown", cited, ""))) == []
    assert len(problems(_nb(("markdown", "<!-- not measured here: 5.54 mm -->\nThe paper: 5.54 mm.", "")))) == 1
    assert len(problems(_nb(("markdown", "<!-- not measured here: 5.54 mm (paper) -->\nThe paper: 5.65 mm.", "")))) == 2
    # code spans and LaTeX are not prose
    assert problems(_nb(("markdown", "`sigma = 5 mm` and $\\theta = 90°$", ""))) == []


def _run_notebooks_script():
    import importlib.util
    path = Path(__file__).resolve().parent.parent / "scripts" / "run_notebooks.py"
    spec = importlib.util.spec_from_file_location("run_notebooks", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_make_notebooks_runs_appendices_after_their_chapter_and_00_last(tmp_path, monkeypatch):
    rn = _run_notebooks_script()
    names = ["00_welcome.ipynb", "A5_x.ipynb", "05_t.ipynb", "02_c.ipynb", "A2_y.ipynb", "08_f.ipynb", "01_s.ipynb"]
    assert rn.order(names) == ["01_s.ipynb", "02_c.ipynb", "A2_y.ipynb", "05_t.ipynb", "A5_x.ipynb", "08_f.ipynb",
                               "00_welcome.ipynb"]
    # the timings file: one entry updated at a time, written atomically, reset for another profile
    monkeypatch.setattr(rn, "TIMINGS", tmp_path / "timings.json")
    rn.write_timings({"01_s.ipynb": 12.5}, "course")
    rn.write_timings({"02_c.ipynb": 40.0}, "course")
    t = json.loads((tmp_path / "timings.json").read_text())
    assert t["01_s.ipynb"] == 12.5 and t["02_c.ipynb"] == 40.0 and t["profile"] == "course" and t["cores"] >= 1
    rn.write_timings({"02_c.ipynb": 3.0}, "ci")
    assert json.loads((tmp_path / "timings.json").read_text()) == {"02_c.ipynb": 3.0, "profile": "ci", "cores": t["cores"]}
    assert not list(tmp_path.glob("*.tmp"))


def test_the_committed_time_table_is_a_course_run_of_every_notebook():
    t = json.loads((NOTEBOOKS[0].parent / "timings.json").read_text())
    assert t["profile"] == "course"
    missing = [p.name for p in NOTEBOOKS if not t.get(p.name, 0) > 0]
    assert not missing, f"notebooks/timings.json lacks {missing} (run `make notebooks`)"
