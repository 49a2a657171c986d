"""Chapter 07: the rater web app — the protocol over HTTP, bad input, kill -9 and a bounded load."""
from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import sqlite3
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import requests

from _browser import free_port
from _study_fixtures import small_study
from _study_server import kill9, server, start
from cape_lite.study import AnswerError, Store, create_app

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


def test_kill9_mid_burst_keeps_every_acknowledged_answer(tmp_path):
    # 8 raters answer as fast as they can; the server is killed (-9) once 100 answers have been
    # acknowledged, mid-burst: every acknowledged answer is on disk (at most one per rater more:
    # committed, its reply lost), the database is intact
    n_raters, per = 8, 40
    s = small_study(tmp_path / "st", n_pairs=per, raters_per_pair=n_raters, tokens=TOKS[:n_raters], practice=0, catch=0)
    p, url = start(tmp_path / "st", free_port())
    acked, lock, enough = [], threading.Lock(), threading.Event()

    def rater(tok):
        sess = requests.Session()
        try:
            for _ in range(per):
                n = sess.get(f"{url}/api/{tok}/next", timeout=10).json()
                r = sess.post(f"{url}/api/{tok}/answer", json={"trial_id": n["trial_id"], "choice": "left"}, timeout=10)
                if r.status_code == 201:
                    with lock:
                        acked.append((tok, n["trial_id"]))
                        if len(acked) >= 100:
                            enough.set()
        except (requests.RequestException, ValueError):
            return   # the server is gone
    th = [threading.Thread(target=rater, args=(t,)) for t in s.tokens()]
    try:
        [t.start() for t in th]
        assert enough.wait(60), "the burst did not reach 100 answers"
    finally:
        kill9(p)
        [t.join(30) for t in th]
    c = sqlite3.connect(tmp_path / "st" / "study.sqlite")
    assert c.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    c.close()
    st = Store(tmp_path / "st" / "study.sqlite")
    stored = {(tok, s.public_ids(tok)["of"][a["trial_id"]][0]) for tok in s.tokens() for a in st.answers(tok)}
    print(f"\nkill -9 mid-burst: {len(acked)} acknowledged, {len(stored)} stored, "
          f"{len(set(acked) - stored)} acknowledged but lost")
    assert set(acked) <= stored and len(stored) - len(acked) <= n_raters and len(acked) < n_raters * per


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


# ---------------------------------------------------------------------------- what a scripted rater sees
def _at_chance(hits, n, z=4.0):
    """|hits − n/2| within z binomial standard deviations of a fair coin (z = 4: a false alarm
    once in ~16 000 runs per rule)."""
    return abs(hits - n / 2) <= z * math.sqrt(n / 4)


