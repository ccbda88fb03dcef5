"""The page in a real browser: Debian's Chromium through Playwright, against a running system
(every service through the launcher, the bundled recording on a loop). It must see the live
status change, show the grasp and the services, press pause and see the operator stop.

The screenshot goes under pytest's ``tmp_path``, so a test run leaves the tracked files alone.
The README's picture (docs/panel.png) comes from the closed loop instead: ``make pictures`` runs
``python -m handover.screenshot``."""

from __future__ import annotations

import os
import shutil
import threading
import time
from pathlib import Path

import httpx
import pytest

from handover.launcher import Launcher
from handover.screenshot import ARGS, CHROMIUM  # the browser the README's pictures are taken with
from handover.shared.bus import wait_for
from handover.shared.settings import LauncherSettings, Settings
from handover.shared.topics import SERVICES
from tests.conftest import free_port_block

ROOT = Path(__file__).resolve().parents[1]
FEED = ROOT / "data" / "hold-pinch-side.mcap"
TOKEN = "browser-token"


@pytest.fixture
def running_system(cell, monkeypatch):
    http_port = free_port_block(1)
    # heartbeats every 0.37 s: the feed's frame comes from camera_replay's heartbeat, and a 1 s
    # recording looped and sampled every 1 s (the default) can show the same frame for ever
    for k, v in {"HANDOVER_HEARTBEAT_S": "0.37",
                 "HANDOVER_REPLAY__FILE": str(FEED), "HANDOVER_REPLAY__LOOP": "true", "HANDOVER_REPLAY__START_DELAY_S": "1.0",
                 "HANDOVER_PANEL__TOKEN": TOKEN, "HANDOVER_PANEL__PORT": str(http_port), "HANDOVER_TELEMETRY__SINK": "off"}.items():
        monkeypatch.setenv(k, v)
    launcher = Launcher(Settings(cell=cell, launcher=LauncherSettings(base_port=free_port_block(len(SERVICES)))))
    stop = threading.Event()
    runner = threading.Thread(target=launcher.run, args=(stop,), daemon=True)
    runner.start()
    base = f"http://127.0.0.1:{http_port}"

    def ready() -> bool:
        try:
            return httpx.get(base + "/readyz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        assert wait_for(ready, 90, 0.3), "the system never became ready"
        yield base
    finally:
        stop.set()
        runner.join(timeout=20)


def _wait_js(page, expression: str, timeout_s: float = 10.0) -> None:
    """Poll ``expression`` in the page until it is true. Not ``page.wait_for_function``: that
    evaluates strings inside the page, which the panel's Content-Security-Policy (no
    'unsafe-eval') refuses, as it should; ``page.evaluate`` comes from the browser's side."""
    deadline = time.monotonic() + timeout_s
    while not page.evaluate(expression):
        assert time.monotonic() < deadline, f"still false after {timeout_s} s: {expression}"
        time.sleep(0.05)


def test_page_shows_the_live_system_and_pause_stops_the_operator(running_system, tmp_path):
    from playwright.sync_api import expect, sync_playwright

    assert shutil.which(CHROMIUM), f"{CHROMIUM} is missing: `make system-deps` installs Debian's chromium"
    base = running_system
    shot = tmp_path / "panel.png"
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1440, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{base}/#token={TOKEN}")
            expect(page.locator("#live")).to_have_text("live", timeout=15_000)

            # live: the version moves and the feed's frame moves, without a reload
            _wait_js(page, "document.body.dataset.version !== undefined")
            v0 = int(page.evaluate("document.body.dataset.version"))
            feed0 = page.locator("#feed").inner_text()
            _wait_js(page, f"Number(document.body.dataset.version) > {v0 + 5}")
            _wait_js(page, f"document.getElementById('feed').innerText !== {feed0!r}")
            expect(page.locator("#feed")).to_contain_text("feed: playing", timeout=15_000)

            # health: every service alive
            for name in SERVICES:
                expect(page.locator(f'#services tr[data-service="{name}"] td').nth(1)).to_have_text("yes", timeout=20_000)
            # the grasp: a class and seven bars, the top one the recorded pinch-side
            expect(page.locator("#probs .bar")).to_have_count(7, timeout=15_000)
            expect(page.locator("#grasp-class")).to_have_text("pinch-side", timeout=15_000)
            # the executive and the robot are shown
            expect(page.locator("#operator")).not_to_have_text("no tasker", timeout=15_000)
            expect(page.locator("#robot-mode")).not_to_have_text("no robot", timeout=15_000)
            expect(page.locator("#table tbody tr")).to_have_count(3)
            expect(page.locator("#timeline div").first).to_be_visible(timeout=10_000)
            time.sleep(1.0)  # a few more timeline entries and bars for the picture
            page.screenshot(path=str(shot), full_page=True)

            # pause: the request is accepted and the executive's operator stops
            page.locator('button[data-action="pause"]').click()
            expect(page.locator("#control-result")).to_contain_text("pause: sent", timeout=5_000)
            expect(page.locator("#operator")).to_contain_text("paused", timeout=5_000)
            status = httpx.get(base + "/api/status").json()
            assert status["tasker"]["paused"] is True and status["tasker"]["operator"] == "paused"
            page.locator('button[data-action="resume"]').click()
            expect(page.locator("#operator")).not_to_contain_text("paused", timeout=5_000)

            # without the token the page is refused, and says so
            page.locator("#token").fill("wrong")
            page.locator('button[data-action="stop"]').click()
            expect(page.locator("#control-result")).to_contain_text("refused (401)", timeout=5_000)
            # ...but the E-STOP needs no token: it reaches the robot, which latches
            page.locator('button[data-action="estop"]').click()
            expect(page.locator("#control-result")).to_contain_text("estop: sent", timeout=5_000)
            expect(page.locator("#robot-mode")).to_contain_text("estopped", timeout=5_000)
            assert errors == [], errors
        finally:
            browser.close()
    assert shot.stat().st_size > 20_000
    assert os.path.getmtime(shot) > time.time() - 300
