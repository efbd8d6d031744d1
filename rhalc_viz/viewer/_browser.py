"""Headless Debian Chromium through Playwright, for the browser tests and the README screenshot.

Never downloads a browser: it drives /usr/bin/chromium (`apt-get install chromium`).
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path
from typing import Iterator

CHROMIUM = Path(os.environ.get("RHALC_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
)


@contextlib.contextmanager
def open_page(url: str, width: int = 1400, height: int = 900, timeout_s: float = 60.0) -> Iterator:
    """A Playwright page at `url` with viser's panel loaded (the gamma input is on it).

    The page gets a `console` list of its console messages and page errors, and
    `first_frame_s`, the seconds from navigation until the panel showed.
    """
    from playwright.sync_api import sync_playwright

    if not CHROMIUM.exists():
        raise FileNotFoundError(f"{CHROMIUM} not found; install Debian's chromium (apt-get install chromium)")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=list(CHROMIUM_ARGS))
        try:
            context = browser.new_context(viewport={"width": width, "height": height}, accept_downloads=True)
            page = context.new_page()
            page.console = []
            page.on("console", lambda m: page.console.append(f"{m.type}: {m.text}"))
            page.on("pageerror", lambda e: page.console.append(f"pageerror: {e}"))
            t0 = time.perf_counter()
            page.goto(url, timeout=timeout_s * 1e3)
            page.get_by_label("gamma", exact=True).wait_for(timeout=timeout_s * 1e3)
            page.locator("canvas").first.wait_for(timeout=timeout_s * 1e3)
            page.first_frame_s = time.perf_counter() - t0
            yield page
        finally:
            browser.close()


def close_notifications(page, timeout_s: float = 2.0) -> None:
    """Close viser's toasts (e.g. "Software WebGL rendering detected") before a screenshot, and wait
    (up to `timeout_s`) until they have slid out of the picture."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    page.evaluate("""() => document.querySelectorAll('.mantine-Notification-closeButton')
                                   .forEach((b) => b.click())""")
    with contextlib.suppress(PlaywrightTimeout):  # a toast still there after the wait is only cosmetic
        page.wait_for_function("() => !document.querySelector('.mantine-Notification-root')",
                               timeout=timeout_s * 1e3)