@pytest.mark.slow   # serves and fetches 160 pairs over HTTP: ~6 s of one core, so not in the everyday loop
def test_a_rater_side_classifier_on_http_responses_is_at_chance(tmp_path):
    toks = [f"leak-rater-{i:04d}" for i in range(16)]
    s = small_study(tmp_path / "st", n_pairs=12, raters_per_pair=8, trials_per_rater=6, tokens=toks, practice=2, catch=2,
                    size=(24, 36), leaky=True)
    plan = s.plan()
    renders = tmp_path / "st" / "renders"
    # the renders on disk do leak (as real ones do): the test could fail if the app served them as they are
    raw_size = raw_time = n_raw = 0
    for tok, order in plan.raters.items():
        for tid, real_side in order:
            t = plan.trials[tid]
            if t.kind == "catch":
                continue
            real, fake = (renders / plan.items[t.real].file).stat(), (renders / plan.items[t.fake].file).stat()
            raw_size += real.st_size > fake.st_size
            raw_time += real.st_mtime < fake.st_mtime
            n_raw += 1
    assert raw_size == raw_time == n_raw
    seen, ids_by_trial, bodies = [], {}, []
    with server(tmp_path / "st", free_port()) as url:
        for tok in toks:
            sess = requests.Session()
            while True:
                r = sess.get(f"{url}/api/{tok}/next", timeout=30)
                n = r.json()
                bodies.append(r.text)
                if n["done"]:
                    break
                imgs = {side: sess.get(url + n["images"][side], timeout=30) for side in ("left", "right")}
                a = sess.post(f"{url}/api/{tok}/answer", json={"trial_id": n["trial_id"], "choice": "left", "response_ms": 700,
                                                              "shown_at": "2026-03-01T10:00:00.000Z"}, timeout=30)
                bodies.append(a.text)
                tid = s.public_ids(tok)["trial"][n["trial_id"]]
                real_side = dict(plan.raters[tok])[tid]
                seen.append(dict(tok=tok, tid=tid, kind=plan.trials[tid].kind, real=real_side, next=n, next_status=r.status_code,
                                 answer=a.json(), answer_status=a.status_code, imgs=imgs))
                ids_by_trial.setdefault(tid, []).append(n["trial_id"])
    assert len(seen) == sum(len(v) for v in plan.raters.values()) == 160
    # 1. sizes and headers: the same for both sides of every pair, and for every image of the study
    lengths = set()
    for p in seen:
        hdr = {side: {k: v for k, v in p["imgs"][side].headers.items() if k.lower() != "date"} for side in ("left", "right")}
        assert all(p["imgs"][side].status_code == 200 for side in ("left", "right"))
        assert hdr["left"] == hdr["right"], hdr
        assert len(p["imgs"]["left"].content) == len(p["imgs"]["right"].content)
        assert not {"last-modified", "etag", "content-disposition"} & {k.lower() for k in hdr["left"]}
        lengths.add(int(hdr["left"]["Content-Length"]))
    assert len(lengths) == 1  # catch, practice and test images alike
    # 2. ids: per rater (the same trial has a different id for each rater: nothing to compare
    #    across accounts), opaque, and a rule on them picks the real side no better than a coin
    assert all(len(set(v)) == len(v) for v in ids_by_trial.values())
    id_re = re.compile(r"[0-9a-f]{16}")
    for p in seen:
        assert id_re.fullmatch(p["next"]["trial_id"])
        assert all(id_re.fullmatch(p["next"]["images"][side].rsplit("/", 1)[1]) for side in ("left", "right"))
    rules = {
        "real has the smaller image id": lambda n: "left" if n["images"]["left"] < n["images"]["right"] else "right",
        "real is left when the trial id is even": lambda n: "left" if int(n["trial_id"], 16) % 2 == 0 else "right",
        "real is left when its id's first digit < 8": lambda n: "left" if n["images"]["left"].rsplit("/", 1)[1][0] < "8" else "right",
        "the larger image is real": lambda n: None,  # every pair ties (asserted above): no rule to score
    }
    for name, rule in rules.items():
        guesses = [(rule(p["next"]), p["real"]) for p in seen]
        hits = sum(g == r for g, r in guesses if g is not None)
        n = sum(g is not None for g, _ in guesses)
        print(f"\n{name}: {hits}/{n} pairs" if n else f"\n{name}: every one of {len(seen)} pairs ties")
        assert n == 0 or _at_chance(hits, n), (name, hits, n)
    # 3. JSON fields: a catch trial and a test trial look alike in /next and in the answer's reply
    def shape(d):
        return {k: (shape(v) if isinstance(v, dict) else type(v).__name__) for k, v in d.items()}
    by_kind = {}
    for p in seen:
        by_kind.setdefault(p["kind"], set()).add((json.dumps(shape(p["next"]), sort_keys=True), p["next_status"],
                                                  json.dumps(shape(p["answer"]), sort_keys=True), p["answer_status"],
                                                  p["next"]["practice"]))
    assert by_kind["catch"] == by_kind["test"] and len(by_kind["test"]) == 1
    assert next(iter(by_kind["test"]))[-1] is False and next(iter(by_kind["practice"]))[-1] is True
    text = "\n".join(bodies)
    assert "kind" not in text and "catch" not in text
    # the study's own names never leave the server: searched as whole tokens, since a fixture id
    # such as 'c001' is also a string of hex digits and may turn up inside a random opaque id
    token = lambda name: re.search(rf"(?<![0-9A-Za-z_-]){re.escape(name)}(?![0-9A-Za-z_-])", text)  # noqa: E731
    assert not any(token(tid) for tid in plan.trials)
    assert not any(token(i.file) or token(i.item_id) for i in plan.items.values())


