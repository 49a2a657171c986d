"""The rater web app (Flask, served by waitress): a page shows a pair, records the choice and
moves on; a rater who closes the tab continues where they stopped. Taught in
``notebooks/07_user_study.ipynb``; run with ``python -m cape_lite study serve --study DIR``.

Security: the token in the URL is the rater's only identity; every request names it and the
app accepts only trial ids from that rater's own plan; images are looked up through the
rater's assignment (the file name never comes from the request) and served from the study's
render folder only; bodies over 16 KiB are refused; errors are JSON ``{"error": message}``
with a 4xx status (a malformed answer of any shape, nesting or encoding included, is a 400, never
a 500). The admin views need the study's admin key (``admin_key.txt``).

No label reaches the browser. A scripted rater sees sizes, headers, ids and JSON fields, not
only pixels, so every one of them is made to say nothing:

- ids: a rater sees opaque per-rater ids (:meth:`Store.public_ids`, an HMAC of a server secret,
  the token and the trial) for trials and images, never the study's names (``c-catch-000``);
- images: each render is re-encoded as an *uncompressed* RGB PNG (zlib level 0), whose byte size
  depends on its width and height only. Padding a compressed PNG to one size would not do: its
  IDAT chunk lengths, readable by any script, still tell the smooth fake from the detailed real
  render, and a noisy catch fake from both. Both sides of a trial get one canvas size. No
  ``Last-Modified`` or ``ETag`` (a file's time says which render was made first), the same
  headers for every image. The cost: width × height × 3 bytes per image (ci 65 KB, course 405 KB);
- JSON: ``/next`` says whether a pair is practice (the rater is told, and gets feedback), never
  whether it is a test or a catch trial; the answer's reply has feedback for practice pairs only.

What stays visible is what the study asks the rater to judge: the pixels.
"""
from __future__ import annotations

import functools
import hmac
import html
import io
import json
import re
import socket
from pathlib import Path

from .plan import ID_RE, TOKEN_RE
from .store import AnswerError, Store

__all__ = ["create_app", "serve", "rater_links", "served_png", "STUDY_DB", "RENDERS", "MAX_BODY"]

STUDY_DB = "study.sqlite"
RENDERS = "renders"
MAX_BODY = 16 * 1024
FILE_RE = re.compile(r"^[0-9a-f]{8,64}\.png$")
ANSWER_FIELDS = ("trial_id", "choice", "response_ms", "exposure_ms", "blur_count", "events", "shown_at")


@functools.lru_cache(maxsize=512)
def _png_size(path: str) -> tuple:
    from PIL import Image
    with Image.open(path) as im:
        return im.size


