"""The browser tests' own helpers can fail: ``console_errors`` sees a page's error, and raises when it
cannot read the log instead of answering "no errors"."""
from __future__ import annotations

import pytest

from browser_util import chromium, console_errors, missing_reason


class NoLogDriver:
    """A WebDriver whose session cannot hand out the browser log (e.g. started without loggingPrefs)."""

    def get_log(self, kind):
        raise KeyError(kind)


def test_console_errors_raises_when_it_cannot_read_the_log():
    with pytest.raises(RuntimeError, match=r"cannot read the browser's console log \(KeyError: 'browser'\)"):
        console_errors(NoLogDriver())


@pytest.mark.browser
@pytest.mark.skipif(missing_reason() is not None, reason=missing_reason() or "")
def test_console_errors_sees_a_page_that_throws():
    page = ("data:text/html,<title>t</title><script>console.error('helix-check-1');"
            "throw new Error('helix-check-2')</script>")
    with chromium(width=400, height=300) as d:
        d.get("data:text/html,<title>clean</title>")
        assert console_errors(d) == []
        d.get(page)
        errs = console_errors(d)
        assert any("helix-check-1" in e for e in errs) and any("helix-check-2" in e for e in errs), errs
        assert console_errors(d) == []              # since the last call: read once
