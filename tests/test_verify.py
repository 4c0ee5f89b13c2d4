"""The paper's claims, checked as `bench verify` checks them."""

import numpy as np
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
    assert "agents that train" in out


def test_cql_agent_and_brs_agent_have_the_same_critic_gradient_through_update():
    r = cql_brs.agents_run(seed=3)
    (name, dg, dw, must_equal), *breaks = r["rows"]
    assert must_equal and dg <= 1e-12 and dw <= 1e-12, name
    assert r["grad_scale"] > 1e-3  # a real gradient, not two zeros
    for name, dg, _, must_equal in breaks:
        assert not must_equal and dg > 1e-4, name
    assert r["ok"]


def test_theorem1_operator_model_never_fails_and_gradient_steps_do():
    op = theorem1.check("operator", cases=2_000, iters=10)
    gr = theorem1.check("gradient", cases=2_000, iters=10)
    assert op.condition > 1_000 and op.failed == 0
    assert gr.condition > 1_000 and gr.failed > 0 and gr.example is not None
    ex = gr.example  # the counterexample is one: the condition held and pi(a*) rose
    assert ex["moved"] < ex["alpha"] and ex["pi_k1"] > ex["pi_k"]


def test_theorem1_the_issue_counterexample_under_gradient_steps():
    # From Q_k = [10, 10, 10, 0] (a* = 3 out of the data), one gradient step on J_CQL keeps every
    # in-data move below alpha and still raises pi(a*).
    prob = theorem1._example()
    q = np.array([[[10.0, 10.0, 10.0, 0.0]]])
    nq = theorem1.step("gradient", prob, q, 5.0, 0.5)
    assert np.abs(nq - q)[0, 0, :3].max() < 5.0
    pi = lambda x: np.exp(theorem1.log_softmax(x))[0, 0, 3]  # noqa: E731
    assert pi(nq) > pi(q)
    # ... while the operator moves a* by exactly -alpha and lowers pi(a*)
    nq = theorem1.step("operator", prob, q, 5.0, 0.5)
    assert nq[0, 0, 3] == -5.0 and pi(nq) < pi(q)


def test_theorem1_check_can_fail(monkeypatch, tmp_path):
    # If the "operator" were CQL's gradient step, the check must report a counterexample and exit 1.
    real = theorem1.step
    monkeypatch.setattr(theorem1, "step", lambda model, *a: real("gradient", *a))
    assert theorem1.main(out=str(tmp_path), cases=500, iters=5) == 1


def test_cli_verify_theorem1(tmp_path, capsys):
    assert theorem1.main(out=str(tmp_path), cases=1_000, iters=10) == 0
    out = capsys.readouterr().out
    assert "PASS" in out and "counterexample under gradient steps" in out
    assert (tmp_path / "theorem1.png").stat().st_size > 10_000 and (tmp_path / "theorem1.pdf").exists()


def test_cql_equals_brs_along_a_whole_run_and_a_break_separates():
    """Check 3: trained side by side from the same weights and draws, CQL and BRS with CQL's
    proposal and b+- = +-alpha/2 keep equal weights to float64 rounding; b- = -alpha separates."""
    r = cql_brs.train_run(40, seed=1, hidden=(16, 16), batch=32, every=10)
    special, broken = r["rows"]
    assert special["must_equal"] and special["worst"] <= cql_brs.SAME
    assert [p["update"] for p in special["curve"]] == [10, 20, 30, 40]
    assert not broken["must_equal"] and broken["end"] > cql_brs.APART and broken["first_apart"] is not None
    assert r["ok"]


def test_the_whole_run_check_fails_when_the_special_case_is_broken(monkeypatch):
    """A check that cannot fail proves nothing: give the special case another b- and it fails."""
    original = cql_brs._agents

    def wrong(seed, alpha, n, over, *a):
        return original(seed, alpha, n, {**over, "b_minus": -alpha}, *a)

    monkeypatch.setattr(cql_brs, "_agents", wrong)
    assert not cql_brs.train_run(20, seed=1, hidden=(16, 16), batch=32, every=10)["ok"]
