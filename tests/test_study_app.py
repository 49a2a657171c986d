"""Chapter 07: the rater web app — the protocol over HTTP, bad input, kill -9 and a bounded load."""
from __future__ import annotations

import json
import sqlite3
import threading
import time

import pytest
import requests

from _browser import free_port
from _study_fixtures import small_study
from _study_server import kill9, server, start
from cape_lite.study import Store, create_app

TOKS = [f"web-rater-{i:04d}" for i in range(64)]


@pytest.fixture
def app_study(tmp_path):
    s = small_study(tmp_path / "st", n_pairs=6, raters_per_pair=3, tokens=TOKS[:3])
    app = create_app(tmp_path / "st")
    return s, app.test_client(), tmp_path / "st"


def test_a_rater_answers_moves_on_and_resumes(app_study):
    s, c, _ = app_study
    tok = s.tokens()[0]
    assert c.get(f"/r/{tok}").status_code == 200
    order = s.plan().raters[tok]
    ids = s.public_ids(tok)
    n = c.get(f"/api/{tok}/next").get_json()
    assert ids["trial"][n["trial_id"]] == order[0][0] and n["practice"] is True and n["n_total"] == len(order)
    assert "kind" not in n and order[0][0] not in json.dumps(n)  # the study's own names stay on the server
    left = c.get(n["images"]["left"])
    assert left.status_code == 200 and left.mimetype == "image/png" and left.data[:4] == b"\x89PNG"
    real_side = order[0][1]
    r = c.post(f"/api/{tok}/answer", json={"trial_id": n["trial_id"], "choice": real_side, "response_ms": 900,
                                           "exposure_ms": 900, "blur_count": 0, "events": [], "shown_at": "2026-01-01T00:00:00Z"})
    assert r.status_code == 201 and r.get_json()["feedback"] is True  # practice: feedback
    again = c.post(f"/api/{tok}/answer", json={"trial_id": n["trial_id"], "choice": real_side})
    assert again.status_code == 200 and again.get_json()["duplicate"] is True
    n2 = c.get(f"/api/{tok}/next").get_json()
    assert ids["trial"][n2["trial_id"]] == order[1][0] and n2["n_done"] == 1
    r = c.post(f"/api/{tok}/answer", json={"trial_id": n2["trial_id"], "choice": "left"})
    assert r.status_code == 201 and "feedback" not in r.get_json()  # test trials: no feedback
    assert s.count() == 2
    # a fresh client (a closed and reopened tab) continues at the first unanswered trial
    c2 = create_app(app_study[2]).test_client()
    assert c2.get(f"/api/{tok}/next").get_json()["trial_id"] == ids["of"][order[2][0]][0]


