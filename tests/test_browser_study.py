"""Chapter 07 in a real browser: a rater opens the page, answers a few pairs, reloads and
continues; every answer is in the database exactly once, with response times and sides."""
from __future__ import annotations

import pytest

from _browser import chromium_page, free_port, require_browser
from _study_fixtures import small_study
from _study_server import server

pytestmark = [pytest.mark.browser]


def test_browser_rater_answers_reloads_and_continues(tmp_path):
    require_browser()
    s = small_study(tmp_path / "st", n_pairs=5, raters_per_pair=1, tokens=["browser-rater-01"], practice=1, catch=1)
    tok = s.tokens()[0]
    order = s.plan().raters[tok]
    with server(tmp_path / "st", free_port()) as url, chromium_page() as page:
        page.goto(f"{url}/r/{tok}")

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
            page.wait_for_function("document.getElementById('progress').textContent.startsWith('Pair 1 of')")
            page.wait_for_selector("#btn-left:not([disabled])", timeout=15000)
        # zoom: twice the size on the page, with the render's own size said
        h0 = a.evaluate("document.getElementById('img-left').getBoundingClientRect().height")
        a.click("#img-left")
        a.wait_for_function(f"document.getElementById('img-left').getBoundingClientRect().height >= {1.9 * h0}")
        assert "60×90 px render" in a.inner_text("#cap-left") and "enlarged" in a.inner_text("#cap-left")
        assert "60×90 px" in a.inner_text("#resnote")
        a.screenshot(path=str(tmp_path / "rater-zoomed.png"))
        a.click("#img-left")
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