# ---------------------------------------------------------------------------- malformed answers: 4xx, never 5xx
DEEP = 5000  # far past the JSON parser's recursion limit, well inside the 16 KiB body limit


def _hostile_bodies(tid):
    """(raw body bytes, what it tries) for a rater whose current trial id is ``tid``."""
    ok = {"trial_id": tid, "choice": "left"}
    J = lambda d: json.dumps(d).encode()  # ensure_ascii: a lone surrogate travels as \ud800
    table = [
        (b"[" * DEEP + b"]" * DEEP, "deep array"), (b'{"a":' * DEEP + b"1" + b"}" * DEEP, "deep object"),
        (J({**ok, "events": None}).replace(b"null", b"[" * DEEP + b"]" * DEEP), "deep events (the issue's RecursionError)"),
        (J({**ok, "choice": None}).replace(b"null", b"[" * DEEP + b"]" * DEEP), "deep choice"),
        (J({**ok, "events": [{"type": "blur", "t": 1, "side": None}]}).replace(b"null", b"[" * 900 + b"]" * 900), "deep side"),
        (J({**ok, "shown_at": "\ud800"}), "lone surrogate in shown_at (the issue's UnicodeEncodeError)"),
        (J({**ok, "shown_at": "2026-01-01T00:00:00\udfffZ"}), "surrogate inside a timestamp"),
        (J({"trial_id": "\ud800", "choice": "left"}), "surrogate trial id"), (J({**ok, "choice": "\udc00"}), "surrogate choice"),
        (J({**ok, "\ud800": 1}), "surrogate key"), (J({**ok, "events": [{"type": "\ud800", "t": 1}]}), "surrogate event"),
        (J({**ok, "shown_at": '=HYPERLINK("http://evil.example","x")'}), "formula in shown_at"),
        (J({**ok, "shown_at": "2026-01-01T00:00:00Z\n"}), "trailing newline"),
        (J({**ok, "shown_at": "٢٠٢٦-01-01T00:00:00Z"}), "Arabic-Indic digits"),
        (J({**ok, "shown_at": "2026-13-01T00:00:00Z"}), "month 13"), (J({**ok, "shown_at": "x" * 10000}), "long shown_at"),
        (J({**ok, "shown_at": 1700000000}), "number shown_at"), (J({**ok, "shown_at": "2026-01-01T00:00:00"}), "no zone"),
        (J({**ok, "response_ms": "NaN"}).replace(b'"NaN"', b"NaN"), "NaN"),
        (J({**ok, "response_ms": "I"}).replace(b'"I"', b"-Infinity"), "-Infinity"),
        (J({**ok, "response_ms": "I"}).replace(b'"I"', b"1e400"), "1e400"),
        (J({**ok, "response_ms": "I"}).replace(b'"I"', b"9" * 5000), "an int of 5000 digits"),
        (J({**ok, "blur_count": True}), "bool count"), (J({**ok, "blur_count": 2 ** 80}), "huge count"),
        (J({**ok, "response_ms": -1}), "negative time"), (J({**ok, "exposure_ms": [1]}), "list time"),
        (J({**ok, "events": "blur"}), "string events"), (J({**ok, "events": {"type": "blur"}}), "object events"),
        (J({**ok, "events": [{"type": "blur", "t": 1, "x": 2}]}), "extra event key"),
        (J({**ok, "events": [{"type": "click", "t": 1}]}), "unknown event type"),
        (J({**ok, "events": [{"type": "blur", "t": 1}] * 201}), "201 events"), (J({**ok, "events": [[]]}), "list event"),
        (J({**ok, "events": [{"type": "zoom", "t": 1, "side": "up"}]}), "bad event side"),
        (J({**ok, "trial_id": ["x"]}), "list trial id"), (J({**ok, "trial_id": "x" * 65}), "long trial id"),
        (J({**ok, "trial_id": tid + "\n"}), "trial id with newline"), (J({**ok, "trial_id": "../../study.sqlite"}), "path"),
        (J({**ok, "choice": {"side": "left"}}), "object choice"), (J({**ok, "choice": "LEFT"}), "capital choice"),
        (J({**ok, "kind": "test"}), "unknown field"), (J({"choice": "left"}), "no trial id"), (J({"trial_id": tid}), "no choice"),
        (b"\xff\xfe{\x00}\x00", "UTF-16 garbage"), (b'{"trial_id": "\xff"}', "invalid UTF-8"), (b"", "empty body"),
        (b"null", "null"), (b'"left"', "string"), (b"123", "number"), (b"[]", "array"), (b"{", "truncated"),
        (b"\x00" * 100, "NUL bytes"), (J(ok) + b"garbage", "trailing garbage"),
    ]
    return table