def test_bad_input_gets_4xx_and_writes_nothing(app_study):
    s, c, folder = app_study
    tok, other = s.tokens()[:2]
    mine = {t for t, _ in s.plan().raters[tok]}
    theirs = [t for t, _ in s.plan().raters[other] if t not in mine]
    first = s.public_ids(tok)["of"][s.next_trial(tok)["trial_id"]][0]
    (folder.parent / "secret.txt").write_text("secret")
    cases = [
        ("get", "/r/not-a-rater-token", None, 403, "unknown rater token"),
        ("get", "/api/not-a-rater-token/next", None, 403, "unknown rater token"),
        ("post", "/api/not-a-rater-token/answer", {"trial_id": first, "choice": "left"}, 403, "unknown rater token"),
        ("post", f"/api/{tok}/answer", {"trial_id": "t999", "choice": "left"}, 404, "not in this rater's plan"),
        ("post", f"/api/{tok}/answer", {"trial_id": first, "choice": "real"}, 400, "choice must be"),
        ("post", f"/api/{tok}/answer", {"trial_id": first, "choice": "left", "response_ms": "fast"}, 400, "response_ms"),
        ("post", f"/api/{tok}/answer", {"trial_id": first, "choice": "left", "blur_count": -1}, 400, "blur_count"),
        ("post", f"/api/{tok}/answer", {"trial_id": first, "choice": "left", "chose_real": 1}, 400, "unknown fields"),
        ("post", f"/api/{tok}/answer", {"trial_id": "../../x", "choice": "left"}, 400, "trial_id"),
        ("post", f"/api/{tok}/answer", ["not", "an", "object"], 400, "JSON object"),
        ("get", f"/img/{tok}/{first}/../../secret.txt", None, 404, None),
        ("get", f"/img/{tok}/..%2F..%2Fsecret.txt/left", None, 404, None),
        ("get", f"/img/{tok}/{first}/up", None, 404, None),
        ("get", f"/img/{tok}/{first}", None, 404, "not in this rater's plan"),  # a trial id is not an image id
        ("get", f"/img/{tok}/c000", None, 404, "not in this rater's plan"),  # nor is the study's own name
        ("get", "/admin/progress", None, 403, "admin key"),
        ("get", "/admin/export.csv?key=wrong", None, 403, "admin key"),
    ]
    if theirs:
        pub = s.public_ids(other)["of"][theirs[0]]  # another rater's own ids are nothing to this one
        cases += [("post", f"/api/{tok}/answer", {"trial_id": pub[0], "choice": "left"}, 404, "not in this rater's plan"),
                  ("post", f"/api/{tok}/answer", {"trial_id": theirs[0], "choice": "left"}, 404, "not in this rater's plan"),
                  ("get", f"/img/{tok}/{pub[1]}", None, 404, "not in this rater's plan")]
    for method, url, body, status, msg in cases:
        r = c.get(url) if method == "get" else c.post(url, json=body)
        assert r.status_code == status, (url, body, r.status_code, r.data[:200])
        assert b"secret" not in r.data
        if msg:
            assert msg in r.get_json()["error"], (url, r.get_json())
    r = c.post(f"/api/{tok}/answer", data="{not json", content_type="application/json")
    assert r.status_code == 400 and "JSON object" in r.get_json()["error"]
    r = c.post(f"/api/{tok}/answer", data="trial_id=x", content_type="application/x-www-form-urlencoded")
    assert r.status_code == 415 and "JSON" in r.get_json()["error"]
    big = json.dumps({"trial_id": first, "choice": "left", "events": ["x" * 100] * 400})
    r = c.post(f"/api/{tok}/answer", data=big, content_type="application/json")
    assert r.status_code == 413 and "too large" in r.get_json()["error"]
    r = c.post(f"/api/{tok}/answer", json={"trial_id": first, "choice": "left", "events": [{"t": 1}] * 201})
    assert r.status_code == 400 and "events" in r.get_json()["error"]
    assert s.count() == 0
    # another rater's answers are not readable through any rater route; admin sees counts, not tokens
    s.record(other, s.next_trial(other)["trial_id"], "left")
    p = c.get("/admin/progress?key=admin-key-for-tests&format=json").get_json()
    assert p["answers"] == 1 and other not in json.dumps(p)
    csv = c.get("/admin/export.csv", headers={"X-Admin-Key": "admin-key-for-tests"})
    assert csv.status_code == 200 and csv.data.decode().count("\n") == 2 and other not in csv.data.decode()


def test_kill9_mid_session_loses_nothing_and_resumes(tmp_path):
    s = small_study(tmp_path / "st", n_pairs=8, raters_per_pair=2, tokens=TOKS[:2])
    tok = s.tokens()[0]
    port = free_port()
    p, url = start(tmp_path / "st", port)
    committed = []
    try:
        for _ in range(5):
            n = requests.get(f"{url}/api/{tok}/next", timeout=10).json()
            r = requests.post(f"{url}/api/{tok}/answer", json={"trial_id": n["trial_id"], "choice": "left"}, timeout=10)
            assert r.status_code == 201
            committed.append(n["trial_id"])
    finally:
        kill9(p)  # no shutdown, no checkpoint: whatever got 201 must be on disk
    c = sqlite3.connect(tmp_path / "st" / "study.sqlite")
    assert c.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    c.close()
    pub = s.public_ids(tok)["of"]
    assert [pub[a["trial_id"]][0] for a in Store(tmp_path / "st" / "study.sqlite").answers(tok)] == committed
    with server(tmp_path / "st", free_port()) as url2:
        n = requests.get(f"{url2}/api/{tok}/next", timeout=10).json()
        order = s.plan().raters[tok]
        assert n["trial_id"] == s.public_ids(tok)["of"][order[5][0]][0] and n["n_done"] == 5
        r = requests.post(f"{url2}/api/{tok}/answer", json={"trial_id": committed[-1], "choice": "left"}, timeout=10)
        assert r.status_code == 200 and r.json()["duplicate"]  # the retried last request is not counted twice
    assert Store(tmp_path / "st" / "study.sqlite").count() == 5


