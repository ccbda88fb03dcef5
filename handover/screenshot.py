"""``make pictures``: the README's pictures of the panel (docs/panel.png, docs/panel-390.png)
taken from a real ``handover demo --closed-loop``, not from a recording or a mocked page.

It runs the demo as ``make demo`` does (a child process, its output passed through to stderr),
reads the panel's URL and token from the line the demo prints, opens the page in Debian's
Chromium through Playwright (headless; it downloads no browser), waits until the first person's
trial is in Table I and the next person's handover is under way, and saves the page, at 1280 px
and at 390 px wide (``<out>-390.png``: the panel laid out for a phone). Then it
lets the demo end by itself (SIGINT, as Ctrl-C, if it does not in time).
``python -m handover.screenshot [OUT]``."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 1280, "height": 900}
NARROW = {"width": 390, "height": 844}
"""A phone held upright (390 px wide): the second picture, ``<out>-390.png``, of the same moment."""
PANEL_LINE = re.compile(r"panel: (http://\S+/)#token=(\w+)")


def _until(page, expression: str, timeout_s: float) -> bool:
    """Poll ``expression`` in the page (``page.evaluate``: the panel's CSP refuses the eval that
    ``wait_for_function`` needs) until it is true or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while not page.evaluate(expression):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def narrow_path(out: Path) -> Path:
    """Where the 390 px picture of ``out`` goes: ``panel.png`` -> ``panel-390.png``."""
    return out.with_name(f"{out.stem}-390{out.suffix}")


def take(out: Path, start_timeout_s: float = 180.0, trial_timeout_s: float = 90.0, finish_timeout_s: float = 90.0) -> Path:
    """Run the closed-loop demo, screenshot its panel right after the first trial, let the demo end."""
    from playwright.sync_api import sync_playwright

    handover = Path(sys.executable).with_name("handover")
    demo = subprocess.Popen([str(handover), "demo", "--closed-loop"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)
    found: list[tuple[str, str]] = []
    announced = threading.Event()

    def relay() -> None:
        for line in demo.stdout:
            sys.stderr.write(line)
            if not found and (m := PANEL_LINE.search(line)):
                found.append(m.groups())
                announced.set()
        announced.set()  # the demo ended

    threading.Thread(target=relay, daemon=True).start()
    try:
        if not announced.wait(start_timeout_s) or not found:
            raise RuntimeError("the demo printed no panel URL")
        url, token = found[0]
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(f"{url}#token={token}")
                if not _until(page, "document.getElementById('live').textContent === 'live'", 20):
                    raise RuntimeError("the page never went live")
                # the first person's trial finished (in Table I), then the next person's under way
                if not _until(page, "document.querySelectorAll('#trials tbody tr').length > 0", trial_timeout_s):
                    raise RuntimeError(f"no trial finished within {trial_timeout_s} s")
                _until(page, "document.getElementById('trial-now').textContent !== ''", 15)
                # the robot on its way to the second block (a still picture otherwise: the robot idle)
                _until(page, "document.getElementById('robot-mode').textContent === 'executing'", 15)
                time.sleep(0.5)
                page.evaluate("document.querySelector('details').open = true")  # the finished trial's row
                out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(out), full_page=True)
                page.set_viewport_size(NARROW)  # the same page, the same moment, laid out for a phone
                time.sleep(0.5)
                page.screenshot(path=str(narrow_path(out)), full_page=True)
            finally:
                browser.close()
        try:
            demo.wait(timeout=finish_timeout_s)  # the demo ends by itself after its persons, printing its tables
        except subprocess.TimeoutExpired:
            pass  # stopped below
    finally:
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGINT)  # as Ctrl-C: the demo stops its services
        try:
            demo.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(demo.pid, signal.SIGKILL)
            demo.wait()
    print(f"{out} ({out.stat().st_size // 1024} KB), {narrow_path(out)} ({narrow_path(out).stat().st_size // 1024} KB)")
    return out


if __name__ == "__main__":
    take(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/panel.png"))
