"""A blank page in the browser tests' headless Chromium with the page's own scripts added, for testing them alone."""

import contextlib

from playwright import sync_api as playwright

from test_preview_browser import CHROMIUM, FLAGS


@contextlib.contextmanager
def page_with_script(tmp_path, script: str):
    """Yields ``(page, errors)``: a blank page with ``script`` added, and the list its uncaught errors go to."""
    with playwright.sync_playwright() as p:
        context = p.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=CHROMIUM,
                                                       args=FLAGS, headless=True)
        try:
            page = context.new_page()
            errors = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.set_content("<html><body></body></html>")
            page.add_script_tag(content=script)
            yield page, errors
        finally:
            context.close()
