"""Render a report's index.html in headless Chromium and save a full-page screenshot, to look at
what a reviewer sees (issue "Expectations": an honest HTML report).

    python tests/conformance/html_screenshot.py reports/cpu-hopper [--out shot.png]

Needs Debian's chromium (``apt-get install chromium``); the page is opened from the file system,
with the flags that keep Chromium off the network.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("report", help="a report folder holding index.html")
    p.add_argument("--out", help="screenshot path (default: /tmp/<report>.png)")
    p.add_argument("--height", type=int, default=6000)
    a = p.parse_args()
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if not browser:
        print("chromium is not installed (apt-get install chromium)", file=sys.stderr)
        return 2
    page = (Path(a.report) / "index.html").resolve()
    out = Path(a.out or f"/tmp/{page.parent.name}.png").resolve()
    with tempfile.TemporaryDirectory() as profile:
        cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={profile}", f"--window-size=1400,{a.height}", f"--screenshot={out}", page.as_uri()]
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
