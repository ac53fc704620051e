"""The review page in a real headless browser: Debian's Chromium driven by playwright against the app on
a real HTTP server (tests/review/conftest.py's `served`). Skipped without /usr/bin/chromium, failed
instead where OCCVLA_REQUIRE_BROWSER=1 (CI). One browser for the session; a fresh context (no cookies,
no cache) per test."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from occvla.data.annotated_cot import decisions_dir, read_decision

from .conftest import chromium_or_skip

pytestmark = pytest.mark.xdist_group("review")

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
EDITED_SCENE = "Scene: car 9 m ahead (moving)."


@pytest.fixture(scope="session")
def browser():
    executable = chromium_or_skip()
    from playwright.sync_api import sync_playwright

    # launch() gives the browser a fresh temporary profile (user-data dir), removed at close.
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS, headless=True)
        yield browser
        browser.close()


@pytest.fixture
def context(browser):
    context = browser.new_context(viewport={"width": 1400, "height": 950})
    context.set_default_timeout(15_000)
    yield context
    context.close()


def _edited(chain: str) -> str:
    return "\n".join([EDITED_SCENE, *chain.split("\n")[1:]])


def test_filter_open_edit_save_reload_and_reject(served, context, tmp_path):
    server, data = served
    page = context.new_page()
    page.goto(server.url + "/")
    assert page.inner_text("#filter-all") == "all (4)" and page.inner_text("#filter-flagged") == "flagged (2)"
    page.click("#filter-flagged")
    assert [r.get_attribute("data-token") for r in page.query_selector_all("tr.row")] == data.flagged()

    token = data.flagged()[0]
    page.click(f"a[href^='/frames/{token}']")
    assert page.inner_text("#token") == token
    assert "1 of 2 in “flagged”" in page.inner_text("header")
    assert "differs from the past action" in page.inner_text("#flags")
    assert page.inner_text("#gt-action") == data.records[token].meta_action.to_text()
    # All six views and the BEV arrived and decoded (the page's load event waits for its images;
    # the BEV is drawn on request and may still be decoding when the click's navigation commits).
    page.wait_for_load_state("load")
    page.wait_for_function("() => [...document.images].every(i => i.complete)")
    widths = page.eval_on_selector_all("img", "imgs => imgs.map(i => i.complete ? i.naturalWidth : 0)")
    assert len(widths) == 7 and min(widths) > 0, widths
    # README's picture of the page (docs/review_page.png) is this view: OCCVLA_SCREENSHOT_DIR=docs.
    shot = Path(os.environ.get("OCCVLA_SCREENSHOT_DIR") or tmp_path) / "review_page.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 10_000

    page.keyboard.press("e")
    assert page.evaluate("document.activeElement.id") == "chain"
    page.fill("#chain", _edited(data.records[token].cot.target))
    with page.expect_navigation():
        page.keyboard.press("Control+Enter")
    assert f"Saved frame {token}: edited, revision 1." in page.inner_text("#msg-ok")
    assert page.inner_text("#token") == data.flagged()[1]  # on to the next flagged frame

    page.goto(f"{server.url}/frames/{token}?filter=flagged")
    page.reload()
    assert page.input_value("#chain") == _edited(data.records[token].cot.target)
    assert page.inner_text("#decision").startswith("edited, revision 1")
    assert read_decision(decisions_dir(data.annotations), token).chain == _edited(data.records[token].cot.target)

    page.click("#next")
    rejected = data.flagged()[1]
    with page.expect_navigation():
        page.keyboard.press("r")
    assert f"Saved frame {rejected}: rejected, revision 1." in page.inner_text("#msg-ok")
    assert read_decision(decisions_dir(data.annotations), rejected).decision == "rejected"
    page.goto(server.url + "/frames?filter=decided")
    assert page.inner_text("#filter-decided") == "decided (2)"
    assert "rejected (rev 1)" in page.inner_text("table.frames")


def test_keyboard_navigation(served, context):
    server, data = served
    page = context.new_page()
    page.goto(f"{server.url}/frames/{data.tokens[0]}")
    for key, expected in (("j", 1), ("n", 2), ("j", 3), ("j", 3), ("k", 2), ("p", 1)):
        before = page.inner_text("#token")
        if before == data.tokens[expected]:  # at the end: the key does nothing
            page.keyboard.press(key)
            page.wait_for_timeout(200)
        else:
            with page.expect_navigation():
                page.keyboard.press(key)
        assert page.inner_text("#token") == data.tokens[expected], key
    assert "big" not in (page.get_attribute("#shortcuts", "class") or "")
    page.keyboard.press("?")
    assert "big" in page.get_attribute("#shortcuts", "class")
    # Keys typed into the chain are text, not shortcuts; Esc leaves the box, then keys act again.
    page.keyboard.press("e")
    page.keyboard.type(" jk")
    assert page.inner_text("#token") == data.tokens[1] and page.input_value("#chain").endswith(" jk")
    page.keyboard.press("Escape")
    with page.expect_navigation():
        page.keyboard.press("l")
    assert page.url.endswith("/frames?filter=all")
    assert read_decision(decisions_dir(data.annotations), data.tokens[1]) is None


def test_two_tabs_on_one_frame_the_second_save_is_refused(served, context):
    server, data = served
    token = data.tokens[0]
    first, second = context.new_page(), context.new_page()
    for page in (first, second):
        page.goto(f"{server.url}/frames/{token}")
    with first.expect_navigation():
        first.keyboard.press("a")
    assert "accepted, revision 1" in first.inner_text("#msg-ok")

    second.keyboard.press("e")
    second.fill("#chain", _edited(data.records[token].cot.target))
    with second.expect_navigation():
        second.click("#btn-edit")
    message = second.inner_text("#msg-error")
    assert "another tab or reviewer saved this frame first" in message and "Nothing was overwritten" in message
    assert second.input_value("#chain") == _edited(data.records[token].cot.target)  # the text is kept
    saved = read_decision(decisions_dir(data.annotations), token)
    assert (saved.decision, saved.revision) == ("accepted", 1)
    second.goto(f"{server.url}/frames/{token}")  # loading the frame again shows the other tab's decision
    assert second.inner_text("#decision").startswith("accepted, revision 1")
