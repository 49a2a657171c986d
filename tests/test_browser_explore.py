"""The explorer the way a user meets it, in headless Chromium (Debian's ``chromium`` driven by
Python ``playwright``): ``python -m cape_lite explore`` served on a free localhost port, and
notebook 06 in JupyterLab. Each control is moved and the views' pixels must change; the latency
from input to changed pixels is read in the page (the views note the wall-clock time of the first
animation frame after a new frame's arrays arrive, or after the mouse moved the camera), printed,
and written to ``explore-latency.json`` beside the screenshots under ``$CAPE_LITE_ARTIFACTS``
(default ``.cache/test-artifacts/``), where ``benchmarks/bench_sample.py`` reads it. Latencies
are reported, not asserted: the tests wait on the explorer's states, never on time. A missing
browser fails under CI=true."""
import contextlib
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from _browser import CHROMIUM, FLAGS, chromium_page, free_port, require_browser

pytestmark = [pytest.mark.browser]

ROOT = Path(__file__).resolve().parents[1]
ART = Path(os.environ.get("CAPE_LITE_ARTIFACTS", ROOT / ".cache" / "test-artifacts"))


def _env():
    env = dict(os.environ, VTK_DEFAULT_OPENGL_WINDOW="vtkOSOpenGLRenderWindow", OMP_NUM_THREADS="1",
               MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    env.pop("DISPLAY", None)
    return env


def _wait_http(url, proc, timeout, log):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            raise AssertionError(f"server exited with {proc.returncode}:\n{Path(log).read_text()[-3000:]}")
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except Exception:
            time.sleep(0.5)
    raise AssertionError(f"{url} did not answer within {timeout} s:\n{Path(log).read_text()[-3000:]}")


def _stop(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def _pixels(locator):
    from PIL import Image
    import io
    return np.asarray(Image.open(io.BytesIO(locator.screenshot())).convert("RGB")).astype(np.int16)


def _wait_changed(locator, before, timeout=30.0, threshold=0.002):
    """Poll the view's region until enough pixels differ from ``before``: (pixels, seconds, fraction)."""
    t0 = time.perf_counter()
    while True:
        now = _pixels(locator)
        h, w = min(now.shape[0], before.shape[0]), min(now.shape[1], before.shape[1])  # a resize is not a change
        frac = float((np.abs(now[:h, :w] - before[:h, :w]).max(-1) > 24).mean())
        if frac > threshold or time.perf_counter() - t0 > timeout:
            return now, time.perf_counter() - t0, frac


def _wait_drawn(locator, timeout=60.0):
    """The view's pixels once the body is drawn (not a blank first frame)."""
    t0 = time.perf_counter()
    while True:
        px = _pixels(locator)
        if (px.min(-1) < 200).mean() > 0.01 or time.perf_counter() - t0 > timeout:
            time.sleep(0.5)
            return _pixels(locator)
        time.sleep(0.3)


def _wait_still(read, still, timeout=30.0):
    """Poll ``read()`` until its value has not changed for ``still`` s (or ``timeout``); the value."""
    t0 = last_change = time.perf_counter()
    last = read()
    while time.perf_counter() - t0 < timeout:
        time.sleep(0.2)
        now = read()
        if now != last:
            last, last_change = now, time.perf_counter()
        elif time.perf_counter() - last_change >= still:
            break
    return last


def _wait_settled(app, timeout=60.0):
    """The explorer's own state, read from its status line: no update pending or scheduled and
    its last frame pushed (``data-settled='1'``), as when a user looks at the result before the
    next input. Returns the update count."""
    state = app.locator(".cape-state").last
    state.wait_for(state="attached", timeout=timeout * 1000)
    t0 = time.perf_counter()
    while state.get_attribute("data-settled") != "1":
        assert time.perf_counter() - t0 < timeout, f"the explorer did not settle within {timeout:.0f} s"
        time.sleep(0.1)
    return int(state.get_attribute("data-updates"))


def _wait_scroll_settled(page, still=1.0):
    """No scroll container of the page moved for ``still`` s. After 'run all' JupyterLab keeps
    scrolling its active (last) cell into view for a while; a screenshot of the explorer taken
    meanwhile shows whatever cell is passing by (seen in fresh clones)."""
    js = "Array.from(document.querySelectorAll('*')).filter(e => e.scrollTop > 0).map(e => e.scrollTop).join(',')"
    _wait_still(lambda: page.evaluate(js), still)


def _save(arr, name):
    from PIL import Image
    ART.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr.astype(np.uint8)).save(ART / name)


def _wait_page_settled(page, timeout=60.0):
    """The session's own state, read from its status line: no request in flight or queued
    (``data-settled='1'``). Returns the session's update count."""
    page.wait_for_function("(() => { const s = document.querySelector('.cape-status .cape-state');"
                           " return s && s.dataset.settled === '1'; })()", timeout=timeout * 1000)
    return int(page.locator(".cape-status .cape-state").get_attribute("data-updates"))


def _now_ms():
    return time.time() * 1000.0


def _drag_right(page, target):
    """Press at the centre of ``target`` and drag 160 px to the right (a camera rotation); returns
    the wall-clock time (ms) just before the drag, for ``_latency``."""
    bb = target.bounding_box()   # in the page's coordinates, also for a locator inside an iframe
    cx, cy = bb["x"] + bb["width"] / 2, bb["y"] + bb["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    t0 = _now_ms()
    page.mouse.move(cx + 160, cy, steps=6)
    page.mouse.up()
    return t0


INPUT_JS = ("window.capeInputs = window.capeInputs || {}; ['pointerdown', 'click', 'pointermove', 'change', 'wheel']"
            ".forEach(t => window.addEventListener(t, () => (window.capeInputs[t] = window.capeInputs[t] || [])"
            ".push(Date.now()), true));")


def _input_at(frame, kind, t0):
    """The wall-clock time (ms) of the first ``kind`` event the page saw at or after ``t0``: the
    input itself, not the test's call that caused it (which may first wait for a menu to settle)."""
    ts = [t for t in frame.evaluate(f"window.capeInputs['{kind}'] || []") if t >= t0 - 1]
    assert ts, f"the page saw no {kind} event"
    return min(ts)


def _latency(frame, key, kind, t0, views_frame=None):
    """Input (``kind`` event in ``frame``) → the views' next ``key`` event (in ``views_frame``), ms."""
    t_in = _input_at(frame, kind, t0)
    return _first_after(views_frame or frame, key, t_in)


def _first_after(frame, key, t0, timeout=30.0):
    """The first time (wall clock, ms) the views noted in ``capeViews[key]`` after ``t0``
    ('drawn': a new frame's arrays on screen; 'moved': a camera moved by the mouse), minus t0."""
    t_end = time.perf_counter() + timeout
    while time.perf_counter() < t_end:
        ts = [t for t in frame.evaluate(f"window.capeViews.{key}") if t >= t0]
        if ts:
            return min(ts) - t0
        time.sleep(0.05)
    raise AssertionError(f"no '{key}' event within {timeout:.0f} s of the input")


def _select(page, cls, text, opened=False):
    if not opened:
        page.locator(f".{cls}").first.click()
    page.locator(".v-overlay .v-list-item", has_text=text).first.click()


def _click_slider(page, cls, at):
    box = page.locator(f".{cls} .v-slider-track").first.bounding_box()
    page.mouse.click(box["x"] + at * box["width"], box["y"] + box["height"] / 2)


def _open_explorer(page, url):
    page.goto(url, wait_until="networkidle", timeout=120_000)
    page.wait_for_function("document.body.dataset.capeViews === 'ready'", timeout=120_000)
    _wait_page_settled(page)
    return _wait_drawn(page.locator(".cape-views").first)


def _console(page):
    msgs = []
    page.on("console", lambda m: msgs.append(f"{m.type}: {m.text}") if m.type == "error" else None)
    page.on("response", lambda r: msgs.append(f"HTTP {r.status} {r.request.method} {r.url}") if r.status >= 400 else None)
    return msgs


@contextlib.contextmanager
def _two_sessions(viewport=(1280, 900)):
    """Two browser sessions (two contexts of one headless Chromium: no shared cookies, storage
    or tabs), as two visitors are."""
    require_browser()
    from playwright.sync_api import sync_playwright
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            size = {"width": viewport[0], "height": viewport[1]}
            yield browser.new_context(viewport=size).new_page(), browser.new_context(viewport=size).new_page()
        finally:
            browser.close()


def _start_explorer(tmp_path):
    """``python -m cape_lite explore`` on a free port, its output in a log: (process, url, log path)."""
    port = free_port()
    log = tmp_path / "explore.log"
    with open(log, "w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "cape_lite", "explore", "--port", str(port)], cwd=ROOT,
                                env=_env(), stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    return proc, f"http://127.0.0.1:{port}/", log


def test_browser_explore_cli(tmp_path):
    """``python -m cape_lite explore``: every control changes the drawn frame (input → new frame
    on screen, timed in the page), rotate and zoom move both views, a refused state is a message
    in the page, no console errors, and a second browser session holds its own state."""
    require_browser()
    proc, url, log = _start_explorer(tmp_path)
    lat, poll = {}, {}
    try:
        _wait_http(url, proc, 240, log)
        with _two_sessions() as (page, other):
            errors = _console(page)
            views = page.locator(".cape-views").first
            body_view, disp_view = page.locator(".cape-view-body").first, page.locator(".cape-view-disp").first
            a = _open_explorer(page, url)
            _save(a, "explore-cli-0.png")
            assert (a.min(-1) < 200).mean() > 0.01, "the 3D views stayed blank"
            rgb = a.reshape(-1, 3)
            assert ((rgb[:, 2] - rgb[:, 0]) > 40).mean() > 0.01, "no garment colour (blue top) in the left view"

            page.evaluate(INPUT_JS)

            def timed(name, act, shot, prepare=None, kind="pointerdown"):
                before = _pixels(views)
                if prepare is not None:
                    prepare()
                t0, p0 = _now_ms(), time.perf_counter()
                act()
                after, _, frac = _wait_changed(views, before)      # the old test's measure: screenshots
                poll[name] = (time.perf_counter() - p0) * 1000
                lat[name] = _latency(page, "drawn", kind, t0)
                _wait_page_settled(page)
                _save(_pixels(views), f"explore-cli-{shot}.png")
                assert frac > 0.002, f"the views did not change after {name} (changed fraction {frac:.4f})"

            timed("z slider (PC1)", lambda: _click_slider(page, "cape-z0", 0.95), "1-z")
            assert "2.7" in page.locator(".cape-z-label").first.inner_text()   # the slider's value, read out
            timed("clothing type (menu item clicked)", lambda: _select(page, "cape-clothing", "longlong", opened=True),
                  "2-type", prepare=lambda: (page.locator(".cape-clothing").first.click(),
                                             page.locator(".v-overlay .v-list-item").first.wait_for(state="visible")),
                  kind="click")
            timed("frame", lambda: _click_slider(page, "cape-frame", 0.9), "3-frame")
            timed("β1", lambda: _click_slider(page, "cape-beta0", 0.9), "4-beta")
            timed("random z", lambda: page.locator(".cape-random").first.click(), "5-random", kind="click")
            timed("temperature", lambda: _click_slider(page, "cape-temperature", 0.1), "6-temperature")
            # a drag over a slider: the last state is the one drawn, soon after the release
            box = page.locator(".cape-z1 .v-slider-track").first.bounding_box()
            y = box["y"] + box["height"] / 2
            page.mouse.move(box["x"] + box["width"] / 2, y)
            page.mouse.down()
            page.mouse.move(box["x"] + 0.9 * box["width"], y, steps=24)
            t_up = _now_ms()
            page.mouse.up()
            _wait_page_settled(page)
            lat["z drag: release → last frame"] = max(max(page.evaluate("window.capeViews.drawn")) - t_up, 0.0)
            # rotate on the left view: both views turn (linked cameras)
            d0, b0 = _pixels(disp_view), _pixels(body_view)
            t0 = _drag_right(page, body_view)
            lat["rotate (drag)"] = _latency(page, "moved", "pointermove", t0)
            _, _, frac_d = _wait_changed(disp_view, d0, timeout=10.0)
            if frac_d <= 0.002:
                # seen once in eight runs under load: the drag's camera reached neither view's
                # pixels; a second drag tells a lost drag (both views turn now) from a broken link
                print(f"\nfirst rotation left the right view unchanged (left view changed: "
                      f"{bool(np.abs(_pixels(body_view) - b0).max() > 24)}); dragging again")
                d0 = _pixels(disp_view)
                _drag_right(page, body_view)
                _, _, frac_d = _wait_changed(disp_view, d0)
            _save(_pixels(views), "explore-cli-7-rotated.png")
            assert frac_d > 0.002, "rotating the left view did not turn the right one"
            assert np.abs(_pixels(body_view) - b0).max() > 24
            # zoom on the right view: the left one zooms too
            b1 = _pixels(body_view)
            db = disp_view.bounding_box()
            page.mouse.move(db["x"] + db["width"] / 2, db["y"] + db["height"] / 2)
            t0 = _now_ms()
            page.mouse.wheel(0, -400)
            lat["zoom (wheel)"] = _latency(page, "moved", "wheel", t0)
            _, _, frac_b = _wait_changed(body_view, b1)
            _save(_pixels(views), "explore-cli-8-zoomed.png")
            assert frac_b > 0.002, "zooming the right view did not zoom the left one"
            # the server's refusals are shown in the page, the last good frame stays
            page.evaluate("window.trame.state.set('clothing', 'skirt'); window.capeRequest('frame')")
            _wait_page_settled(page)
            status = page.locator(".cape-status").inner_text()
            assert "not applied" in status and "skirt" in status, status
            page.screenshot(path=str(ART / "explore-cli-9-error.png"))
            page.evaluate("window.trame.state.set('clothing', 'longlong'); window.capeRequest('frame')")
            _wait_page_settled(page)
            assert "not applied" not in page.locator(".cape-status").inner_text()
            mine = page.locator(".cape-status .cape-text").inner_text()
            # a second browser session: its own state, from the default
            errors2 = _console(other)
            o = _open_explorer(other, url)
            _save(o, "explore-cli-10-second-session.png")
            theirs = other.locator(".cape-status .cape-text").inner_text()
            assert "shortlong" in theirs and "longlong" not in theirs, theirs
            assert "0.00" in other.locator(".cape-z-label").first.inner_text()
            _select(other, "cape-clothing", "shortshort")
            _wait_page_settled(other)
            assert "shortshort" in other.locator(".cape-status .cape-text").inner_text()
            assert errors2 == [], errors2
            time.sleep(0.5)
            assert page.locator(".cape-status .cape-text").inner_text() == mine, "the second session changed the first"
            assert errors == [], errors
        _report(lat, "explore (python -m cape_lite explore)", poll)
    finally:
        _stop(proc)


def _views_frame(page, iframe, timeout=120.0):
    """The iframe's document once its vtk.js views are ready. JupyterLab may detach and
    re-attach an output (its notebook windowing), which reloads the iframe: look it up afresh."""
    t_end = time.perf_counter() + timeout
    while time.perf_counter() < t_end:
        try:
            inner = iframe.element_handle(timeout=5_000).content_frame()
            if inner is not None and inner.evaluate("document.body && document.body.dataset.capeViews") == "ready":
                return inner
        except Exception:   # navigating, detached: try again
            pass
        time.sleep(0.3)
    page.screenshot(path=str(ART / "explore-lab-views-not-ready.png"))
    raise AssertionError(f"the explorer's views in JupyterLab never got ready; iframe {iframe.get_attribute('src')}; "
                         f"frames {[f.url for f in page.frames]}")


def _report(lat, title, poll=None):
    """Print the latencies and add them to explore-latency.json: ``lat`` measured in the page
    (input event → first animation frame with the new pixels), ``poll`` the old measure (the test's
    call → a screenshot of the views showing a change; an upper bound that includes the screenshots)."""
    import json
    ART.mkdir(parents=True, exist_ok=True)
    path = ART / "explore-latency.json"
    old = json.loads(path.read_text()) if path.exists() else {}
    old[title] = lat
    if poll:
        old[title + " — screenshot poll"] = poll
    path.write_text(json.dumps(old, indent=1, ensure_ascii=False))
    print(f"\n{title}: input → changed pixels (ms): " + ", ".join(f"{k} {v:.0f}" for k, v in lat.items()))
    if poll:
        print(f"{title}, screenshot poll (upper bound): " + ", ".join(f"{k} {v:.0f}" for k, v in poll.items()))


NOTEBOOK = ROOT / "notebooks" / "06_sampling_and_latent_space.ipynb"


def test_browser_explore_jupyterlab(tmp_path):
    """Notebook 06 in JupyterLab: run all cells, find the explorer, move a z slider and change
    the clothing type (the views' pixels must change each time), rotate one view (both turn)."""
    require_browser()
    import shutil
    work = tmp_path / "nb"
    work.mkdir()
    shutil.copy(NOTEBOOK, work / NOTEBOOK.name)      # JupyterLab may autosave: never the repository's copy
    port, token = free_port(), "cape-test-token"
    env = _env()
    env.setdefault("CAPE_LITE_PROFILE", "ci")
    env["JUPYTER_CONFIG_DIR"] = str(tmp_path / "jupyter-config")   # no user settings, no workspace state
    env["JUPYTERLAB_WORKSPACES_DIR"] = str(tmp_path / "workspaces")
    log = tmp_path / "jupyterlab.log"
    cmd = [sys.executable, "-m", "jupyter", "lab", "--no-browser", f"--port={port}", "--ip=127.0.0.1",
           f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={work}", "--LabApp.expose_app_in_browser=True",
           "--ServerApp.open_browser=False"]
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        cmd.append("--allow-root")
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, cwd=work, env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_http(f"http://127.0.0.1:{port}/api/status?token={token}", proc, 120, log)
        with chromium_page(viewport=(1500, 1000)) as page:
            page.goto(f"http://127.0.0.1:{port}/lab/tree/{NOTEBOOK.name}?token={token}", timeout=120_000)
            page.wait_for_function("window.jupyterapp && document.querySelector('.jp-Notebook')", timeout=120_000)
            # a started kernel, then every cell
            page.wait_for_function("(() => { const w = window.jupyterapp.shell.currentWidget;"
                                   " return w && w.sessionContext && w.sessionContext.session &&"
                                   " w.sessionContext.session.kernel && w.sessionContext.session.kernel.status === 'idle'; })()",
                                   timeout=120_000)
            page.evaluate("window.jupyterapp.commands.execute('notebook:run-all-cells')")
            page.wait_for_function("document.body.innerText.includes('notebook ran in')", timeout=600_000)
            app = page.locator(".cape-latent-explorer").first
            _wait_scroll_settled(page)
            app.scroll_into_view_if_needed(timeout=30_000)
            _wait_scroll_settled(page)
            frame = app.locator("iframe").first
            frame.wait_for(state="visible", timeout=60_000)
            view = frame
            # no resize, scroll or click here: the view gets its frame from the kernel's trame state
            inner = _views_frame(page, frame)
            _wait_settled(app)
            a = _wait_drawn(view, timeout=120)
            _save(a, "explore-lab-0.png")
            assert (a.min(-1) < 200).mean() > 0.01, "the explorer's 3D view stayed blank in JupyterLab"
            lat = {}
            page.evaluate(INPUT_JS)
            inner.evaluate(INPUT_JS)
            # drag the first z slider's handle to the right
            handle = app.locator(".widget-slider .noUi-handle").first
            hb = handle.bounding_box()
            page.mouse.move(hb["x"] + hb["width"] / 2, hb["y"] + hb["height"] / 2)
            page.mouse.down()
            page.evaluate("(() => { const r = document.querySelector('.cape-latent-explorer .widget-readout');"
                          " new MutationObserver(() => (window.capeInputs.readout = window.capeInputs.readout || [])"
                          ".push(Date.now())).observe(r, {childList: true, characterData: true, subtree: true}); })()")
            t0 = _now_ms()
            page.mouse.move(hb["x"] + hb["width"] / 2 + 120, hb["y"] + hb["height"] / 2, steps=8)
            t_up, p0 = _now_ms(), time.perf_counter()
            page.mouse.up()
            b, _, frac_z = _wait_changed(view, a, threshold=0.001)
            poll = {"z slider (drag; from the release, as before)": (time.perf_counter() - p0) * 1000}
            lat["z slider (drag, first frame)"] = _latency(page, "drawn", "pointermove", t0, views_frame=inner)
            lat["z slider (readout changed → first frame)"] = _latency(page, "drawn", "readout", t0, views_frame=inner)
            _save(b, "explore-lab-1-z.png")
            # the camera frames every frame of every motion and the T-pose (issue 42): in the notebook's
            # narrow views the body covers less of the picture than it did, so fewer pixels change
            assert frac_z > 0.001, f"the view did not change after moving z (changed fraction {frac_z:.4f})"
            _wait_settled(app)
            lat["z drag: release → last frame"] = max(max(inner.evaluate("window.capeViews.drawn")) - t_up, 0.0)
            b = _pixels(view)
            select = app.locator("select").first          # the clothing type
            before_type = select.input_value()
            target = "shortshort" if before_type != "shortshort" else "longlong"
            t0, p0 = _now_ms(), time.perf_counter()
            select.select_option(target)
            c, _, frac_c = _wait_changed(view, b)
            poll["clothing type"] = (time.perf_counter() - p0) * 1000
            lat["clothing type"] = _latency(page, "drawn", "change", t0, views_frame=inner)
            assert select.input_value() == target, f"the clothing menu did not take {target!r}"
            _save(c, "explore-lab-2-type.png")
            status = app.locator(".cape-status").first
            assert frac_c > 0.002, (f"the view did not change after the clothing type {before_type} → "
                                    f"{select.input_value()} (changed fraction {frac_c:.4f}); status: {status.inner_text()}")
            assert target in status.inner_text() and "not applied" not in status.inner_text(), status.inner_text()
            assert "decode" in status.locator(".cape-timings").text_content()      # behind the details toggle
            # rotate in the left view: both views turn (in the browser, the kernel is not asked)
            d0 = _pixels(inner.locator(".cape-view-disp").first)
            t0 = _drag_right(page, inner.locator(".cape-view-body").first)
            lat["rotate (drag)"] = _latency(inner, "moved", "pointermove", t0)
            _, _, frac_d = _wait_changed(inner.locator(".cape-view-disp").first, d0)
            _save(_pixels(view), "explore-lab-3-rotated.png")
            assert frac_d > 0.002, "rotating the left view did not turn the right one"
            _report(lat, "JupyterLab (notebook 06)", poll)
    finally:
        _stop(proc)


# ---------------------------------------------------------------------------- framing, URL state, labels (issue 42, item 5)
FRAMING_SIZES = [(1280, 720), (1366, 768), (1400, 900), (1920, 1080)]

VIEW_GEOMETRY_JS = """(() => {
  const rect = (el) => { const r = el.getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; };
  const canvases = [...document.querySelectorAll('.cape-view-canvas')].map(rect);
  const captions = [...document.querySelectorAll('.cape-caption')].map(rect);
  const refs = window.trame.refs, V = window.capeViews;
  const cams = V.names.map(n => { const c = refs[n].getCamera(); return c && c.position ? c : null; });
  const foot = document.querySelector('footer');
  return {canvases, captions, fitted: V.fitted, cams, bar: rect(document.querySelector('.cape-colour-bar')),
          footer: foot ? rect(foot) : null};
})()"""


def _explorer_frames():
    """Every frame of every motion at the explorer's default state (as `explore` serves it):
    (posed, canonical) vertices."""
    from cape_lite.body.poses import MOTIONS
    from cape_lite.data.synthcape import load_sample
    from cape_lite.sample.explore import LatentExplorer
    from cape_lite.sample.generate import load_pretrained, posterior_axes, posterior_codes
    model, info = load_pretrained()
    ex = LatentExplorer(model, posterior=posterior_axes(posterior_codes(model, load_sample())), gmm=False)
    out = []
    for m in sorted(MOTIONS):
        for f in range(ex.n_frames):
            fr, _ = ex.maker.frame(ex.state.changed(motion=m, frame=f))
            out.append((m, f, fr.posed, fr.canonical))
    ex.close()
    return out


def _margins(points, cam, W, H):
    from cape_lite.sample.explore_view import project
    xy = project(points, cam, W, H)
    lo, hi = xy.min(0), xy.max(0)
    return min(lo[0] / W, 1 - hi[0] / W, lo[1] / H, 1 - hi[1] / H), (lo, hi)


@pytest.mark.slow
def test_browser_explore_frames_the_body_keeps_state_in_the_url_and_explains_labels(tmp_path):
    """At 1280 × 720, 1366 × 768, 1400 × 900 and 1920 × 1080, every frame of every motion (posed,
    left view) and the canonical body (|D| view) project inside the views with ≥ 5 % margin,
    under the camera the page really set; the captions sit outside the pictures (they cannot
    cover the body); the address keeps the state (a bookmark opened in another session shows it); every label has its one-line
    explanation."""
    require_browser()
    frames = _explorer_frames()
    proc, url, log = _start_explorer(tmp_path)
    worst = {}
    try:
        _wait_http(url, proc, 240, log)
        with _two_sessions(FRAMING_SIZES[0]) as (page, other):
            errors = _console(page)
            _open_explorer(page, url + "#motion=arm_raise&frame=12")
            page.wait_for_function("document.querySelector('.cape-status').innerText.includes('arm_raise 13/24')", timeout=60_000)
            for W, H in FRAMING_SIZES:
                page.set_viewport_size({"width": W, "height": H})
                page.wait_for_function(f"(() => {{ const c = document.querySelector('.cape-view-canvas'); "
                                       f"return window.capeViews.fitted && Math.abs(window.capeViews.fitted.aspect - "
                                       f"Math.min(...[...document.querySelectorAll('.cape-view-canvas')].map(e => e.clientWidth / e.clientHeight))) < 1e-3; }})()",
                                       timeout=30_000)
                _wait_page_settled(page)
                g = page.evaluate(VIEW_GEOMETRY_JS)
                cam = g["fitted"]["camera"]
                for c in g["cams"]:   # the camera the views hold is the fitted one
                    if c is not None:
                        assert np.allclose(c["position"], cam["position"], atol=1e-4), (c, cam)
                if g["footer"] is not None:   # the page's footer does not cover the pictures
                    assert all(c[1] + c[3] <= g["footer"][1] + 0.5 for c in g["canvases"]), (g["canvases"], g["footer"])
                m_min = 1.0
                for k, (_, _, _, cw, ch) in enumerate([(0, *r) for r in g["canvases"]]):
                    for motion, fr, posed, cano in frames:
                        m, (lo, hi) = _margins(posed if k == 0 else cano, cam, cw, ch)
                        m_min = min(m_min, m)
                        if k == 0:   # the caption above the picture never covers the body
                            cx, cy, cwid, chh = g["captions"][0]
                            body_top = g["canvases"][0][1] + lo[1]
                            assert cy + chh <= body_top, (motion, fr, cy + chh, body_top)
                    if k == 1:
                        bx = g["bar"][0]
                        assert g["canvases"][1][0] + g["canvases"][1][2] <= bx + 0.5, "the colour bar is beside the picture"
                worst[f"{W}x{H}"] = m_min
                page.screenshot(path=str(ART / f"explore-framing-{W}x{H}.png"))
                assert m_min >= 0.05, f"at {W} × {H} the body comes within {100 * m_min:.1f} % of the view's edge"
            print("\nsmallest margin over every frame of every motion, both views: " +
                  ", ".join(f"{k} {100 * v:.1f} %" for k, v in worst.items()))
            # the state in the URL: change it, open the address elsewhere, the same state comes back
            _select(page, "cape-clothing", "longshort")
            _wait_page_settled(page)
            _click_slider(page, "cape-z0", 0.9)
            _wait_page_settled(page)
            page.wait_for_function("location.hash.includes('clothing=longshort')", timeout=30_000)
            before = page.locator(".cape-z-label").first.inner_text()
            assert "0.00" not in before
            # the address is the state: another browser session (nothing shared with this one's server
            # state) opening it, as a bookmark or a link passed on, sees the same state. This page stays
            # open: a reload tears its vtk.js views down, which can log errors from the old document
            errors_b = _console(other)
            other.goto(page.url, wait_until="networkidle")
            other.wait_for_function("document.body.dataset.capeViews === 'ready'", timeout=120_000)
            other.wait_for_function("document.querySelector('.cape-status').innerText.includes('longshort')", timeout=60_000)
            _wait_page_settled(other)
            assert other.locator(".cape-z-label").first.inner_text() == before
            assert "arm_raise 13/24" in other.locator(".cape-status").inner_text()
            assert errors_b == [], errors_b
            # the labels explained: tooltips and the legend
            from cape_lite.sample.explore_view import LABEL_HELP
            assert "principal axis" in page.locator(".cape-z-label").first.get_attribute("title")
            assert "temperature" in page.locator(".cape-t-label").first.get_attribute("title")
            assert "|z|" in page.locator(".cape-status").first.get_attribute("title")
            assert "shortlong = short sleeves" in page.locator(".cape-caption").first.get_attribute("title")
            assert "mm" in page.locator(".cape-view-disp .cape-caption").first.get_attribute("title")
            page.locator(".cape-legend summary").click()
            legend = page.locator(".cape-legend").inner_text()
            assert all(LABEL_HELP[k].split(":")[0] in legend for k in LABEL_HELP), legend
            page.screenshot(path=str(ART / "explore-legend.png"))
            assert errors == [], errors
    finally:
        _stop(proc)