@functools.lru_cache(maxsize=64)
def served_png(path: str, size: tuple | None = None) -> bytes:
    """The render at ``path`` as the browser gets it: RGB, centred on a white canvas of ``size``
    (width, height; default its own) and PNG-encoded without compression, so that its byte size
    is a function of ``size`` alone (see the module's docstring). Cached: renders never change."""
    from PIL import Image
    with Image.open(path) as im:
        rgb = im.convert("RGB")
    if size is not None and tuple(size) != rgb.size:
        if size[0] < rgb.size[0] or size[1] < rgb.size[1]:
            raise ValueError(f"canvas {size} is smaller than the render {rgb.size}")
        canvas = Image.new("RGB", tuple(size), "white")
        canvas.paste(rgb, ((size[0] - rgb.size[0]) // 2, (size[1] - rgb.size[1]) // 2))
        rgb = canvas
    fresh = Image.frombytes("RGB", rgb.size, rgb.tobytes())  # no metadata (ICC, text) carried over
    buf = io.BytesIO()
    fresh.save(buf, format="PNG", compress_level=0)
    return buf.getvalue()


def rater_links(store: Store, base_url: str) -> list:
    """One full link per rater, in rater order: ``<base_url>/r/<token>``."""
    base = str(base_url).rstrip("/")
    if not re.match(r"^https?://[^/\s]+", base):
        raise ValueError(f"base_url must be like 'http://host:port', got {base_url!r}")
    return [f"{base}/r/{t}" for t in store.tokens()]


def base_url(host: str, port: int) -> str:
    """The address raters reach a server bound to ``host``:``port`` at (a wildcard bind: this
    machine's name, which the raters' network must resolve)."""
    if host in ("", "0.0.0.0", "::"):
        host = socket.gethostname()
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"http://{host}:{int(port)}"


PAGE = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>Which one is real?</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 body{font-family:system-ui,sans-serif;margin:0;background:#f4f4f4;color:#222;text-align:center}
 header{padding:6px 10px}#progress{color:#666}h2{margin:.3em 0;font-size:1.25em}
 .pair{display:flex;justify-content:center;align-items:flex-start;gap:16px;flex-wrap:nowrap;padding:0 6px}
 figure{margin:0;background:#fff;padding:6px;border-radius:6px;display:flex;flex-direction:column;align-items:center;min-width:0}
 figure img{max-height:calc(100vh - 11em);max-width:44vw;cursor:zoom-in;display:block;margin:auto}
 main.zoom .pair{overflow-x:auto;justify-content:flex-start}
 main.zoom figure img{max-height:none;max-width:none;cursor:zoom-out}
 figcaption{color:#666;font-size:.85em;min-height:1.2em;width:0;min-width:100%}  /* wraps to the image's width */
 #bar{position:sticky;bottom:0;background:#f4f4f4ee;padding:4px 0 6px;display:flex;justify-content:center;gap:16px;z-index:2}
 button{font-size:1.05em;padding:6px 18px;cursor:pointer}
 #feedback{min-height:1.4em;font-weight:bold}
 #notice{min-height:1.2em;color:#8a5a00}
 #resnote{color:#666;font-size:.9em}
 #intro{max-width:40em;margin:0 auto;padding:8px 14px;text-align:left;background:#fff;border-radius:6px}
 #intro li{margin:.25em 0}
 .ok{color:#1a7f37}.bad{color:#b42318}
 /* a short window (a laptop at 200 % zoom): the instructions (shown before the first pair) fold
    into the title, the pictures take the height left between the header and the answer bar */
 @media (max-height: 520px) {
  header{padding:2px 6px} header h2{font-size:.95em;margin:0} #howto,#resnote{display:none}
  #feedback,#notice{min-height:0} figure{padding:2px} figcaption{min-height:0}
  figure img{max-height:calc(100vh - 6.2em)} button{padding:3px 12px;font-size:.95em} #bar{padding:2px 0 3px}
 }
</style></head><body>
<section id="intro" hidden>
 <h2>Which one is real? A study of clothing on 3D bodies</h2>
 <p>You will see pairs of pictures of the same body in the same pose. In each pair <b>one</b> body wears clothing
 from the <em>reference data</em> (clothing simulated from a garment draped on the body: what the study calls
 “real”), and the <b>other</b> wears clothing <em>generated by a neural network</em> (the model the study tests).
 Choose the picture whose clothing you believe is the real one.</p>
 <ul>
  <li>Both pictures are shown together; there is no time limit. Look at the clothing: folds, wrinkles, hems, how it hangs.</li>
  <li>Click either picture to enlarge both (click again to shrink). Answer with the buttons, or the keys F (left) and J (right).</li>
  <li>The first pair(s) are practice and tell you whether you were right; after that there is no feedback.
      A few pairs are easy checks that you are looking.</li>
  <li>It takes about <span id="est">a few</span> minutes. You can close the tab and come back with the same link.</li>
 </ul>
 <p><b>Consent.</b> Taking part is voluntary. What is stored: your choices, how long each took, and whether the tab
 was in the background; no name, no e-mail, and the link's token is never exported with the answers. You may stop
 at any time; ask the person who gave you the link to delete your answers.</p>
 <p><label><input type="checkbox" id="consent"> I have read this and agree to take part.</label></p>
 <p style="text-align:center"><button id="start" disabled>Start</button></p>
</section>
<div id="study" hidden>
<header><h2>Which of the two is the <em>real</em> one?</h2>
<div id="howto">Real = clothing from the reference data; the other was generated. Click a picture to enlarge both. Keys: F = left, J = right.</div>
<div id="resnote"></div>
<div id="progress"></div><div id="feedback"></div><div id="notice" role="status"></div></header>
<main id="main"><div class="pair">
 <figure><img id="img-left" alt="left image"><figcaption id="cap-left"></figcaption></figure>
 <figure><img id="img-right" alt="right image"><figcaption id="cap-right"></figcaption></figure>
</div>
<div id="bar"><button id="btn-left" data-side="left">Left is real</button><button id="btn-right" data-side="right">Right is real</button></div>
</main>
</div>
<div id="done" hidden><h2>Thank you, that was all.</h2><p>You may close this tab.</p></div>
<script>
const TOKEN = __TOKEN__;
const ZOOM = 2;  // a click shows both images at twice their size on the page (at least their own pixels)
const QKEY = 'cape-study-queue-' + TOKEN;  // answers not yet acknowledged by the server (kept across reloads)
let cur = null, t0 = null, shownAt = null, events = [], blurs = 0, busy = false, loaded = 0, started = false;
const now = () => performance.now();
const $ = id => document.getElementById(id);
const sleep = ms => new Promise(res => setTimeout(res, ms));
window.capeStudy = {sent: 0, queued: () => queue().length};
window.addEventListener('blur', () => { blurs++; events.push({type: 'blur', t: Math.round(now() - (t0 || now()))}); });
window.addEventListener('focus', () => events.push({type: 'focus', t: Math.round(now() - (t0 || now()))}));
let hiddenMs = 0, hiddenSince = null;  // exposure = time the pair was on screen with the tab visible
document.addEventListener('visibilitychange', () => {
  events.push({type: document.hidden ? 'hidden' : 'visible', t: Math.round(now() - (t0 || now()))});
  if (document.hidden) hiddenSince = now(); else if (hiddenSince !== null) { hiddenMs += now() - hiddenSince; hiddenSince = null; }
});
function queue() { try { return JSON.parse(localStorage.getItem(QKEY) || '[]'); } catch (e) { return []; } }
function saveQueue(q) { try { localStorage.setItem(QKEY, JSON.stringify(q)); } catch (e) { /* private mode: kept in memory below */ } memQ = q; }
let memQ = null;
function pending() { const q = queue(); return q.length || !memQ ? q : memQ; }
function unzoomAll() {
  $('main').classList.remove('zoom');
  for (const s of ['left', 'right']) { $('img-' + s).style.height = ''; $('cap-' + s).textContent = ''; }
}
function zoomAll() {
  // both images at one size: the pair is never shown at two sizes
  const h = Math.max(...['left', 'right'].map(s => $('img-' + s).getBoundingClientRect().height));
  const nat = Math.max($('img-left').naturalHeight, $('img-right').naturalHeight);
  const target = Math.max(ZOOM * h, nat);
  $('main').classList.add('zoom');
  for (const s of ['left', 'right']) {
    const img = $('img-' + s), f = target / img.naturalHeight;
    img.style.height = Math.round(target) + 'px';
    $('cap-' + s).textContent = `×${f.toFixed(1)} of the ${img.naturalWidth}×${img.naturalHeight} px render` +
      (f > 1.05 ? ' (enlarged: no finer detail than its pixels)' : '') + ' · click again to shrink';
  }
}
for (const side of ['left', 'right']) {
  const img = $('img-' + side);
  img.dataset.side = side;
  img.addEventListener('load', () => {
    if (++loaded === 2) {
      t0 = now(); shownAt = new Date().toISOString(); setButtons(true);
      $('resnote').textContent = img.naturalHeight < 400 ? `The renders are ${img.naturalWidth}×${img.naturalHeight} px: enlarging shows them bigger, not in more detail.` : '';
    }
  });
  img.addEventListener('click', () => {
    if ($('main').classList.contains('zoom')) unzoomAll(); else zoomAll();
    events.push({type: 'zoom', side: side, t: Math.round(now() - (t0 || now()))});
  });
  $('btn-' + side).addEventListener('click', () => answer(side));
}
document.addEventListener('keydown', e => {
  if (!started || e.ctrlKey || e.metaKey || e.altKey) return;
  const k = (e.key || '').toLowerCase();  // Caps Lock or Shift: 'F' is 'f'
  if (k === 'f' || e.code === 'KeyF') answer('left');
  else if (k === 'j' || e.code === 'KeyJ') answer('right');
});
$('consent').addEventListener('change', () => { $('start').disabled = !$('consent').checked; });
$('start').addEventListener('click', () => { if ($('consent').checked) begin(); });
function setButtons(on) { for (const s of ['left', 'right']) $('btn-' + s).disabled = !on; }
function notice(msg) { $('notice').textContent = msg; }
async function getJSON(r) { try { return await r.json(); } catch (e) { return {error: `the server answered ${r.status} without a message`}; } }
async function fetchNext() {
  for (let attempt = 0; ; attempt++) {
    try {
      const r = await fetch('/api/' + TOKEN + '/next');
      const j = await getJSON(r);
      if (r.status >= 500) throw new Error(String(r.status));
      if (attempt > 0) notice('');   // the server is back: the notice goes
      return [r, j];
    } catch (e) { notice('The connection to the study server was lost; trying again…'); await sleep(Math.min(3000, 300 * (attempt + 1))); }
  }
}
async function flush() {
  // send the kept answers, oldest first, until the server has acknowledged each (the same answer
  // twice is stored once); while it cannot be reached they stay in this page and its storage
  let last = null;
  for (let attempt = 0; pending().length; ) {
    const body = pending()[0];
    let r;
    try {
      r = await fetch('/api/' + TOKEN + '/answer', {method: 'POST', headers: {'Content-Type': 'application/json'}, body: JSON.stringify(body)});
      if (r.status >= 500) throw new Error(String(r.status));
    } catch (e) {
      attempt++;
      const n = pending().length;
      notice(`The study server cannot be reached: ${n === 1 ? 'your answer is' : n + ' answers are'} kept in this page and will be sent when it is back…`);
      await sleep(Math.min(3000, 300 * attempt));
      continue;
    }
    const j = await getJSON(r);
    saveQueue(pending().slice(1));
    notice('');   // acknowledged: any earlier notice (connection lost, moved on) is over
    attempt = 0;
    window.capeStudy.sent++;
    if (r.status === 409) notice((j.error || 'This pair was already answered elsewhere.') + ' Moving on to the next pair.');
    else if (!r.ok) notice(j.error || 'error');
    last = j;
  }
  return last;
}
async function next() {
  setButtons(false);
  const [r, j] = await fetchNext();
  if (!r.ok) { notice(j.error || 'error'); return; }
  $('progress').textContent = j.done ? '' : `Pair ${j.n_done + 1} of ${j.n_total}` + (j.practice ? ' (practice)' : '');
  if (j.done) { $('study').hidden = true; $('intro').hidden = true; $('done').hidden = false; return; }
  cur = j; loaded = 0; t0 = null; events = []; blurs = 0; hiddenMs = 0; hiddenSince = null;
  unzoomAll();
  for (const s of ['left', 'right']) { $('img-' + s).src = j.images[s]; }
}
async function answer(side) {
  if (busy || !cur || t0 === null) return;
  busy = true; setButtons(false);
  const body = {trial_id: cur.trial_id, choice: side, response_ms: Math.round(now() - t0), exposure_ms: Math.max(0, Math.round(now() - t0 - hiddenMs)),
                blur_count: blurs, events: events.slice(0, 200), shown_at: shownAt};
  try {
    saveQueue(pending().concat([body]));
    const j = await flush();
    const fb = $('feedback');
    if (j && j.feedback !== undefined) {
      fb.textContent = j.feedback ? 'Correct: that was the real one.' : 'No: the other one was real.'; fb.className = j.feedback ? 'ok' : 'bad';
      await sleep(900);
    }
    fb.textContent = ''; fb.className = '';
    await next();
  } finally { busy = false; }
}
function begin() {
  started = true; $('intro').hidden = true; $('study').hidden = false;
  next();
}
async function boot() {
  await flush();   // answers kept from a visit while the server was down
  const [r, j] = await fetchNext();
  if (r.ok && !j.done && j.n_done === 0) {   // a new rater: instructions and consent first
    $('est').textContent = String(Math.max(1, Math.round(j.n_total * 12 / 60)));
    $('intro').hidden = false;
    return;
  }
  begin();
}
boot();
</script></body></html>
"""

INDEX = """<!doctype html><html lang="en"><head><meta charset="utf-8"><title>Study</title></head>
<body style="font-family:system-ui,sans-serif;text-align:center"><h2>Real or fake? A user study</h2>
<p>Open the link with your personal token that you were given (…/r/&lt;token&gt;).</p></body></html>"""


PROGRESS = """<!doctype html><html lang="en"><head><meta charset="utf-8"><title>Study progress</title>
<style>body{font-family:system-ui,sans-serif;margin:20px;color:#222}table{border-collapse:collapse}
td,th{border:1px solid #ccc;padding:3px 10px;text-align:right}th{background:#eee}caption{text-align:left;margin-bottom:6px}</style>
</head><body><h2>Study progress: __NAME__</h2>
<p>__ANSWERS__ of __EXPECTED__ answers (__PCT__ %) from __STARTED__ of __N__ raters; __FINISHED__ finished.
<a href="__JSON__">as JSON</a> · <a href="__CSV__">answers as CSV</a> (no tokens)</p>
<table><caption>per rater (no tokens: the rater index is the rater's row in plan.json)</caption>
<tr><th>rater</th><th>answered</th><th>of</th><th>last answer (UTC)</th></tr>
__ROWS__
</table></body></html>"""


def _parse_json(request):
    """The request's JSON body, or AnswerError(400) naming what is wrong (not JSON, not UTF-8,
    nested too deeply for the parser: never a 500)."""
    data = request.get_data(cache=False)
    try:
        return json.loads(data)
    except RecursionError:
        raise AnswerError("the body is nested too deeply: send one flat JSON object {trial_id, choice, …}", 400) from None
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError, too many digits in an int
        raise AnswerError(f"the body must be a JSON object {{trial_id, choice, response_ms, …}} ({type(e).__name__})",
                          400) from None


def create_app(study_dir, admin_key: str | None = None):
    """The Flask app for the study in ``study_dir`` (``study.sqlite`` + ``renders/``)."""
    from flask import Flask, jsonify, request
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
        if not TOKEN_RE.fullmatch(token) or not store.is_rater(token):
            raise AnswerError("unknown rater token: open the link you were given", 403)
        return store.public_ids(token)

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
        return PAGE.replace("__TOKEN__", json.dumps(token))

    @app.get("/api/<token>/next")
    def nxt(token):
        ids = rater(token)
        n = store.next_trial(token)
        out = {"done": n["done"], "n_done": n["n_done"], "n_total": n["n_total"]}
        if not n["done"]:
            tid, left, right = ids["of"][n["trial_id"]]
            # practice is announced (and answered with feedback); test and catch trials look alike
            out.update(trial_id=tid, position=n["position"], practice=n["kind"] == "practice",
                       images={"left": f"/img/{token}/{left}", "right": f"/img/{token}/{right}"})
        return jsonify(out)

    @app.post("/api/<token>/answer")
    def answer(token):
        ids = rater(token)
        if not request.is_json:
            return err("send the answer as JSON (Content-Type: application/json)", 415)
        body = _parse_json(request)
        if not isinstance(body, dict):
            return err("the body must be a JSON object {trial_id, choice, response_ms, …}", 400)
        unknown = set(body) - set(ANSWER_FIELDS)
        if unknown:
            names = ", ".join(json.dumps(k)[:40] for k in sorted(unknown)[:5])
            return err(f"unknown fields {names}; an answer has {', '.join(ANSWER_FIELDS)}", 400)
        pub = body.get("trial_id")
        if not isinstance(pub, str) or not ID_RE.fullmatch(pub):
            return err("trial_id must be the trial id string from /next", 400)
        tid = ids["trial"].get(pub)
        if tid is None:
            return err(f"trial {pub!r} is not in this rater's plan (use the trial_id from /next)", 404)
        res = store.record(token, tid, body.get("choice"), body.get("response_ms"), body.get("exposure_ms"),
                           body.get("blur_count", 0), body.get("events", []), body.get("shown_at"))
        out = {"ok": True, "duplicate": res["duplicate"], "position": res["position"]}
        if store.assignment(token, tid)["kind"] == "practice":
            out["feedback"] = res["chose_real"]
        return jsonify(out), (200 if res["duplicate"] else 201)

    @app.get("/img/<token>/<image_id>")
    def image(token, image_id):
        ids = rater(token)
        hit = ids["image"].get(image_id) if ID_RE.fullmatch(image_id) else None
        if hit is None:
            return err("an image is /img/<token>/<image id from /next>; this one is not in this rater's plan", 404)
        tid, side = hit
        a = store.assignment(token, tid)
        paths = {}
        for s, name in (("real", a["real_file"]), ("fake", a["fake_file"])):
            if not FILE_RE.match(name) or not (renders / name).resolve().is_relative_to(renders) \
                    or not (renders / name).is_file():
                return err("image not available", 404)
            paths[s] = str(renders / name)
        sizes = [_png_size(p) for p in paths.values()]
        canvas = (max(w for w, _ in sizes), max(h for _, h in sizes))  # both sides: one size
        data = served_png(paths["real"] if side == a["real_side"] else paths["fake"], canvas)
        return app.response_class(data, mimetype="image/png")

    def admin():
        given = request.args.get("key", "") or request.headers.get("X-Admin-Key", "")
        if not key or not hmac.compare_digest(given.encode(), key.encode()):
            raise AnswerError("the admin views need ?key=<the study's admin key> (admin_key.txt)", 403)

    @app.get("/admin/progress")
    def progress():
        """An HTML table for a person; JSON with ?format=json or ``Accept: application/json``."""
        admin()
        rows = store.progress()
        done, expected = sum(r["n_done"] for r in rows), sum(r["n_total"] for r in rows)
        fmt = request.args.get("format", "")
        if fmt not in ("", "json", "html"):
            return err(f"format must be 'json' or 'html', got {fmt[:20]!r}", 400)
        acc = request.accept_mimetypes  # a client that prefers JSON to HTML (not */*) gets JSON
        if fmt == "json" or (fmt == "" and acc["application/json"] > acc["text/html"]):
            return jsonify(raters=rows, answers=done, expected=expected)
        from urllib.parse import quote
        e = html.escape
        q = e("key=" + quote(request.args["key"], safe=""), quote=True) if request.args.get("key") else ""
        body = "\n".join(f"<tr><td>{r['rater_index']}</td><td>{r['n_done']}</td><td>{r['n_total']}</td>"
                         f"<td>{e(r['last_answer'] or '–')}</td></tr>" for r in rows)
        page = (PROGRESS.replace("__NAME__", e(store.meta("name") or "")).replace("__ANSWERS__", str(done))
                .replace("__EXPECTED__", str(expected)).replace("__PCT__", f"{100 * done / max(expected, 1):.0f}")
                .replace("__STARTED__", str(sum(r["n_done"] > 0 for r in rows))).replace("__N__", str(len(rows)))
                .replace("__FINISHED__", str(sum(r["n_done"] == r["n_total"] for r in rows)))
                .replace("__JSON__", "?" + "&amp;".join(x for x in (q, "format=json") if x))
                .replace("__CSV__", "export.csv" + ("?" + q if q else "")).replace("__ROWS__", body))
        return app.response_class(page, mimetype="text/html")

    @app.get("/admin/export.csv")
    def export():
        admin()
        return app.response_class(store.export_csv(), mimetype="text/csv",
                                  headers={"Content-Disposition": "attachment; filename=answers.csv"})

    return app


def serve_limits(connection_limit: int | None = None, channel_timeout: float = 30.0) -> dict:
    """The waitress settings that keep one client from stalling the study (issue 42): partial
    requests held open cost waitress a socket each but no worker thread, so what one client can
    exhaust is the connection limit. The limit is raised to what this process's file limit allows
    (the soft RLIMIT_NOFILE raised to the hard one, less 256 for the database, renders and the
    listening socket; default at most 8192), ``poll()`` replaces ``select()`` (which fails past
    1024 descriptors) and a connection silent for ``channel_timeout`` s is closed (checked every
    5 s). A client that holds more connections than the limit, or trickles a byte every few
    seconds into each, still stalls it: on a network you do not trust, put the app behind a
    reverse proxy that limits connections per client and times out slow headers."""
    try:
        import resource
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        want = hard if hard != resource.RLIM_INFINITY else 65536
        if soft < want:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
    except (ImportError, ValueError, OSError):
        soft = 1024
    room = max(64, int(soft) - 256)
    limit = min(room, 8192) if connection_limit is None else int(connection_limit)
    if not 1 <= limit <= room:
        raise ValueError(f"connection_limit must be in 1..{room} (this process's file limit), got {connection_limit}")
    if not 1 <= float(channel_timeout) <= 3600:
        raise ValueError(f"channel_timeout must be in 1..3600 s, got {channel_timeout}")
    return {"connection_limit": limit, "channel_timeout": float(channel_timeout), "cleanup_interval": 5,
            "asyncore_use_poll": True, "backlog": 2048}


def serve(study_dir, host: str = "127.0.0.1", port: int = 8050, threads: int = 8, connection_limit: int | None = None,
          channel_timeout: float = 30.0):
    """Serve the study with waitress (a production WSGI server; blocks). Prints the full rater
    links (the address raters use: for a wildcard bind, this machine's name). Connection
    settings: :func:`serve_limits`."""
    from waitress import serve as wserve
    lim = serve_limits(connection_limit, channel_timeout)
    app = create_app(study_dir)
    base = base_url(host, port)
    links = rater_links(app.config["store"], base)
    print(f"serving study {Path(study_dir).resolve()} on {base}/ (bound to {host}:{port}); "
          f"{len(links)} rater links, one per person:", flush=True)
    for link in links:
        print(f"  {link}", flush=True)
    print(f"progress: {base}/admin/progress?key=<admin_key.txt>", flush=True)
    print(f"connections: at most {lim['connection_limit']} open, idle ones closed after {lim['channel_timeout']:g} s", flush=True)
    wserve(app, host=host, port=port, threads=threads, ident="cape_lite-study", max_request_body_size=MAX_BODY * 4, **lim)
