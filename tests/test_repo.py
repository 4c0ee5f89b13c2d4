"""The README's commands and CI stay in step."""

import re

from offline_rl_bench.paths import ROOT


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, re.S)
    assert len(blocks) >= 2, "the README's first two commands are the set-up and the tests"
    install, test = blocks[0].strip(), blocks[1].strip()
    assert install.startswith("pip install torch==2.13.0")
    ci = (ROOT / ".ci" / "run").read_text()
    assert test in ci.splitlines(), f"CI does not run the README's test command {test!r}"
    assert "torch==2.13.0" in ci


def test_reference_scores_live_in_one_table():
    assert (ROOT / "datasets" / "ref_scores.csv").exists()
    hits = [p for p in (ROOT / "offline_rl_bench").rglob("*.py") if "3234.3" in p.read_text()]
    assert not hits, f"reference scores hard-coded outside datasets/ref_scores.csv: {hits}"