def _random_value(rng, depth=0):
    r = rng.integers(0, 12)
    if depth > 6 or r < 3:
        return [None, True, False, 0, -1, 1e300, float(rng.normal()), int(rng.integers(-2 ** 62, 2 ** 62))][rng.integers(0, 8)]
    if r < 7:
        alphabet = ["a", "=", "+", "-", "@", "\t", "\r", "\n", "\ud800", "\udfff", "é", "٣", "\x00", "0", "T", ":", "Z", "\"", "\\"]
        return "".join(alphabet[i] for i in rng.integers(0, len(alphabet), size=rng.integers(0, 30)))
    if r < 9:
        return [_random_value(rng, depth + 1) for _ in range(rng.integers(0, 4))]
    return {str(_random_value(rng, 7)): _random_value(rng, depth + 1) for _ in range(rng.integers(0, 4))}


def _field_ok(k, v, tid):
    """Whether ``v`` is a valid value of answer field ``k`` (an oracle for the fuzzer's draws,
    written apart from the store's checks)."""
    num = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0 <= v < 1e9
    if k == "trial_id":
        return v == tid
    if k == "choice":
        return v in ("left", "right")
    if k in ("response_ms", "exposure_ms"):
        return v is None or num(v)
    if k == "blur_count":
        return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 1_000_000
    if k == "events":
        return v == [] or v == [{"type": "zoom", "t": 5, "side": "left"}]
    if k == "shown_at":
        return v is None or v in ("2026-03-01T10:00:00.000Z", "2026-03-01T10:00:00+01:00")
    return False


def _random_bodies(tid, n, seed=0):
    """Answers with each field drawn from valid values and hostile ones; some bytes mangled.
    Returns (body bytes, True | False | None: valid, invalid, or mangled and unknown)."""
    rng = np.random.default_rng(seed)
    valid = {"trial_id": [tid], "choice": ["left", "right"], "response_ms": [0, 812.5, None],
             "exposure_ms": [0, 700, None], "blur_count": [0, 3], "events": [[], [{"type": "zoom", "t": 5, "side": "left"}]],
             "shown_at": ["2026-03-01T10:00:00.000Z", "2026-03-01T10:00:00+01:00", None]}
    out = []
    for _ in range(n):
        body = {}
        for k, choices in valid.items():
            u = rng.random()
            if u < 0.15 and k not in ("trial_id", "choice"):
                continue  # optional field left out
            body[k] = choices[rng.integers(0, len(choices))] if u < 0.75 else _random_value(rng)
        if rng.random() < 0.05:
            body["x" + str(_random_value(rng, 7))] = 1  # an unknown field
        is_valid = all(_field_ok(k, v, tid) for k, v in body.items())
        raw = json.dumps(body).encode()
        if rng.random() < 0.1:
            i = int(rng.integers(0, len(raw)))
            raw, is_valid = raw[:i] + bytes([int(rng.integers(0, 256))]) + raw[i + 1:], None  # may or may not still parse
        out.append((raw, is_valid))
    return out


