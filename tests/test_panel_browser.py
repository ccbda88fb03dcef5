"""The panel page in Debian's Chromium (Playwright), against the running system of
``tests/test_browser.py``: it fits a phone, its text meets WCAG AA contrast and every region
that scrolls can take the keyboard's focus, and ``/docs`` renders the API with the network cut.

axe-core itself runs in ``tests/test_panel_axe.py``; the two checks it reported in issue 16 are
also computed here in the page, independently of it: the contrast ratio of every text element
(WCAG 2.x relative luminance, against the background it actually sits on, found by walking up
the ancestors and blending their colours) and, for every element that scrolls (overflow auto or
scroll and more content than box), whether it is focusable and named."""

from __future__ import annotations

import shutil
import time
from urllib.parse import urlsplit

import httpx
import pytest

from tests.test_browser import ARGS, CHROMIUM, TOKEN, _wait_js, running_system  # noqa: F401  (the fixture)

PHONE = {"width": 390, "height": 844}
DESKTOP = {"width": 1440, "height": 1000}

CONTRAST_JS = """() => {
  const parse = (c) => { const m = c.match(/rgba?\\(([^)]+)\\)/); if (!m) return null;
    const p = m[1].split(/[ ,\\/]+/).filter(Boolean).map(Number); return [p[0], p[1], p[2], p.length > 3 ? p[3] : 1]; };
  const over = (top, under) => { const a = top[3]; return [0, 1, 2].map((i) => top[i] * a + under[i] * (1 - a)).concat(1); };
  const lum = (c) => { const [r, g, b] = c.slice(0, 3).map((v) => { v /= 255; return v <= 0.03928 ? v / 12.92 : ((v + 0.055) / 1.055) ** 2.4; });
    return 0.2126 * r + 0.7152 * g + 0.0722 * b; };
  // the colour behind an element: its own background and its ancestors', blended down to white
  const background = (e) => { const layers = [];
    for (let n = e; n; n = n.parentElement) { const c = parse(getComputedStyle(n).backgroundColor); if (c && c[3] > 0) { layers.push(c); if (c[3] >= 1) break; } }
    return layers.reverse().reduce((acc, c) => over(c, acc), [255, 255, 255, 1]); };
  const out = [];
  for (const e of document.querySelectorAll("body *")) {
    const text = [...e.childNodes].filter((n) => n.nodeType === 3).map((n) => n.textContent).join("").trim();
    if (!text) continue;
    const s = getComputedStyle(e), box = e.getBoundingClientRect();
    if (s.visibility !== "visible" || box.width === 0 || box.height === 0 || e.closest("[hidden], details:not([open]) > :not(summary)")) continue;
    const bg = background(e), fg = over(parse(s.color), bg);
    const [a, b] = [lum(fg), lum(bg)].sort((x, y) => y - x);
    const ratio = (a + 0.05) / (b + 0.05), size = parseFloat(s.fontSize), weight = Number(s.fontWeight) || 400;
    const large = size >= 24 || (size >= 18.66 && weight >= 700);  // WCAG "large text": 3:1 is enough
    out.push({ text: text.slice(0, 40), id: e.id, cls: e.className, ratio: Math.round(ratio * 100) / 100, need: large ? 3 : 4.5,
               color: s.color, background: `rgb(${bg.slice(0, 3).map(Math.round).join(", ")})` });
  }
  return out;
}"""

SCROLLERS_JS = """() => [...document.querySelectorAll("*")].filter((e) => {
    const s = getComputedStyle(e);
    const x = /auto|scroll/.test(s.overflowX) && e.scrollWidth > e.clientWidth;
    const y = /auto|scroll/.test(s.overflowY) && e.scrollHeight > e.clientHeight;
    return (x || y) && e !== document.scrollingElement;
  }).map((e) => ({ tag: e.tagName, id: e.id, cls: e.className, tabindex: e.tabIndex,
                   focusable: (e.focus(), document.activeElement === e),
                   name: e.getAttribute("aria-label") || e.getAttribute("aria-labelledby") || "" }))"""


def _open(pw, base: str, viewport: dict):
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
    page = browser.new_page(viewport=viewport)
    page.goto(f"{base}/#token={TOKEN}")
    return browser, page


def _wait_live(page) -> None:
    from playwright.sync_api import expect

    expect(page.locator("#live")).to_have_text("live", timeout=15_000)
    expect(page.locator("#services tbody tr").first).to_be_visible(timeout=15_000)
    expect(page.locator("#probs .bar")).to_have_count(7, timeout=15_000)
    expect(page.locator("#timeline-list li").first).to_be_attached(timeout=15_000)


