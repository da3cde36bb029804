"""Helpers of the tests that read HTML pages: headless Chromium (Debian's package) and a parser
of every ``<table>`` (its attributes, header row and body rows as cell texts)."""

from __future__ import annotations

import shutil
import subprocess
from html.parser import HTMLParser

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed "
                                    "(apt-get install -y chromium; CI installs it)")  # fmt: skip


def chromium(tmp_path, *args) -> subprocess.CompletedProcess:
    profile = tmp_path / "profile"
    profile.mkdir(exist_ok=True)
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
           *args]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=90)


class HtmlTables(HTMLParser):
    """``tables[id] = {"attrs", "head", "rows"}`` (the first row is the head) and the body's
    attributes, from a page or a Chromium ``--dump-dom``."""

    def __init__(self):
        super().__init__()
        self.tables, self.body, self._cell, self._row = {}, {}, None, None
        self._cur = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "body":
            self.body = a
        elif tag == "table":
            self._cur = a.get("id")
            self.tables[self._cur] = {"attrs": a, "head": [], "rows": []}
        elif tag == "tr" and self._cur is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = ""

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append(self._cell.strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            t = self.tables[self._cur]
            if t["head"]:
                t["rows"].append(self._row)
            else:
                t["head"] = self._row
            self._row = None
        elif tag == "table":
            self._cur = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data
