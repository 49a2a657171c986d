"""Headless Chromium for the browser tests (Debian's ``chromium`` driven by Python ``playwright``;
``npx playwright install`` cannot download browsers on the course's machines).

    with chromium_page() as page:
        page.goto(url)

A missing browser is a test failure in CI (``CI=true``), a skip elsewhere: the tests that need
it say so in their name (``test_browser_*``).
"""
from __future__ import annotations

import contextlib
import os
import shutil
import socket
import tempfile

import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--use-gl=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]


def require_browser():
    """Skip (or, in CI, fail) when Chromium or playwright is missing."""
    missing = []
    if not os.path.exists(CHROMIUM):
        missing.append("chromium (apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("playwright (pip install playwright)")
    if missing:
        msg = "browser test needs " + " and ".join(missing)
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def chromium_page(viewport=(1280, 900)):
    """A fresh headless Chromium (own profile folder) and one page; closed on exit."""
    require_browser()
    from playwright.sync_api import sync_playwright
    with tempfile.TemporaryDirectory(prefix="cape-chromium-") as profile, sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True, args=FLAGS,
                                                    viewport={"width": viewport[0], "height": viewport[1]})
        try:
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            yield page
        finally:
            ctx.close()