def test_malformed_answers_get_4xx_never_5xx(tmp_path):
    s = small_study(tmp_path / "st", n_pairs=4, raters_per_pair=1, tokens=["fuzz-rater-0001"], practice=1, catch=1)
    tok = s.tokens()[0]
    c = create_app(tmp_path / "st").test_client()
    tid = c.get(f"/api/{tok}/next").get_json()["trial_id"]
    hostile = list(_hostile_bodies(tid))
    for raw, what in hostile:
        r = c.post(f"/api/{tok}/answer", data=raw, content_type="application/json")
        assert 400 <= r.status_code < 500 and r.get_json()["error"], (what, r.status_code, r.data[:200])
    assert s.count() == 0
    created, statuses = 0, {}
    for raw, is_valid in _random_bodies(tid, 600):
        r = c.post(f"/api/{tok}/answer", data=raw, content_type="application/json")
        statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
        assert r.status_code < 500, (raw[:300], r.data[:300])
        if is_valid:  # a valid answer is stored once; then the same choice is a duplicate, the other one a conflict
            assert r.status_code in (200, 201, 409), (raw[:300], r.data[:300])
        elif is_valid is False:
            assert 400 <= r.status_code < 500, (raw[:300], r.data[:300])
        created += r.status_code == 201
        if r.status_code >= 400:
            assert "error" in r.get_json()
    print(f"\nhostile answer bodies: {len(hostile)}, all 4xx; random bodies: 600, statuses {dict(sorted(statuses.items()))}, "
          f"5xx {sum(v for k, v in statuses.items() if k >= 500)}, rows stored {s.count()}")
    assert created == s.count() == 1 and statuses.get(400, 0) > 100 and statuses.get(200, 0) > 10, statuses
    row = s.answers(tok)[0]
    assert row["shown_at"] is None or re.fullmatch(r"2026-03-01T10:00:00(\.000Z|\+01:00)", row["shown_at"])
    # the two bodies against the real server (waitress): 400 with a message, the server still up
    with server(tmp_path / "st", free_port()) as url:
        deep = json.dumps({"trial_id": tid, "choice": "left", "events": None}).replace("null", "[" * DEEP + "]" * DEEP)
        for body in (deep, json.dumps({"trial_id": tid, "choice": "right", "shown_at": "\ud800"})):
            r = requests.post(f"{url}/api/{tok}/answer", data=body, headers={"Content-Type": "application/json"}, timeout=30)
            assert r.status_code == 400 and r.json()["error"]
        assert requests.get(f"{url}/api/{tok}/next", timeout=30).status_code == 200


# ---------------------------------------------------------------------------- exports are spreadsheet-safe
FORMULA = '=HYPERLINK("http://evil.example/?d="&A1,"click")'


def _poison(folder):
    """Formula text in every text column a study could hold (as a database written before
    answers were validated, or a plan built from hostile names, would)."""
    c = sqlite3.connect(folder / "study.sqlite")
    c.execute("UPDATE answers SET shown_at = ?, events = ?, client = ?", (FORMULA, "+SUM(1)", "@cmd"))
    c.execute("UPDATE items SET source = '-2+3' WHERE source = 'cape'")
    c.execute("UPDATE trials SET clothing = '\tshortlong', study_case = '\r=1+1'")
    c.commit()
    c.close()


def _assert_safe(text, n_rows):
    rows = list(csv.reader(io.StringIO(text)))
    assert len(rows) == 1 + n_rows
    cells = [x for r in rows for x in r]
    assert not [x for x in cells if x[:1] in ("=", "+", "-", "@", "\t", "\r")], cells
    assert "'" + FORMULA in cells and "'+SUM(1)" in cells and "'@cmd" in cells and "'-2+3" in cells
    assert "'\tshortlong" in cells and "'\r=1+1" in cells


