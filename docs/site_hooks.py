"""MkDocs hook: the committed reports published with the site, so that its pages show their
figures and link to their HTML reports (mkdocs.yml ``hooks``).

Each report folder in :data:`REPORTS` (``reports/<name>/``: index.html, figures, tables and the
run records its page links to) is added to the site at the same path, ``reports/<name>/...``, so
a docs page links it as ``reports/cpu-table1/index.html`` and embeds ``reports/cpu-table1/
learning_curves.png``. The files are the ones git tracks (the committed reports), without
checkpoints and kept policies, which no page links; outside a git checkout, those on disk.
Markdown files among them (table.md, vs_cql.md) are copied as they are, not rendered as pages.
``tests/test_docs.py`` checks the docs' links against :func:`report_files`.

In inline code, each word (``--jobs``, ``hopper-medium-replica``, ``hidden=[64,64]``) is kept on
one line (:func:`on_page_content`): a browser otherwise breaks a line after a hyphen or a comma,
which shows a flag as "-" and "-jobs" on two lines. Between words, code breaks like a sentence.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The reports the docs show, each published whole.
REPORTS = ("cpu-table1", "cpu-hopper", "cpu-walker-cheetah", "cpu-long", "conformance", "precision", "theorem1",
           "sac-online", "reproduce", "diagnostics")
#: Files no page links, left out of the site.
SKIP = ("checkpoint.pt", "checkpoint.json", "policy.npz")


def report_files() -> list[str]:
    """The published files, as paths relative to the repository (``reports/<name>/...``)."""
    folders = [f"reports/{r}" for r in REPORTS]
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--", *folders], cwd=ROOT, capture_output=True, timeout=60)
        files = out.stdout.decode().split("\0") if out.returncode == 0 else []
    except (OSError, subprocess.SubprocessError):
        files = []
    if not any(files):  # not a git checkout: the files on disk
        files = [p.relative_to(ROOT).as_posix() for f in folders for p in (ROOT / f).rglob("*") if p.is_file()]
    return sorted(f for f in files if f and Path(f).name not in SKIP and (ROOT / f).is_file())


def on_files(files, config):
    from mkdocs.structure.files import File

    class Raw(File):
        """A report's markdown table (table.md, vs_cql.md), copied as it is, not rendered as a page."""

        def is_documentation_page(self) -> bool:
            return False

        def is_static_page(self) -> bool:
            return False

        def is_media_file(self) -> bool:
            return True

    for rel in report_files():
        cls = Raw if rel.endswith(".md") else File
        files.append(cls(rel, src_dir=str(ROOT), dest_dir=config["site_dir"],
                         use_directory_urls=config["use_directory_urls"]))
    return files


#: Inline code (a ``<code>`` with no markup inside; code blocks follow ``<pre><span></span>``).
_INLINE_CODE = re.compile(r"(?<!</span>)<code>([^<]*)</code>")
_WORD = re.compile(r"\S+")


def on_page_content(html, page, config, files):
    def keep(m):
        return "<code>" + _WORD.sub(lambda w: f'<span class="nobr">{w.group(0)}</span>', m.group(1)) + "</code>"

    return _INLINE_CODE.sub(keep, html)