def run_load(url, store, tokens, per_rater, timeout_s=120.0, retries=True):
    """Each token answers ``per_rater`` trials in its own thread (and resends each answer once,
    as a client that missed the reply would); returns the per-request latencies (s) and errors."""
    lat, errors, lock = [], [], threading.Lock()
    deadline = time.time() + timeout_s

    def rater(tok):
        sess = requests.Session()
        try:
            for _ in range(per_rater):
                if time.time() > deadline:
                    raise TimeoutError("load test over its time bound")
                t0 = time.perf_counter()
                n = sess.get(f"{url}/api/{tok}/next", timeout=30).json()
                t1 = time.perf_counter()
                body = {"trial_id": n["trial_id"], "choice": "left", "response_ms": 500}
                r = sess.post(f"{url}/api/{tok}/answer", json=body, timeout=30)
                t2 = time.perf_counter()
                assert r.status_code == 201, r.text
                if retries:
                    assert sess.post(f"{url}/api/{tok}/answer", json=body, timeout=30).status_code == 200
                with lock:
                    lat.extend([t1 - t0, t2 - t1])
        except Exception as e:
            with lock:
                errors.append(repr(e))
    th = [threading.Thread(target=rater, args=(t,)) for t in tokens]
    [t.start() for t in th]
    [t.join(timeout_s + 30) for t in th]
    return lat, errors


def test_load_concurrent_raters_lose_and_double_nothing(tmp_path):
    n_raters, per = 12, 10  # benchmarks/bench_study.py runs 50 × 40
    s = small_study(tmp_path / "st", n_pairs=per, raters_per_pair=n_raters, tokens=TOKS[:n_raters], practice=0, catch=0)
    with server(tmp_path / "st", free_port()) as url:
        lat, errors = run_load(url, s, s.tokens(), per, timeout_s=90)
    assert not errors, errors[:3]
    assert s.count() == n_raters * per
    for tok in s.tokens():
        got = [a["position"] for a in s.answers(tok)]
        assert got == list(range(per))  # each rater's answers exactly once, in order
    assert len(lat) == 2 * n_raters * per


def test_notebook_rater_writes_to_the_same_store(app_study):
    from cape_lite.study import NotebookRater
    s, c, folder = app_study
    tok = s.tokens()[1]
    r = NotebookRater(folder, tok)
    order = s.plan().raters[tok]
    assert r.current["trial_id"] == order[0][0] and len(r.left.value) > 0
    pic = r.picture()   # the static copy a saved notebook keeps: both renders side by side
    from PIL import Image
    import io
    w_left = Image.open(io.BytesIO(r.left.value)).width
    assert pic.size[0] == w_left + Image.open(io.BytesIO(r.right.value)).width and pic._repr_png_()[:4] == b"\x89PNG"
    res = r.choose(order[0][1])
    assert res["feedback"] is True and r.current["trial_id"] == order[1][0]
    r.choose("left")
    assert [a["client"] for a in s.answers(tok)] == ["notebook", "notebook"]
    # the web app continues where the notebook stopped
    assert c.get(f"/api/{tok}/next").get_json()["trial_id"] == s.public_ids(tok)["of"][order[2][0]][0]
    with pytest.raises(ValueError, match="unknown rater token"):
        NotebookRater(folder, "not-a-rater-token")
