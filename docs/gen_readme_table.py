"""The README's Results table, from the committed six-task report (reports/cpu-table1/table.csv,
written by `bench report ... --committed`), so that the README quotes the report and never a
number of its own.

    python3 docs/gen_readme_table.py            # print the table (paste it into README.md's Results)
    python3 docs/gen_readme_table.py --write    # replace the table in README.md
    python3 docs/gen_readme_table.py --check    # exit 1 if README.md's table is not this one

A row per algorithm (its id in backticks), a column per task (the replica's task id without its
"-replica"), in the report's order. A cell: the mean ± the sample standard deviation (n - 1) over
seeds of each seed's final score, and the seed count in brackets; the mean alone for one seed;
bold where the report marks the task's best; "running" for a cell with a seed still training
(the report says which and how far); "–" where there is no run yet. tests/test_docs.py checks that README.md holds it.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TABLE = ROOT / "reports" / "cpu-table1" / "table.csv"
README = ROOT / "README.md"

#: the README's label of each algorithm the table shows, in its order
ROWS = [("BC", "bc"), ("TD3+BC", "td3bc"), ("CQL", "cql"), ("IQL", "iql"), ("TD3-CVAE", "td3cvae"),
        ("BRS, sec. 4.4", "brs"), ("PBRS, sec. 4.4", "pbrs"), ("PBRS, sec. 4.4, tanh-Gaussian pi_beta", "pbrs+tanh"),
        ("BRS, sec. 4.3: CQL's proposal", "brs+cql"), ("PBRS, sec. 4.3: CQL's proposal", "pbrs+cql")]


def cell(row: dict) -> str:
    status = row["status"]
    if status == "no run":
        return "–"
    if status.startswith("running"):
        return "running"
    if status != "ok":
        return status
    n = int(row["seeds"])
    value = f"{float(row['mean']):.1f}" + (f" ± {float(row['std']):.1f}" if n > 1 else "")
    return (f"**{value}**" if row["best"] == "1" else value) + f" ({n})"


def render(table: Path = TABLE) -> str:
    with open(table, newline="") as f:
        rows = list(csv.DictReader(f))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    by = {(r["task"], r["algo"]): r for r in rows}
    known = {a for _, a in ROWS}
    extra = sorted({r["algo"] for r in rows} - known)
    if extra:
        raise SystemExit(f"{table}: algorithms without a README label: {', '.join(extra)} (add them to ROWS)")
    head = "| algorithm | " + " | ".join(t.removesuffix("-replica") for t in tasks) + " |"
    lines = [head, "|---" * (len(tasks) + 1) + "|"]
    for label, algo in ROWS:
        cells = [cell(by[(t, algo)]) if (t, algo) in by else "–" for t in tasks]
        lines.append(f"| {label} (`{algo}`) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def readme_table(text: str) -> str | None:
    """The table in README.md's text that starts with the header row :func:`render` writes."""
    lines = text.splitlines(keepends=True)
    start = next((i for i, x in enumerate(lines) if x.startswith("| algorithm | halfcheetah-")), None)
    if start is None:
        return None
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    return "".join(lines[start:end])


def main(argv: list[str]) -> int:
    table = render()
    text = README.read_text()
    old = readme_table(text)
    if "--check" in argv:
        if old != table:
            print("README.md's Results table is not the committed report's: run python3 docs/gen_readme_table.py "
                  "--write", file=sys.stderr)
            return 1
        return 0
    if "--write" in argv:
        if old is None:
            print("README.md has no Results table to replace (a row starting '| algorithm | halfcheetah-')",
                  file=sys.stderr)
            return 1
        README.write_text(text.replace(old, table))
        return 0
    sys.stdout.write(table)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