def test_exports_neutralise_formulas_on_both_paths(tmp_path):
    s = small_study(tmp_path / "st", n_pairs=3, raters_per_pair=1, tokens=["csv-rater-0001"])
    tok = s.tokens()[0]
    for tid, _ in s.plan().raters[tok][:3]:
        s.record(tok, tid, "left", 500, 500, 0, [], "2026-03-01T10:00:00.000Z")
    with pytest.raises(AnswerError, match="ISO 8601"):
        s.record(tok, s.plan().raters[tok][3][0], "left", shown_at=FORMULA)
    _poison(tmp_path / "st")
    c = create_app(tmp_path / "st").test_client()
    r = c.get("/admin/export.csv?key=admin-key-for-tests")
    assert r.status_code == 200 and r.mimetype == "text/csv"
    _assert_safe(r.data.decode(), 3)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = tmp_path / "answers.csv"
    p = subprocess.run([sys.executable, "-m", "cape_lite", "study", "export", "--study", str(tmp_path / "st"), "--out", str(out)],
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    _assert_safe(out.read_bytes().decode(), 3)  # not read_text(): its universal newlines would turn the CR into LF
    assert not list(tmp_path.glob(".answers.csv.*"))  # written through a temporary name


# ---------------------------------------------------------------------------- the admin's and the organiser's view
def test_admin_progress_is_a_table_with_json_behind_it(app_study):
    s, c, _ = app_study
    tok = s.tokens()[1]
    s.record(tok, s.next_trial(tok)["trial_id"], "left")
    r = c.get("/admin/progress?key=admin-key-for-tests")
    page = r.data.decode()
    assert r.status_code == 200 and r.mimetype == "text/html"
    assert page.count("<tr><td>") == len(s.tokens()) and "1 of 24 answers" in page.replace("\n", " ")
    assert 'href="?key=admin-key-for-tests&amp;format=json"' in page and tok not in page
    j = c.get("/admin/progress?key=admin-key-for-tests&format=json")
    assert j.mimetype == "application/json" and j.get_json()["answers"] == 1
    a = c.get("/admin/progress", headers={"X-Admin-Key": "admin-key-for-tests", "Accept": "application/json"})
    assert a.mimetype == "application/json" and a.get_json()["expected"] == 24
    assert c.get("/admin/progress?key=admin-key-for-tests", headers={"Accept": "*/*"}).mimetype == "text/html"
    bad = c.get("/admin/progress?key=admin-key-for-tests&format=xml")
    assert bad.status_code == 400 and "format must be" in bad.get_json()["error"]
    assert c.get("/admin/progress?format=json").status_code == 403


def test_rater_links_carry_the_host_and_study_actions_have_their_own_help(app_study, capsys):
    from cape_lite.study.app import base_url, rater_links
    from cape_lite.study.cli import main
    s, _, folder = app_study
    assert rater_links(s, "http://class-server:8050/") == [f"http://class-server:8050/r/{t}" for t in s.tokens()]
    assert base_url("127.0.0.1", 8050) == "http://127.0.0.1:8050" and base_url("0.0.0.0", 80).startswith("http://")
    with pytest.raises(ValueError, match="http://host:port"):
        rater_links(s, "/r/")
    assert main(["links", "--study", str(folder), "--base-url", "http://10.0.0.5:9000"]) == 0
    assert capsys.readouterr().out.split() == [f"http://10.0.0.5:9000/r/{t}" for t in s.tokens()]
    assert main(["links", "--study", str(folder), "--base-url", "nohost"]) == 2
    assert "must be like 'http://host:port'" in capsys.readouterr().err
    env = dict(os.environ, OMP_NUM_THREADS="1")
    h = subprocess.run([sys.executable, "-m", "cape_lite.study", "make", "--help"], env=env, capture_output=True, text=True,
                       timeout=120)
    assert h.returncode == 0 and h.stdout.startswith("usage: python -m cape_lite.study make")
    assert "--base-url" in h.stdout and "--profile" in h.stdout and "--bootstrap" not in h.stdout and "--port" not in h.stdout
    # the server prints the links too, with its address
    p, url = start(folder, free_port())
    try:
        lines = []
        while not any(x.startswith("progress:") for x in lines):
            line = p.stdout.readline()
            assert line or p.poll() is None, lines
            lines.append(line.strip())
        assert [x for x in lines if "/r/" in x] == [f"{url}/r/{t}" for t in s.tokens()]
    finally:
        kill9(p)


# ---------------------------------------------------------------------------- one client cannot stall it (issue 42, item 2)
def _flood(url, n):
    """``n`` connections from this process that each send a partial request header and hold it."""
    import resource
    import socket
    from urllib.parse import urlparse
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < n + 256:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, n + 1024), hard))
    u = urlparse(url)
    socks = []
    for i in range(n):
        s = socket.create_connection((u.hostname, u.port), timeout=5)
        s.sendall(f"GET /r/held-{i} HTTP/1.1\r\nHost: {u.hostname}\r\nX-Slow: ".encode())
        s.setblocking(False)
        socks.append(s)
    return socks


