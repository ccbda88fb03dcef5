"""axe-core in Debian's Chromium against the live panel (issue 16): every WCAG 2.0, 2.1 and 2.2
A and AA rule and axe's best practices, at 1280 px and on a 390 px phone: no violation and
nothing left for review ("incomplete"); ``/docs`` too, every section open.

axe-core comes from the ``axe-playwright-python`` wheel (the dev extra), which bundles its
``axe.min.js``; nothing is fetched. The script is evaluated from the browser's side
(``page.evaluate``), as the package's own ``Axe.run`` does: the panel's Content-Security-Policy
would refuse a ``<script>`` tag added to the page. The page is the one ``tests/test_browser.py``
drives: the whole system through the launcher, the bundled recording on a loop, the page loaded
with the token as an operator opens it and awaited until its live data is in.

A table wider than the phone scrolls inside its own box (and a long list, an example), and axe
cannot tell the contrast of a text its box cuts ("partially obscured") and skips one scrolled
out of it: so colour contrast is checked again with every box scrolled on by half its width and
height at a time, to its end, and every text axe could not judge in one position must be judged
in another."""

from __future__ import annotations

import shutil

from tests.test_browser import ARGS, CHROMIUM, TOKEN, running_system  # noqa: F401  (the fixture)
from tests.test_panel_browser import _wait_live

VIEWPORTS = {"desktop": {"width": 1280, "height": 900}, "phone": {"width": 390, "height": 844}}
TAGS = ["wcag2a", "wcag2aa", "wcag21a", "wcag21aa", "wcag22a", "wcag22aa", "best-practice"]
OPTIONS = {"runOnly": {"type": "tag", "values": TAGS}, "resultTypes": ["violations", "incomplete"]}
# every box that scrolls (the page itself aside), scrolled on by k half-screenfuls (a text as
# wide as half its box is whole in one of them); how many the longest box takes
SCROLLERS = """[...document.querySelectorAll("body *")].filter((e) => { const s = getComputedStyle(e);
  return (/auto|scroll/.test(s.overflowX) && e.scrollWidth > e.clientWidth) || (/auto|scroll/.test(s.overflowY) && e.scrollHeight > e.clientHeight); })"""
SCROLL_TO = f"""(k) => {{ for (const e of {SCROLLERS}) {{ e.scrollLeft = k * e.clientWidth / 2; e.scrollTop = k * e.clientHeight / 2; }} }}"""
SCREENFULS = f"""() => Math.max(1, ...{SCROLLERS}.map((e) =>
  Math.ceil(2 * Math.max(e.scrollWidth / e.clientWidth, e.scrollHeight / e.clientHeight)) - 1))"""


# The page's event streams, kept where the test can close them: the page re-renders its tables
# and lists on every status patch (several a second), and a node replaced while axe reads it
# cannot be judged (axe names it ":root"), so the stream is closed once the live data is in and
# the page holds still, live, while axe looks. (An init script: the CSP does not apply to it.)
KEEP_STREAMS = """(() => { const Base = window.EventSource; window.__streams = [];
  window.EventSource = class extends Base { constructor(...a) { super(...a); window.__streams.push(this); } }; })()"""
HOLD_STILL = "() => { window.__streams.forEach((s) => s.close()); return window.__streams.length; }"


def _axe(page, options: dict = OPTIONS, boxes: bool = False) -> dict:
    """axe.run over the whole document, or over only the boxes that scroll."""
    from axe_playwright_python.base import AXE_SCRIPT

    if not page.evaluate("typeof window.axe === 'object'"):
        page.evaluate(AXE_SCRIPT)
    context = f"{{ include: {SCROLLERS} }}" if boxes else "document"
    results = page.evaluate(f"(options) => axe.run({context}, options)", options)
    assert results["testEngine"]["name"] == "axe-core", results["testEngine"]
    return results


def _nodes(rules: list[dict]) -> dict[tuple[str, str], str]:
    return {(r["id"], " ".join(map(str, n["target"]))): "; ".join(c["message"] for c in n["any"] + n["all"] + n["none"]) + f" ({n['html'][:80]})"
            for r in rules for n in r["nodes"]}


def _check(page, where: str) -> list[str]:
    """The page's violations, and what axe left for review that no scroll position settles, one
    line each: every rule with the boxes at their start, then colour contrast again with each
    box scrolled on by half a screenful at a time (axe cannot judge text scrolled out of its box)."""
    page.evaluate(SCROLL_TO, 0)
    runs = [_axe(page)]
    for k in range(1, page.evaluate(SCREENFULS)):
        page.evaluate(SCROLL_TO, k)
        runs.append(_axe(page, {**OPTIONS, "runOnly": {"type": "rule", "values": ["color-contrast"]}}, boxes=True))
    page.evaluate(SCROLL_TO, 0)
    lines, seen = [], set()
    for k, res in enumerate(runs):
        for v in res["violations"]:
            nodes = {key: why for key, why in _nodes([v]).items() if key not in seen}  # each node once
            if nodes:
                lines.append(f"{where} (scrolled {k}/2): {v['id']} ({v['impact']}, {len(nodes)} nodes): {v['help']}")
                lines += [f"    {target}: {why}" for (_, target), why in nodes.items()]
                seen |= nodes.keys()
    review = _nodes(runs[0]["incomplete"])
    for res in runs[1:]:
        later = _nodes(res["incomplete"])
        review = {key: why for key, why in review.items() if key[0] != "color-contrast" or key in later}
    lines += [f"{where}: {rule} needs review at {target}: {why}" for (rule, target), why in sorted(review.items())]
    return lines


def test_axe_finds_no_violation_on_the_live_panel(running_system):
    """The live page (services, grasp bars, timeline, Table I and the finished trials opened, a
    refused control's message shown) and /docs at each width: axe-core reports nothing."""
    from playwright.sync_api import expect, sync_playwright

    assert shutil.which(CHROMIUM), f"{CHROMIUM} is missing: `make system-deps` installs Debian's chromium"
    found: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            for name, viewport in VIEWPORTS.items():
                page = browser.new_page(viewport=viewport)
                page.add_init_script(script=KEEP_STREAMS)
                page.goto(f"{running_system}/#token={TOKEN}")
                _wait_live(page)
                expect(page.locator("#services td.yes").first).to_be_visible(timeout=20_000)
                page.locator("details summary").first.click()  # the finished trials too
                # a control's answer in the status line: a refused one, which changes nothing
                page.locator("#token").fill("wrong")
                page.locator('button[data-action="stop"]').click()
                expect(page.locator("#control-result")).to_contain_text("refused (401)", timeout=5_000)
                page.locator("#token").fill(TOKEN)
                page.locator("h1").click()  # nothing focused, as a reader sees it
                assert page.evaluate(HOLD_STILL) == 1
                page.wait_for_timeout(200)  # an event already on its way is rendered, then nothing
                found += _check(page, f"panel, {name}")

                page.goto(f"{running_system}/docs")
                expect(page.locator(".op").first).to_be_visible(timeout=10_000)
                page.evaluate("() => document.querySelectorAll('details').forEach((d) => { d.open = true; })")
                found += _check(page, f"/docs, {name}")
                page.close()
        finally:
            browser.close()
    assert not found, "axe-core:\n" + "\n".join(found)
