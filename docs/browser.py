"""The HTML report in a real browser (headless Chromium): what a page shows when it loads, and its screenshot.

``check_page`` loads a copy of the page with a probe script in its head and reads, from the DOM Chromium dumps
after the load: every image's natural width (0: it did not load), the errors the page raised or logged, the
first table's header and the heading before it. ``screenshot`` takes the first screen at a given size. Both run
Debian's ``chromium`` (``.ci/run`` installs it when missing); nothing beyond the browser is needed.

    python docs/browser.py runs/2x2/report/report.html docs/report-first-screen.png   # the README's picture
"""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PROBE = """<script>
window.__errors = [];
window.addEventListener("error", function (e) {
  window.__errors.push(e.message || ("failed to load " + (e.target && (e.target.src || "").slice(0, 80))));
}, true);
var logged = console.error;
console.error = function () {
  window.__errors.push(Array.from(arguments).join(" "));
  logged.apply(console, arguments);
};
window.addEventListener("load", function () {
  var table = document.querySelector("table");
  var before = table;
  while (before && !/^H[1-3]$/.test(before.tagName)) { before = before.previousElementSibling; }
  document.documentElement.setAttribute("data-check", JSON.stringify({
    images: Array.from(document.images).map(function (i) { return {alt: i.alt, width: i.naturalWidth}; }),
    errors: window.__errors,
    first_table_header: table ? Array.from(table.rows[0].cells).map(function (c) { return c.textContent; }) : null,
    first_table_heading: before ? before.textContent : null}));
});
</script>"""


def chromium() -> str | None:
    """The Chromium binary on PATH, or None."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _run(args: list[str], timeout: int = 120) -> subprocess.CompletedProcess:
    binary = chromium()
    if binary is None:
        raise FileNotFoundError("no chromium on PATH (Debian: apt-get install chromium)")
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run([binary, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                               f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0", *args],
                              capture_output=True, text=True, timeout=timeout)


def check_page(page: str | Path) -> dict:
    """What the page shows once loaded: ``images`` (alt, natural width), ``errors`` (raised or logged by the
    page, and console errors Chromium reports), ``first_table_header`` and ``first_table_heading``."""
    page = Path(page).resolve()
    text = page.read_text()
    probed = text.replace("<head>", "<head>" + PROBE, 1) if "<head>" in text else PROBE + text
    # The copy sits beside the page, so the page's relative links resolve as they would.
    copy = page.with_name(f".{page.stem}.probe.html")
    copy.write_text(probed)
    try:
        done = _run(["--virtual-time-budget=10000", "--dump-dom", copy.as_uri()])
    finally:
        copy.unlink(missing_ok=True)
    found = re.search(r'data-check="([^"]*)"', done.stdout)
    if found is None:
        raise RuntimeError(f"{page}: the page's probe never ran (chromium exited {done.returncode}): "
                           f"{done.stderr[-2000:]}")
    result = json.loads(html.unescape(found.group(1)))
    result["errors"] += [line for line in done.stderr.splitlines() if "CONSOLE" in line and "error" in line.lower()]
    return result


def screenshot(page: str | Path, out: str | Path, width: int = 1400, height: int = 900) -> Path:
    """The page's first screen at ``width`` x ``height`` pixels as a PNG."""
    out = Path(out).resolve()
    done = _run([f"--window-size={width},{height}", f"--screenshot={out}", Path(page).resolve().as_uri()])
    if done.returncode or not out.is_file():
        raise RuntimeError(f"chromium could not take {out}: {done.stderr[-2000:]}")
    return out


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python docs/browser.py REPORT.html OUT.png")
    print(json.dumps(check_page(sys.argv[1]), indent=2))
    print(screenshot(sys.argv[1], sys.argv[2]))