def _still_open(socks):
    n = 0
    for s in socks:
        try:
            n += s.recv(1) != b""    # data (should not come) or b"" (closed by the server)
        except BlockingIOError:
            n += 1
        except OSError:
            pass
    return n


def _rater_latencies(url, tok, n_rounds):
    """A rater's next-pair and answer requests, each on a fresh connection: (seconds, ok) each."""
    out = []
    for _ in range(n_rounds):
        t0 = time.perf_counter()
        try:
            nxt = requests.get(f"{url}/api/{tok}/next", timeout=10)
            out.append((time.perf_counter() - t0, nxt.status_code == 200))
            t0 = time.perf_counter()
            r = requests.post(f"{url}/api/{tok}/answer", json={"trial_id": nxt.json()["trial_id"], "choice": "left"}, timeout=10)
            out.append((time.perf_counter() - t0, r.status_code in (200, 201)))
        except requests.RequestException:
            out.append((time.perf_counter() - t0, False))
    return out


@pytest.mark.slow
def test_a_thousand_held_partial_headers_do_not_stall_a_rater(tmp_path):
    # issue 42: one client holds 1000 connections with a partial header; a rater's next-pair and
    # answer requests must complete in ≤ 2 s at the 95th percentile. The old settings (200
    # connections) stall the same rater: the flood has power.
    small_study(tmp_path / "st", n_pairs=12, raters_per_pair=1, tokens=["flood-rater-01"], practice=0, catch=1)
    with server(tmp_path / "st", free_port()) as url:
        socks = _flood(url, 1000)
        try:
            lat = _rater_latencies(url, "flood-rater-01", 11)
            held = _still_open(socks)
        finally:
            for s in socks:
                s.close()
    t = np.array([x for x, _ in lat])
    p95 = float(np.percentile(t, 95))
    print(f"\n1000 held partial headers: {len(t)} rater requests, ok {sum(ok for _, ok in lat)}, "
          f"p50 {np.median(t):.3f} s, p95 {p95:.3f} s, max {t.max():.3f} s; still held {held}")
    assert held >= 990, "the flood's connections were held during the measurement"
    assert all(ok for _, ok in lat) and p95 <= 2.0
    assert Store(tmp_path / "st" / "study.sqlite").count() == 11
    # power: at waitress's old limit the same flood stalls the rater
    with server(tmp_path / "st", free_port(), extra=["--connection-limit", "200"]) as url:
        socks = _flood(url, 400)
        try:
            with pytest.raises(requests.exceptions.ReadTimeout):
                requests.get(f"{url}/api/flood-rater-01/next", timeout=3)
        finally:
            for s in socks:
                s.close()


def test_serve_limits_and_bad_serve_arguments(tmp_path, capsys):
    from cape_lite.study.app import serve_limits
    from cape_lite.study.cli import main
    import resource
    lim = serve_limits()   # raises the soft file limit to the hard one
    assert lim["connection_limit"] == min(resource.getrlimit(resource.RLIMIT_NOFILE)[0] - 256, 8192)
    assert lim["asyncore_use_poll"] and lim["channel_timeout"] == 30 and serve_limits(300)["connection_limit"] == 300
    with pytest.raises(ValueError, match="connection_limit must be in"):
        serve_limits(10 ** 7)
    with pytest.raises(ValueError, match="channel_timeout"):
        serve_limits(channel_timeout=0)
    small_study(tmp_path / "st", n_pairs=2, raters_per_pair=1)
    assert main(["serve", "--study", str(tmp_path / "st"), "--threads", "0"]) == 2
    assert "--threads must be in" in capsys.readouterr().err
