"""The rater web app (Flask, served by waitress): a page shows a pair, records the choice and
moves on; a rater who closes the tab continues where they stopped. Taught in
``notebooks/07_user_study.ipynb``; run with ``python -m cape_lite study serve --study DIR``.

Security: the token in the URL is the rater's only identity; every request names it and the
app accepts only trial ids from that rater's own plan; images are looked up through the
rater's assignment (the file name never comes from the request) and served from the study's
render folder only; bodies over 16 KiB are refused; errors are JSON ``{"error": message}``
with a 4xx status. The admin views need the study's admin key (``admin_key.txt``).
"""
from __future__ import annotations

import hmac
import re
from pathlib import Path

from .plan import ID_RE, TOKEN_RE
from .store import AnswerError, Store

__all__ = ["create_app", "serve", "STUDY_DB", "RENDERS", "MAX_BODY"]

STUDY_DB = "study.sqlite"
RENDERS = "renders"
MAX_BODY = 16 * 1024
FILE_RE = re.compile(r"^[0-9a-f]{8,64}\.png$")

PAGE = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Which one is real?</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 body{font-family:system-ui,sans-serif;margin:0;background:#f4f4f4;color:#222;text-align:center}
 header{padding:10px}#progress{color:#666}
 .pair{display:flex;justify-content:center;gap:24px;flex-wrap:wrap}
 figure{margin:0;background:#fff;padding:8px;border-radius:6px}
 figure img{max-height:70vh;max-width:44vw;cursor:zoom-in;display:block}
 figure img.zoom{max-height:none;max-width:none;cursor:zoom-out}
 button{font-size:1.1em;margin-top:8px;padding:8px 22px;cursor:pointer}
 #feedback{height:1.6em;font-weight:bold}
 .ok{color:#1a7f37}.bad{color:#b42318}
</style></head><body>
<header><h2>Which of the two is the <em>real</em> one?</h2>
<div>Both images are shown together, take as long as you need; click an image to zoom. Keys: F = left, J = right.</div>
<div id="progress"></div><div id="feedback"></div></header>
<main id="main"><div class="pair">
 <figure><img id="img-left" alt="left image"><button id="btn-left" data-side="left">Left is real</button></figure>
 <figure><img id="img-right" alt="right image"><button id="btn-right" data-side="right">Right is real</button></figure>
</div></main>
<div id="done" hidden><h2>Thank you, that was all.</h2><p>You may close this tab.</p></div>
<script>
const TOKEN = __TOKEN__;
let cur = null, t0 = null, shownAt = null, events = [], blurs = 0, busy = false, loaded = 0;
const now = () => performance.now();
window.addEventListener('blur', () => { blurs++; events.push({type: 'blur', t: Math.round(now() - (t0 || now()))}); });
window.addEventListener('focus', () => events.push({type: 'focus', t: Math.round(now() - (t0 || now()))}));
let hiddenMs = 0, hiddenSince = null;  // exposure = time the pair was on screen with the tab visible
document.addEventListener('visibilitychange', () => {
  events.push({type: document.hidden ? 'hidden' : 'visible', t: Math.round(now() - (t0 || now()))});
  if (document.hidden) hiddenSince = now(); else if (hiddenSince !== null) { hiddenMs += now() - hiddenSince; hiddenSince = null; }
});
for (const side of ['left', 'right']) {
  const img = document.getElementById('img-' + side);
  img.addEventListener('load', () => { if (++loaded === 2) { t0 = now(); shownAt = new Date().toISOString(); setButtons(true); } });
  img.addEventListener('click', () => { img.classList.toggle('zoom'); events.push({type: 'zoom', side: side, t: Math.round(now() - (t0 || now()))}); });
  document.getElementById('btn-' + side).addEventListener('click', () => answer(side));
}
document.addEventListener('keydown', e => { if (e.key === 'f') answer('left'); if (e.key === 'j') answer('right'); });
function setButtons(on) { for (const s of ['left', 'right']) document.getElementById('btn-' + s).disabled = !on; }
async function next() {
  setButtons(false);
  const r = await fetch('/api/' + TOKEN + '/next');
  const j = await r.json();
  if (!r.ok) { document.getElementById('feedback').textContent = j.error || 'error'; return; }
  document.getElementById('progress').textContent = j.done ? '' : `Pair ${j.n_done + 1} of ${j.n_total}` + (j.kind === 'practice' ? ' (practice)' : '');
  if (j.done) { document.getElementById('main').hidden = true; document.getElementById('done').hidden = false; return; }
  cur = j; loaded = 0; t0 = null; events = []; blurs = 0; hiddenMs = 0; hiddenSince = null;
  for (const s of ['left', 'right']) { const img = document.getElementById('img-' + s); img.classList.remove('zoom'); img.src = j.images[s]; }
}
async function answer(side) {
  if (busy || !cur || t0 === null) return;
  busy = true; setButtons(false);
  const body = {trial_id: cur.trial_id, choice: side, response_ms: Math.round(now() - t0), exposure_ms: Math.max(0, Math.round(now() - t0 - hiddenMs)),
                blur_count: blurs, events: events.slice(0, 200), shown_at: shownAt};
  try {
    for (let attempt = 0; attempt < 5; attempt++) {
      try {
        const r = await fetch('/api/' + TOKEN + '/answer', {method: 'POST', headers: {'Content-Type': 'application/json'}, body: JSON.stringify(body)});
        const j = await r.json();
        if (!r.ok) { document.getElementById('feedback').textContent = j.error || 'error'; return; }
        const fb = document.getElementById('feedback');
        if (j.feedback !== undefined) { fb.textContent = j.feedback ? 'Correct: that was the real one.' : 'No: the other one was real.'; fb.className = j.feedback ? 'ok' : 'bad';
          await new Promise(res => setTimeout(res, 900)); }
        fb.textContent = ''; fb.className = '';
        break;
      } catch (e) { await new Promise(res => setTimeout(res, 500 * (attempt + 1))); }  // the same answer again: stored once
    }
    await next();
  } finally { busy = false; }
}
next();
</script></body></html>
"""

INDEX = """<!doctype html><html lang="en"><head><meta charset="utf-8"><title>Study</title></head>
<body style="font-family:system-ui,sans-serif;text-align:center"><h2>Real or fake? A user study</h2>
<p>Open the link with your personal token that you were given (…/r/&lt;token&gt;).</p></body></html>"""


def create_app(study_dir, admin_key: str | None = None):
    """The Flask app for the study in ``study_dir`` (``study.sqlite`` + ``renders/``)."""
    from flask import Flask, jsonify, request, send_from_directory
    from werkzeug.exceptions import HTTPException

    study_dir = Path(study_dir)
    store = Store(study_dir / STUDY_DB)
    renders = (study_dir / RENDERS).resolve()
    key = admin_key or store.meta("admin_key")
    app = Flask("cape_lite.study")
    app.config["MAX_CONTENT_LENGTH"] = MAX_BODY
    app.config["store"] = store

    def err(msg, status):
        return jsonify(error=msg), status

    @app.errorhandler(HTTPException)
    def _http(e):
        messages = {404: "not found", 405: "method not allowed", 413: f"request body too large (at most {MAX_BODY} bytes)",
                    400: "bad request"}
        return err(messages.get(e.code, e.description or e.name), e.code)

    @app.errorhandler(AnswerError)
    def _answer(e):
        return err(str(e), e.status)

    def rater(token):
        if not TOKEN_RE.match(token) or not store.is_rater(token):
            raise AnswerError("unknown rater token: open the link you were given", 403)

    @app.after_request
    def _headers(resp):
        resp.headers["X-Content-Type-Options"] = "nosniff"
        resp.headers["Referrer-Policy"] = "no-referrer"
        resp.headers["Cache-Control"] = "no-store" if resp.mimetype != "image/png" else "private, max-age=3600"
        return resp

    @app.get("/")
    def index():
        return INDEX

    @app.get("/r/<token>")
    def page(token):
        rater(token)
        store.seen(token, request.headers.get("User-Agent"))
        import json
        return PAGE.replace("__TOKEN__", json.dumps(token))

    @app.get("/api/<token>/next")
    def nxt(token):
        rater(token)
        n = store.next_trial(token)
        if not n["done"]:
            n["images"] = {s: f"/img/{token}/{n['trial_id']}/{s}" for s in ("left", "right")}
        return jsonify(n)

    @app.post("/api/<token>/answer")
    def answer(token):
        rater(token)
        if not request.is_json:
            return err("send the answer as JSON (Content-Type: application/json)", 415)
        body = request.get_json(silent=True)
        if not isinstance(body, dict):
            return err("the body must be a JSON object {trial_id, choice, response_ms, …}", 400)
        unknown = set(body) - {"trial_id", "choice", "response_ms", "exposure_ms", "blur_count", "events", "shown_at"}
        if unknown:
            return err(f"unknown fields {sorted(unknown)}", 400)
        tid = body.get("trial_id")
        if not isinstance(tid, str) or not ID_RE.match(tid):
            return err("trial_id must be a trial id string from /next", 400)
        res = store.record(token, tid, body.get("choice"), body.get("response_ms"), body.get("exposure_ms"),
                           body.get("blur_count", 0), body.get("events", []), body.get("shown_at"))
        out = {"ok": True, "duplicate": res["duplicate"], "position": res["position"]}
        if store.assignment(token, tid)["kind"] == "practice":
            out["feedback"] = res["chose_real"]
        return jsonify(out), (200 if res["duplicate"] else 201)

    @app.get("/img/<token>/<trial_id>/<side>")
    def image(token, trial_id, side):
        rater(token)
        if side not in ("left", "right") or not ID_RE.match(trial_id):
            return err("an image is /img/<token>/<trial_id>/left or /right", 404)
        a = store.assignment(token, trial_id)
        if a is None:
            return err(f"trial {trial_id!r} is not in this rater's plan", 404)
        name = a["real_file"] if side == a["real_side"] else a["fake_file"]
        if not FILE_RE.match(name) or not (renders / name).resolve().is_relative_to(renders):
            return err("image not available", 404)
        return send_from_directory(renders, name, mimetype="image/png", max_age=3600)

    def admin():
        given = request.args.get("key", "") or request.headers.get("X-Admin-Key", "")
        if not key or not hmac.compare_digest(given.encode(), key.encode()):
            raise AnswerError("the admin views need ?key=<the study's admin key> (admin_key.txt)", 403)

    @app.get("/admin/progress")
    def progress():
        admin()
        rows = store.progress()
        return jsonify(raters=rows, answers=sum(r["n_done"] for r in rows), expected=sum(r["n_total"] for r in rows))

    @app.get("/admin/export.csv")
    def export():
        admin()
        return app.response_class(store.export_csv(), mimetype="text/csv",
                                  headers={"Content-Disposition": "attachment; filename=answers.csv"})

    return app


def serve(study_dir, host: str = "127.0.0.1", port: int = 8050, threads: int = 8):
    """Serve the study with waitress (a production WSGI server; blocks)."""
    from waitress import serve as wserve
    app = create_app(study_dir)
    print(f"serving study {Path(study_dir).resolve()} on http://{host}:{port}/ (rater links: /r/<token>)", flush=True)
    wserve(app, host=host, port=port, threads=threads, ident="cape_lite-study", connection_limit=200,
           max_request_body_size=MAX_BODY * 4)