def test_the_page_fits_a_phone(running_system):
    """At 390 px nothing is wider than the screen: the token field and the services table are on it."""
    from playwright.sync_api import sync_playwright

    assert shutil.which(CHROMIUM), f"{CHROMIUM} is missing"
    with sync_playwright() as pw:
        browser, page = _open(pw, running_system, PHONE)
        try:
            _wait_live(page)
            width = page.evaluate("document.documentElement.scrollWidth")
            assert width <= PHONE["width"], f"the page lays out {width} px wide on a {PHONE['width']} px screen"
            for sel in ("#token", "#services", 'button[data-action="estop"]'):
                loc = page.locator(sel)
                assert loc.is_visible(), sel
                box = loc.bounding_box()
                assert box["x"] >= 0 and box["width"] > 0, (sel, box)
            token = page.locator("#token").bounding_box()
            assert token["x"] + token["width"] <= PHONE["width"], token  # the whole field, not cut off
            card = page.locator("#services").locator("xpath=ancestor::section").bounding_box()
            assert card["x"] + card["width"] <= PHONE["width"], card
            # the table itself may be wider than a phone: then it scrolls inside its own box
            wrapper = page.locator("#services").locator("xpath=..")
            assert wrapper.evaluate("e => getComputedStyle(e).overflowX") in ("auto", "scroll")
            page.locator("#token").fill("typed")
            assert page.locator("#token").input_value() == "typed"
        finally:
            browser.close()


@pytest.mark.parametrize("viewport", [DESKTOP, PHONE], ids=["desktop", "phone"])
def test_text_contrast_and_scrollable_regions_take_focus(running_system, viewport):
    """WCAG AA (4.5:1, 3:1 for large text) for every visible text, as axe's color-contrast rule;
    every region that scrolls is focusable and named, as axe's scrollable-region-focusable."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser, page = _open(pw, running_system, viewport)
        try:
            _wait_live(page)
            page.locator("details summary").first.click()  # the finished trials too
            texts = page.evaluate(CONTRAST_JS)
            assert len(texts) > 40, texts  # the live page, not an empty one
            assert any(t["cls"] == "yes" for t in texts) and any(t["id"] == "live" for t in texts), texts
            low = [t for t in texts if t["ratio"] < t["need"]]
            scrollers = page.evaluate(SCROLLERS_JS)
            if viewport is PHONE:  # the tables are wider than a phone: they scroll in their boxes, so the check bites
                assert any(s["cls"] == "scroll" for s in scrollers), scrollers
            unreachable = [s for s in scrollers if not (s["focusable"] and s["tabindex"] >= 0 and s["name"])]
            assert (low, unreachable) == ([], []), (low, unreachable)
        finally:
            browser.close()


def test_docs_render_without_the_network(running_system):
    """/docs lists every operation of /openapi.json with every request off this machine refused."""
    from playwright.sync_api import expect, sync_playwright

    base = running_system
    doc = httpx.get(base + "/openapi.json").json()
    ops = [(p, m) for p, item in doc["paths"].items() for m in item]
    refused: list[str] = []

    def local_only(route):
        if urlsplit(route.request.url).hostname in ("127.0.0.1", "localhost"):
            return route.continue_()
        refused.append(route.request.url)
        return route.abort()

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport=DESKTOP)
            problems: list[str] = []
            page.on("pageerror", lambda e: problems.append(str(e)))
            page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
            page.route("**/*", local_only)
            page.goto(f"{base}/docs")
            estop = page.locator('.op[data-path="/api/estop"][data-method="post"]')
            expect(estop).to_be_visible(timeout=10_000)
            expect(page.locator(".op")).to_have_count(len(ops))
            for path, method in ops:
                expect(page.locator(f'.op[data-path="{path}"][data-method="{method}"]')).to_contain_text(doc["paths"][path][method]["summary"])
            estop.locator("summary").click()
            expect(estop).to_contain_text("503")  # its responses, opened
            control = page.locator('.op[data-path="/api/control"][data-method="post"]')
            control.locator("summary").click()
            expect(control).to_contain_text("Bearer")
            expect(control.locator("pre").first).to_contain_text('"action"')  # the request examples
            expect(page.locator("#schema-RobotCommand")).to_be_attached()
            time.sleep(0.3)
            assert refused == [] and problems == [], (refused, problems)
        finally:
            browser.close()
    r = httpx.get(base + "/docs")
    assert "cdn" not in r.headers["content-security-policy"] and "unsafe-inline" not in r.headers["content-security-policy"]
    assert httpx.get(base + "/redoc", follow_redirects=True).url.path == "/docs"
