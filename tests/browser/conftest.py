"""The headless chromium every browser test module shares (one per module)."""

from __future__ import annotations

import pytest

from tests.browser.support import launch


@pytest.fixture(scope="module")
def browser():
    playwright_api = pytest.importorskip("playwright.sync_api")
    with playwright_api.sync_playwright() as playwright:
        chromium = launch(playwright)
        yield chromium
        chromium.close()
