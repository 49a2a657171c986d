"""Chapter 07 in a real browser: a rater opens the page, answers a few pairs, reloads and
continues; every answer is in the database exactly once, with response times and sides."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from _browser import chromium_page, free_port, require_browser
from _study_fixtures import small_study
from _study_server import server

pytestmark = [pytest.mark.browser]
ART = Path(os.environ.get("CAPE_LITE_ARTIFACTS", Path(__file__).resolve().parents[1] / ".cache" / "test-artifacts"))


def _consent(page):
    """A new rater reads the instructions and agrees before the first pair (Start stays disabled until then)."""
    page.wait_for_selector("#intro:not([hidden])", timeout=15000)
    assert page.is_disabled("#start")
    page.check("#consent")
    page.click("#start")
    page.wait_for_selector("#study:not([hidden])", timeout=15000)


def test_browser_rater_answers_reloads_and_continues(tmp_path):
    require_browser()
    s = small_study(tmp_path / "st", n_pairs=5, raters_per_pair=1, tokens=["browser-rater-01"], practice=1, catch=1)
    tok = s.tokens()[0]
    order = s.plan().raters[tok]
    with server(tmp_path / "st", free_port()) as url, chromium_page() as page:
        page.goto(f"{url}/r/{tok}")
        _consent(page)

        def answer(side, n_done):
            page.wait_for_function(f"document.getElementById('progress').textContent.startsWith('Pair {n_done + 1} of')")
            page.wait_for_selector(f"#btn-{side}:not([disabled])", timeout=15000)
            page.wait_for_timeout(50)
            if n_done % 2:
                page.click(f"#btn-{side}")
            else:  # an impatient double answer (button and key in one go) must count once
                key = "f" if side == "left" else "j"
                page.evaluate("([side, key]) => { document.getElementById('btn-' + side).click();"
                              " document.dispatchEvent(new KeyboardEvent('keydown', {key: key})); }", [side, key])

        answer("left", 0)   # the practice pair: feedback shows
        page.wait_for_selector("#feedback.ok, #feedback.bad", timeout=10000)
        answer("right", 1)
        answer("left", 2)
        page.wait_for_function("document.getElementById('progress').textContent.startsWith('Pair 4 of')")
        assert s.count() == 3
        page.reload()
        page.wait_for_function("document.getElementById('progress').textContent.startsWith('Pair 4 of')")
        assert page.evaluate("document.getElementById('img-left').src").endswith("/" + s.public_ids(tok)["of"][order[3][0]][1])
        for k in range(3, len(order)):
            answer("right" if k % 2 else "left", k)
        page.wait_for_selector("#done:not([hidden])", timeout=15000)
    rows = s.answers(tok)
    assert [r["trial_id"] for r in rows] == [t for t, _ in order]  # all, in order, once each
    assert [r["chosen_side"] for r in rows] == ["left", "right", "left"] + ["right" if k % 2 else "left" for k in range(3, len(order))]
    assert all(r["response_ms"] is not None and r["response_ms"] >= 0 for r in rows)
    assert all(r["shown_at"] for r in rows)


def test_browser_second_tab_moves_on_and_zoom_enlarges(tmp_path):
    """Two tabs on one token answer the same pair differently: the second is told that the
    first answer counts and goes on to the next pair (buttons live, no reload). A click on a
    small render enlarges it and the page says how small the render is."""
    require_browser()
    s = small_study(tmp_path / "st", n_pairs=3, raters_per_pair=1, tokens=["browser-rater-02"], practice=0, catch=1,
                    size=(60, 90), leaky=True)
    tok = s.tokens()[0]
    with server(tmp_path / "st", free_port()) as url, chromium_page() as a:
        b = a.context.new_page()
        for page in (a, b):
            page.goto(f"{url}/r/{tok}")
            _consent(page)
            page.wait_for_function("document.getElementById('progress').textContent.startsWith('Pair 1 of')")
            page.wait_for_selector("#btn-left:not([disabled])", timeout=15000)
        # zoom: twice the size on the page, with the render's own size said
        h0 = a.evaluate("document.getElementById('img-left').getBoundingClientRect().height")
        a.click("#img-left")
        a.wait_for_function(f"document.getElementById('img-left').getBoundingClientRect().height >= {1.9 * h0}")
        assert "60×90 px render" in a.inner_text("#cap-left") and "enlarged" in a.inner_text("#cap-left")
        hl, hr = a.evaluate("['left', 'right'].map(s => document.getElementById('img-' + s).getBoundingClientRect().height)")
        assert abs(hl - hr) < 1, "enlarging shows both images of the pair at one size"
        assert "60×90 px" in a.inner_text("#resnote")
        a.screenshot(path=str(tmp_path / "rater-zoomed.png"))
        a.click("#img-right")
        a.wait_for_function(f"Math.abs(document.getElementById('img-left').getBoundingClientRect().height - {h0}) < 1")
        assert a.inner_text("#cap-left") == ""
        # tab A answers left, tab B (still on the same pair) answers right
        a.click("#btn-left")
        a.wait_for_function("document.getElementById('progress').textContent.startsWith('Pair 2 of')")
        b.click("#btn-right")
        b.wait_for_function("document.getElementById('notice').textContent.includes('Moving on')")
        assert "already answered 'left'" in b.inner_text("#notice")
        b.wait_for_function("document.getElementById('progress').textContent.startsWith('Pair 2 of')")
        b.wait_for_selector("#btn-right:not([disabled])", timeout=15000)
        b.screenshot(path=str(tmp_path / "rater-second-tab.png"))
        b.click("#btn-right")  # and B goes on answering as usual
        b.wait_for_function("document.getElementById('progress').textContent.startsWith('Pair 3 of')")
        assert b.inner_text("#notice") == ""
    rows = s.answers(tok)
    assert [r["chosen_side"] for r in rows] == ["left", "right"] and [r["position"] for r in rows] == [0, 1]


@pytest.mark.slow
def test_browser_rater_page_at_200_percent_zoom_and_across_a_server_restart(tmp_path):
    """A 640 × 400 window at 200 % zoom (a 320 × 200 CSS viewport at 2 device pixels per CSS
    pixel): instructions and consent come first, both answer buttons stay in the window, F/J work
    with Caps Lock on; an answer given while the server is down stays in the page, the page says
    so, and it is stored once the server is back (the notice then goes)."""
    require_browser()
    from playwright.sync_api import sync_playwright
    from _browser import CHROMIUM, FLAGS
    from _study_server import kill9, start
    from cape_lite.study import Store
    s = small_study(tmp_path / "st", n_pairs=4, raters_per_pair=1, tokens=["browser-rater-03"], practice=0, catch=1,
                    size=(120, 180))
    tok = s.tokens()[0]
    port = free_port()
    proc, url = start(tmp_path / "st", port)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
            try:
                page = browser.new_context(viewport={"width": 320, "height": 200}, device_scale_factor=2).new_page()
                page.goto(f"{url}/r/{tok}")
                page.wait_for_selector("#intro:not([hidden])", timeout=15000)
                ART.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(ART / "rater-intro-200pc.png"))
                intro = page.inner_text("#intro")
                assert "generated by a neural network" in intro and "Consent" in intro and "voluntary" in intro
                page.keyboard.press("f")   # no answer before consent
                _consent(page)
                assert s.count() == 0

                def buttons_inside():
                    for side in ("left", "right"):
                        b = page.locator(f"#btn-{side}").bounding_box()
                        assert b and b["x"] >= 0 and b["y"] >= 0 and b["x"] + b["width"] <= 320 and b["y"] + b["height"] <= 200, (side, b)

                page.wait_for_selector("#btn-left:not([disabled])", timeout=15000)
                buttons_inside()
                for side in ("left", "right"):   # and both pictures are in the window, not scrolled away
                    b = page.locator(f"#img-{side}").bounding_box()
                    assert b["y"] >= 0 and b["y"] + b["height"] <= 200 and b["height"] >= 60, (side, b)
                assert page.evaluate("document.scrollingElement.scrollTop") == 0
                page.screenshot(path=str(ART / "rater-200pc.png"))
                page.click("#img-left")   # enlarged: the buttons stay reachable in the window
                page.wait_for_function("document.getElementById('main').classList.contains('zoom')")
                buttons_inside()
                page.click("#img-left")
                page.keyboard.press("CapsLock")
                page.keyboard.press("Shift+F")   # 'F' as with Caps Lock on
                page.wait_for_function("document.getElementById('progress').textContent.startsWith('Pair 2 of')")
                assert s.count() == 1 and s.answers(tok)[0]["chosen_side"] == "left"
                page.wait_for_selector("#btn-right:not([disabled])", timeout=15000)
                # the server goes down; the rater answers; the page keeps the answer and says so
                kill9(proc)
                page.click("#btn-right")
                page.wait_for_function("document.getElementById('notice').textContent.includes('kept in this page')", timeout=15000)
                assert page.evaluate("window.capeStudy.queued()") == 1
                page.screenshot(path=str(ART / "rater-offline.png"))
                proc, _ = start(tmp_path / "st", port)   # back on the same port
                page.wait_for_function("document.getElementById('progress').textContent.startsWith('Pair 3 of')", timeout=30000)
                assert page.inner_text("#notice") == "", "the notice goes once the server answers again"
                assert page.evaluate("window.capeStudy.queued()") == 0
                rows = Store(tmp_path / "st" / "study.sqlite").answers(tok)
                assert [r["chosen_side"] for r in rows] == ["left", "right"]
            finally:
                browser.close()
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)
