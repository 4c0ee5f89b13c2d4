"""Open every page of the built docs site in headless Chromium at a given width and list what does
not fit (:func:`problems`): code that scrolls sideways, commands or CLI help that wrap, inline code
broken across lines; with a full-page screenshot of each page to look at (issue 42, item 3).

    mkdocs build -d /tmp/site
    python tests/conformance/docs_fit.py /tmp/site [--width 1400] [--shots /tmp/shots]

Needs Debian's chromium (``apt-get install chromium``) and the ``websockets`` package; Chromium
is driven over its DevTools protocol, from the file system, with the flags that keep it off the
network. Prints one line per page, then each problem; exits 1 when there is one.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import websockets

#: What the page's content holds that may not fit: each code block (its language, its longest line
#: in characters, and whether a line wraps: more rendered lines than text lines), each table
#: (whether it is wider than its box, so that it scrolls) and each word of inline code broken
#: across lines.
PROBE = r"""
(() => {
  const main = document.querySelector('.md-content') || document.body;
  const blocks = [], tables = [], broken = [];
  for (const el of main.querySelectorAll('pre > code')) {
    const lines = el.innerText.replace(/\n$/, '').split('\n');
    const st = getComputedStyle(el);
    const inner = el.clientHeight - parseFloat(st.paddingTop) - parseFloat(st.paddingBottom);
    const shown = Math.round(inner / parseFloat(st.lineHeight));
    const lang = ((el.closest('[class*="language-"]') || {}).className || '').match(/language-(\S+)/);
    const longest = lines.reduce((a, b) => a.length >= b.length ? a : b, '');
    blocks.push({lang: lang ? lang[1] : 'text', longest: longest.length, wraps: shown > lines.length,
                 scrolls: el.scrollWidth > el.clientWidth + 1, line: longest.slice(0, 90)});
  }
  for (const el of main.querySelectorAll('table')) {
    const box = el.closest('.md-typeset__scrollwrap') || el.parentElement;
    tables.push({scrolls: el.scrollWidth > box.clientWidth + 1,
                 head: (el.querySelector('th') || {}).innerText || ''});
  }
  // a word of inline code split over two lines (between spaces, code breaks like a sentence)
  for (const el of main.querySelectorAll('code')) {
    if (el.closest('pre')) continue;
    const text = el.textContent, range = document.createRange();
    const walker = document.createTreeWalker(el, NodeFilter.SHOW_TEXT);
    const at = [];  // [text node, offset] of every character
    for (let n = walker.nextNode(); n; n = walker.nextNode())
      for (let i = 0; i < n.length; i++) at.push([n, i]);
    for (const m of text.matchAll(/\S+/g)) {
      const [n0, i0] = at[m.index], [n1, i1] = at[m.index + m[0].length - 1];
      range.setStart(n0, i0); range.setEnd(n1, i1 + 1);
      const tops = new Set([...range.getClientRects()].filter(r => r.width > 0).map(r => Math.round(r.bottom)));
      if (tops.size > 1) broken.push(m[0].slice(0, 90));
    }
  }
  return JSON.stringify({height: document.documentElement.scrollHeight, blocks: blocks, tables: tables,
                         broken: broken});
})()
"""

#: Shell languages: a command is broken with a backslash, never wrapped.
COMMANDS = ("bash", "console", "sh", "shell")


def problems(info: dict, width: int) -> list[str]:
    """What does not fit on one page: a code block that scrolls sideways; a command that wraps; a
    block that wraps although its lines are within the CLI reference's ``width`` columns (the
    column no longer holds them); a word of inline code broken across lines. Printed output longer than
    ``width`` wraps by design (docs/stylesheets/extra.css) and tables may scroll in their box."""
    out = []
    for b in info["blocks"]:
        if b["scrolls"]:
            out.append(f"code block scrolls sideways: {b['line']!r}")
        elif b["wraps"] and (b["lang"] in COMMANDS or b["longest"] <= width):
            out.append(f"{b['lang']} block wraps ({b['longest']} columns): {b['line']!r}")
    out += [f"a word of inline code broken across lines: {c!r}" for c in info["broken"]]
    return out


async def _probe(ws_url: str, pages: list[Path], width: int, shots: Path | None) -> list[dict]:
    results = []
    async with websockets.connect(ws_url, max_size=2**28) as ws:
        n = 0

        async def call(method, **params):
            nonlocal n
            n += 1
            await ws.send(json.dumps({"id": n, "method": method, "params": params}))
            while True:
                msg = json.loads(await ws.recv())
                if msg.get("id") == n:
                    if "error" in msg:
                        raise RuntimeError(f"{method}: {msg['error']}")
                    return msg.get("result", {})

        await call("Page.enable")
        await call("Emulation.setDeviceMetricsOverride", width=width, height=1000, deviceScaleFactor=1, mobile=False)
        for page in pages:
            await call("Page.navigate", url=page.as_uri())
            await asyncio.sleep(1.5)  # the theme's scripts lay out the page
            got = await call("Runtime.evaluate", expression=PROBE, returnByValue=True)
            info = json.loads(got["result"]["value"])
            info["page"] = str(page)
            if shots is not None:
                shot = await call("Page.captureScreenshot", format="png", captureBeyondViewport=True,
                                  clip={"x": 0, "y": 0, "width": width, "height": min(info["height"], 16000),
                                        "scale": 1})
                name = str(page.parent.relative_to(pages[0].parent)).replace("/", "_").strip(".") or "index"
                (shots / f"{name}.png").write_bytes(base64.b64decode(shot["data"]))
            results.append(info)
    return results


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("site", help="a built site (mkdocs build -d SITE)")
    p.add_argument("--width", type=int, default=1400)
    p.add_argument("--shots", help="a folder for full-page screenshots")
    p.add_argument("--cli-width", type=int, default=100, help="the CLI reference's columns (docs/gen_cli.py WIDTH)")
    a = p.parse_args()
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if not browser:
        print("chromium is not installed (apt-get install chromium)", file=sys.stderr)
        return 2
    site = Path(a.site).resolve()
    pages = [site / "index.html"] + sorted(q for q in site.glob("*/index.html") if q.parent.name not in ("search",))
    shots = Path(a.shots) if a.shots else None
    if shots:
        shots.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as profile:
        proc = subprocess.Popen([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                                 "--no-first-run", "--disable-background-networking", "--disable-component-update",
                                 "--disable-sync", "--remote-debugging-port=9333", f"--user-data-dir={profile}",
                                 "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            for _ in range(100):
                try:
                    targets = json.load(urllib.request.urlopen("http://127.0.0.1:9333/json", timeout=2))
                    ws_url = next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")
                    break
                except (OSError, StopIteration):
                    time.sleep(0.2)
            else:
                print("chromium did not start its DevTools endpoint", file=sys.stderr)
                return 2
            results = asyncio.run(_probe(ws_url, pages, a.width, shots))
        finally:
            proc.terminate()
            proc.wait(timeout=20)
    bad = 0
    for r in results:
        found = problems(r, a.cli_width)
        bad += len(found)
        wrapped = sum(b["wraps"] for b in r["blocks"])
        scrolled = sum(t["scrolls"] for t in r["tables"])
        print(f"{Path(r['page']).parent.name or 'index':24s} {len(r['blocks']):3d} code blocks ({wrapped} with output "
              f"that wraps), {len(r['tables'])} tables ({scrolled} scroll in their box): {len(found)} problem(s)")
        for f in found:
            print(f"    {f}")
    print(f"{bad} problem(s) at {a.width} px")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
