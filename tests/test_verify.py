"""The paper's claims, checked as `bench verify` checks them."""

import pytest

from offline_rl_bench.cli import main
from offline_rl_bench.verify import cql_brs, theorem1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cql_gradient_equals_brs_gradient_to_float64_precision(seed):
    r = cql_brs.run(seed)
    equal, mean_conv = r["rows"][0][1], r["rows"][1][1]
    assert equal <= 1e-12 and mean_conv <= 1e-12
    # ... and each documented break really breaks, by far more than rounding
    for name, diff, must_equal in r["rows"][2:]:
        assert not must_equal
        assert diff > 1e-6, name
    # a single sample from mu is unbiased: many samples come close to the weighted gradient
    assert r["rows"][4][1] < r["rows"][3][1] / 5
    assert r["loss_value_gap"] > 1e-3  # the loss values differ: only gradients are equal


def test_cli_verify_cql_brs(capsys):
    assert main(["verify", "cql-brs"]) == 0
    out = capsys.readouterr().out
    assert "PASS" in out and "b+ = alpha, b- = -alpha" in out and "target network" in out


def test_theorem1_cql_lowers_pi_of_a_star_whenever_the_condition_holds(tmp_path, capsys):
    res = theorem1.simulate()
    cond, dec = res["cql_cond"], res["cql_dec"]
    assert any(cond)
    assert all(d for c, d in zip(cond, dec, strict=True) if c)
    # PBRS's shift adapts: it shrinks as pi approaches the behaviour fit
    assert res["pbrs_b"][-1] < res["pbrs_b"][0]
    assert main(["verify", "theorem1", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "theorem1.png").stat().st_size > 10_000
    assert "PASS" in capsys.readouterr().out
