"""The explorer the way a user meets it, in headless Chromium (Debian's ``chromium`` driven by
Python ``playwright``): ``python -m cape_lite explore`` served on a free localhost port, and
notebook 06 in JupyterLab. Each moves a z slider and changes the clothing type and checks that
the 3D view's pixels changed (two screenshots of the view's region, not of the page). The
screenshots are saved under ``$CAPE_LITE_ARTIFACTS`` (default ``.cache/test-artifacts/``) and the
input → changed-canvas latency is printed. A missing browser fails under CI=true."""
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from _browser import chromium_page, free_port, require_browser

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


def test_browser_explore_cli(tmp_path):
    require_browser()
    port = free_port()
    log = tmp_path / "explore.log"
    with open(log, "w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "cape_lite", "explore", "--port", str(port)], cwd=ROOT,
                                env=_env(), stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_http(f"http://127.0.0.1:{port}/", proc, 240, log)
        with chromium_page() as page:
            page.goto(f"http://127.0.0.1:{port}/", wait_until="networkidle", timeout=120_000)
            view = page.locator(".v-main img, .v-main canvas").first
            view.wait_for(state="visible", timeout=120_000)
            status = page.locator(".cape-status")
            page.wait_for_function("document.querySelector('.cape-status') && "
                                   "document.querySelector('.cape-status').innerText.includes('decode')", timeout=60_000)
            a = _wait_drawn(view)
            _save(a, "explore-cli-0.png")
            assert (a.min(-1) < 200).mean() > 0.01, "the 3D view stayed blank"
            # drag the first z slider to near its right end
            track = page.locator(".cape-z0 .v-slider-track").first
            box = track.bounding_box()
            page.mouse.click(box["x"] + 0.95 * box["width"], box["y"] + box["height"] / 2)
            b, dt_z, frac_z = _wait_changed(view, a)
            _save(b, "explore-cli-1-z.png")
            assert frac_z > 0.002, f"the view did not change after moving z (changed fraction {frac_z:.4f})"
            # change the clothing type
            page.locator(".cape-clothing").first.click()
            page.locator(".v-overlay .v-list-item", has_text="longlong").first.click()
            c, dt_c, frac_c = _wait_changed(view, b)
            _save(c, "explore-cli-2-type.png")
            assert frac_c > 0.002, f"the view did not change after the clothing type (changed fraction {frac_c:.4f})"
            assert "decode" in status.inner_text() and "not applied" not in status.inner_text()
            print(f"\nexplore (trame, server rendering): input → canvas changed in {dt_z * 1000:.0f} ms (z slider), "
                  f"{dt_c * 1000:.0f} ms (clothing type); {status.inner_text()}")
    finally:
        _stop(proc)


NOTEBOOK = ROOT / "notebooks" / "06_sampling_and_latent_space.ipynb"


def test_browser_explore_jupyterlab(tmp_path):
    """Notebook 06 in JupyterLab: run all cells, find the explorer, move a z slider and change
    the clothing type; the trame view's pixels must change each time."""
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
            # no resize, scroll or click here: the explorer itself must get its first frame to the
            # view (it pushes one to every client that connects, again after 0.5, 2 and 5 s)
            _wait_settled(app)
            a = _wait_drawn(view, timeout=120)
            _save(a, "explore-lab-0.png")
            assert (a.min(-1) < 200).mean() > 0.01, "the explorer's 3D view stayed blank in JupyterLab"
            # drag the first z slider's handle to the right
            handle = app.locator(".widget-slider .noUi-handle").first
            hb = handle.bounding_box()
            page.mouse.move(hb["x"] + hb["width"] / 2, hb["y"] + hb["height"] / 2)
            page.mouse.down()
            page.mouse.move(hb["x"] + hb["width"] / 2 + 120, hb["y"] + hb["height"] / 2, steps=8)
            page.mouse.up()
            b, dt_z, frac_z = _wait_changed(view, a)
            _save(b, "explore-lab-1-z.png")
            assert frac_z > 0.002, f"the view did not change after moving z (changed fraction {frac_z:.4f})"
            # the drag's queued updates run in the kernel for a moment after the first changed
            # frame (each ~0.15 s, a trailing push 0.3 s later): change the type once they are done
            _wait_settled(app)
            b = _pixels(view)
            select = app.locator("select").first          # the clothing type
            before_type = select.input_value()
            target = "shortshort" if before_type != "shortshort" else "longlong"
            select.select_option(target)
            assert select.input_value() == target, f"the clothing menu did not take {target!r}"
            c, dt_c, frac_c = _wait_changed(view, b)
            _save(c, "explore-lab-2-type.png")
            status = app.locator(".widget-html").last.inner_text()
            assert frac_c > 0.002, (f"the view did not change after the clothing type {before_type} → "
                                    f"{select.input_value()} (changed fraction {frac_c:.4f}); status: {status}")
            assert "decode" in status and "not applied" not in status, status
            print(f"\nJupyterLab explorer (trame backend): input → canvas changed in {dt_z * 1000:.0f} ms (z slider), "
                  f"{dt_c * 1000:.0f} ms (clothing type); {status}")
    finally:
        _stop(proc)
