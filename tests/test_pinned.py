"""The same seed gives the same metrics as when they were pinned (tests/pin_metrics.py): a
refactor of the backbone or an algorithm must not change what it computes."""

import json

import pytest

from offline_rl_bench.algos import ALGORITHMS
from tests.pin_metrics import PINS, run

PINNED = json.loads(PINS.read_text())


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_metrics_equal_the_pinned_ones(name):
    assert name in PINNED, f"{name} has no pinned metrics: run python -m tests.pin_metrics"
    got, want = run(name), PINNED[name]
    assert [sorted(g) for g in got] == [sorted(w) for w in want]  # the same metric keys, update for update
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        for k in w:
            assert g[k] == pytest.approx(w[k], rel=1e-4, abs=1e-5), f"{name} update {i}: {k}"
