"""``bench verify theorem1``: Theorem 1 of the PBRS paper (sec. 4.3), checked on many random
tabular MDPs under the two update models the paper's argument could mean.

Theorem 1 (paraphrased): in a discrete action space, if the optimal action a* is out of the
data at every state (pi_beta(a*|s) = 0) and every in-data action's value moves by less than
alpha in one iteration, max_(a in data) |Q_k(s, a) - Q_(k+1)(s, a)| < alpha, then the Boltzmann
policy's probability of a* falls: pi_(k+1)(a*|s) < pi_k(a*|s), with pi_k = softmax(Q_k(s, .)).

What "one iteration of CQL" is decides whether that holds:

- ``operator``: the Eq. 8 / BRS operator, the form in which the paper links CQL to reward
  shifting: in-data values get the shifted backup, Q_(k+1)(s, a) = (T Q_k)(s, a) + alpha, and
  out-of-data values are pushed down by exactly alpha, Q_(k+1)(s, a) = Q_k(s, a) - alpha.
  Then Q(s, a*) - Q(s, a) falls for every in-data a when the condition holds, so pi(a*) falls:
  the theorem holds, and the check must find no counterexample.
- ``gradient``: one gradient step of size ``lr`` on J_CQL (Eq. 7) from Q_k, what CQL code does.
  The push-down of a* is alpha * softmax(Q_k)(a*) * lr, not alpha, and in-data values can fall
  faster than Q(s, a*): pi(a*) can rise while the condition holds. The check reports how often.

(T Q_k)(s, a) = r(s, a) + gamma sum_s' P(s'|s, a) sum_a' pi_k(a'|s') Q_k(s', a'). Each case is a
random MDP (rewards N(0, 1), Dirichlet transitions), a* = argmax Q* by value iteration, a random
behaviour policy whose support excludes a*, a random Q_0, an alpha, and for ``gradient`` a step
size; each model is iterated ``iters`` times and every (iteration, state) is an instance.

Under ``operator`` the theorem follows in one line from the update itself (Q(s, a*) moves by
-alpha, every in-data value by more than -alpha, so the odds against a* rise): that run is a
check of the implementation and of the counting, not new evidence. The substance is the
``gradient`` model, the update CQL code performs, where the theorem's conclusion fails in about
a third of the instances that meet its condition. The exit status is 1 if the operator model
gives a counterexample (the implementation would be wrong) or if the gradient model gives none
(the search would be too weak to tell the two apart); the gradient counterexamples themselves
are the finding, printed with one example.

The second panel of the plot shows, on one fixed example, what PBRS's adaptive shift
b_k = c softplus(clip(KL(pi_k || pi_hat_beta), 0, u)) does in place of the constant alpha
(1/2-squared-error convention: CQL's shift is alpha; pi_hat_beta is the behaviour policy's fit
with add-0.01 smoothing, as a density model puts mass everywhere).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from offline_rl_bench.report.plots import PDF_METADATA

ALPHAS = (0.1, 1.0, 5.0, 10.0)
LRS = (0.1, 0.5, 1.0)
Q0_SCALES = (0.1, 1.0, 10.0)
SHAPES = ((1, 3), (1, 5), (3, 4), (5, 6))  # (states, actions)
GAMMAS = (0.0, 0.9)


def log_softmax(q: np.ndarray) -> np.ndarray:
    m = q.max(-1, keepdims=True)
    return q - m - np.log(np.exp(q - m).sum(-1, keepdims=True))


def log_odds_against(q: np.ndarray, a_star: np.ndarray) -> np.ndarray:
    """log sum_(a != a*) exp(Q(a) - Q(a*)), (n, S): pi(a*) = 1 / (1 + exp(this)), so pi(a*) falls
    exactly when this rises. Computed without forming 1 + (...), so that a change is seen even
    when pi(a*) is within rounding of 1 or of 0."""
    qa = np.take_along_axis(q, a_star[..., None], -1)
    d = q - qa
    np.put_along_axis(d, a_star[..., None], -np.inf, axis=-1)
    m = d.max(-1, keepdims=True)
    return (m + np.log(np.exp(d - m).sum(-1, keepdims=True)))[..., 0]


@dataclass
class Problems:
    """``n`` random tabular MDPs with S states and A actions (arrays lead with n)."""

    r: np.ndarray  # (n, S, A)
    P: np.ndarray  # (n, S, A, S)
    gamma: float
    a_star: np.ndarray  # (n, S)
    pi_beta: np.ndarray  # (n, S, A), zero at a*
    in_data: np.ndarray  # (n, S, A) bool

    def backup(self, q: np.ndarray) -> np.ndarray:
        """(T Q)(s, a) with the Boltzmann policy of Q at s'."""
        v = (np.exp(log_softmax(q)) * q).sum(-1)  # (n, S)
        return self.r + self.gamma * np.einsum("nsat,nt->nsa", self.P, v)


def random_problems(rng: np.random.Generator, n: int, S: int, A: int, gamma: float) -> Problems:
    r = rng.normal(size=(n, S, A))
    P = rng.dirichlet(np.ones(S), size=(n, S, A))
    q = np.zeros_like(r)
    for _ in range(1 if gamma == 0 else 400):
        q = r + gamma * np.einsum("nsat,nt->nsa", P, q.max(-1))
    a_star = q.argmax(-1)
    in_data = rng.random((n, S, A)) < 0.6
    np.put_along_axis(in_data, a_star[..., None], False, axis=-1)
    empty = ~in_data.any(-1)  # at least one in-data action per state: a random one other than a*
    pick = (a_star + 1 + rng.integers(0, A - 1, size=a_star.shape)) % A
    in_data[empty, pick[empty]] = True
    w = in_data * rng.random((n, S, A))
    return Problems(r, P, gamma, a_star, w / w.sum(-1, keepdims=True), in_data)


def step(model: str, prob: Problems, q: np.ndarray, alpha: float, lr: float) -> np.ndarray:
    """Q_(k+1) from Q_k under ``operator`` (Eq. 8 / BRS) or ``gradient`` (one step on Eq. 7)."""
    t = prob.backup(q)
    if model == "operator":
        return np.where(prob.in_data, t + alpha, q - alpha)
    grad = prob.pi_beta * (q - t) + alpha * (np.exp(log_softmax(q)) - prob.pi_beta)
    return q - lr * grad


#: Relative tolerance below which a change of log-odds counts as "unchanged at float64 precision".
RTOL = 1e-12


@dataclass
class Tally:
    instances: int = 0
    condition: int = 0
    failed: int = 0  # condition held and pi(a*) rose: a counterexample
    unchanged: int = 0  # condition held and pi(a*) unchanged at float64 precision
    cases: int = 0
    cases_failed: int = 0
    by_alpha: dict = field(default_factory=dict)  # alpha -> [condition, failed]
    example: dict | None = None


def check(model: str, cases: int = 20_000, iters: int = 30, seed: int = 0) -> Tally:
    """Iterate ``model`` on ``cases`` random (MDP, Q_0, alpha[, lr]) cases; count the instances."""
    rng = np.random.default_rng(seed)
    tally = Tally(by_alpha={a: [0, 0] for a in ALPHAS})
    groups = [(s, a, g) for s, a in SHAPES for g in GAMMAS]
    per = -(-cases // len(groups))
    for S, A, gamma in groups:
        n = min(per, cases - tally.cases)
        if n <= 0:
            break
        prob = random_problems(rng, n, S, A, gamma)
        alpha = rng.choice(ALPHAS, size=n)[:, None, None]
        lr = rng.choice(LRS, size=n)[:, None, None]
        q = rng.normal(size=(n, S, A)) * rng.choice(Q0_SCALES, size=n)[:, None, None]
        bad_case = np.zeros(n, bool)
        idx = prob.a_star[..., None]
        for k in range(iters):
            nq = step(model, prob, q, alpha, lr)
            moved = np.where(prob.in_data, np.abs(nq - q), -np.inf).max(-1)  # (n, S)
            cond = moved < alpha[..., 0]
            lo_old, lo_new = log_odds_against(q, prob.a_star), log_odds_against(nq, prob.a_star)
            tol = RTOL * np.maximum(1.0, np.abs(lo_old))
            fail = cond & (lo_new < lo_old - tol)  # pi(a*) rose
            same = cond & (np.abs(lo_new - lo_old) <= tol)
            lp_old = np.take_along_axis(log_softmax(q), idx, -1)[..., 0]
            lp_new = np.take_along_axis(log_softmax(nq), idx, -1)[..., 0]
            tally.instances += cond.size
            tally.condition += int(cond.sum())
            tally.failed += int(fail.sum())
            tally.unchanged += int(same.sum())
            bad_case |= fail.any(-1)
            for a in ALPHAS:
                sel = alpha[:, 0, 0] == a
                tally.by_alpha[a][0] += int(cond[sel].sum())
                tally.by_alpha[a][1] += int(fail[sel].sum())
            if tally.example is None and fail.any():
                i, s = map(int, np.argwhere(fail)[0])
                tally.example = {"S": S, "A": A, "gamma": gamma, "alpha": float(alpha[i, 0, 0]),
                                 "lr": float(lr[i, 0, 0]), "iteration": k, "state": s,
                                 "a_star": int(prob.a_star[i, s]), "in_data": prob.in_data[i, s].tolist(),
                                 "pi_beta": prob.pi_beta[i, s].round(3).tolist(),
                                 "q_k": q[i, s].round(4).tolist(), "q_k1": nq[i, s].round(4).tolist(),
                                 "pi_k": float(np.exp(lp_old[i, s])), "pi_k1": float(np.exp(lp_new[i, s])),
                                 "moved": float(moved[i, s])}
            q = nq
        tally.cases += n
        tally.cases_failed += int(bad_case.sum())
    return tally


# -- the fixed example of the plot: one state, a* = 3 never in the data --------------------------
R = np.array([1.0, 0.6, 0.3, 2.0])
PI_BETA = np.array([0.5, 0.3, 0.2, 0.0])
A_STAR = 3


def _example() -> Problems:
    in_data = PI_BETA > 0
    return Problems(R[None, None], np.ones((1, 1, 4, 1)), 0.0, np.array([[A_STAR]]), PI_BETA[None, None],
                    in_data[None, None])


def pbrs_shift(q: np.ndarray, c: float, u: float = 10.0, eps: float = 0.01) -> tuple[float, float]:
    pi = np.exp(log_softmax(q))
    beta_hat = (PI_BETA + eps) / (PI_BETA + eps).sum()
    kl = float(np.sum(pi * (np.log(pi) - np.log(beta_hat))))
    return c * float(np.log1p(np.exp(np.clip(kl, 0.0, u)))), kl


def trajectories(alpha: float = 5.0, lr: float = 0.5, c: float = 0.5, iters: int = 60) -> dict:
    """pi_k(a*) on the fixed example under CQL (both models) and PBRS (operator with b_k)."""
    prob = _example()
    out = {"alpha": alpha, "lr": lr, "c": c, "iters": iters, "pbrs_b": []}
    for model in ("operator", "gradient"):
        q, traj = np.zeros((1, 1, 4)), []
        for _ in range(iters + 1):
            traj.append(float(np.exp(log_softmax(q))[0, 0, A_STAR]))
            q = step(model, prob, q, alpha, lr)
        out[f"cql_{model}"] = traj
    q, traj = np.zeros((1, 1, 4)), []
    for _ in range(iters + 1):
        traj.append(float(np.exp(log_softmax(q))[0, 0, A_STAR]))
        b, _ = pbrs_shift(q[0, 0], c)
        out["pbrs_b"].append(b)
        q = step("operator", prob, q, b, lr)
    out["pbrs_operator"] = traj
    return out


def plot(tallies: dict[str, Tally], traj: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4.2))
    x = np.arange(len(ALPHAS))
    for j, (model, t) in enumerate(tallies.items()):
        frac = [t.by_alpha[a][1] / max(t.by_alpha[a][0], 1) for a in ALPHAS]
        ax1.bar(x + (j - 0.5) * 0.38, frac, 0.38, label=f"{model} ({t.failed:,} of {t.condition:,})")
    ax1.set_xticks(x, [f"{a:g}" for a in ALPHAS])
    ax1.set_xlabel(r"$\alpha$")
    ax1.set_ylabel(r"share of instances with the condition where $\pi(a^*)$ rose")
    ax1.set_title(f"Theorem 1 on {next(iter(tallies.values())).cases:,} random tabular MDPs per model")
    ax1.set_ylim(0, 1)
    ax1.legend(title="update model (counterexamples)", fontsize=8)
    k = np.arange(traj["iters"] + 1)
    ax2.plot(k, traj["cql_operator"], label=rf"CQL, operator (Eq. 8), $\alpha$ = {traj['alpha']:g}")
    ax2.plot(k, traj["cql_gradient"], label=rf"CQL, gradient steps, $\alpha$ = {traj['alpha']:g}, lr = {traj['lr']:g}")
    ax2.plot(k, traj["pbrs_operator"], label=f"PBRS, operator with $b_k$, c = {traj['c']:g}")
    ax2.set_yscale("log")
    ax2.set_xlabel("iteration k")
    ax2.set_ylabel(r"$\pi_k(a^*)$")
    ax2.set_title(r"one state, $r$ = [1, 0.6, 0.3, 2], $a^*$ out of the data")
    ax2.legend(fontsize=8, loc="lower left")
    ax3.plot(k, traj["pbrs_b"], label=r"PBRS $b_k$")
    ax3.axhline(traj["alpha"], color="C0", ls=":", label=rf"CQL's constant shift $\alpha$ = {traj['alpha']:g}")
    ax3.set_xlabel("iteration k")
    ax3.set_ylabel(r"reward shift ($\frac{1}{2}$ squared-error convention)")
    ax3.set_title("adaptive (PBRS) vs constant (CQL) shift")
    ax3.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    fig.savefig(path.with_suffix(".pdf"), metadata=PDF_METADATA)
    plt.close(fig)


def main(out: str = "reports/theorem1", cases: int = 20_000, iters: int = 30, seed: int = 0) -> int:
    tallies = {m: check(m, cases, iters, seed) for m in ("operator", "gradient")}
    print("Theorem 1 (PBRS paper sec. 4.3): if a* is out of the data and every in-data value moves by less")
    print("than alpha, the Boltzmann probability of a* falls. Checked on random tabular MDPs:")
    print(f"  {cases:,} cases per model (states x actions in {list(SHAPES)}, gamma in {list(GAMMAS)}, "
          f"alpha in {list(ALPHAS)}, |Q_0| scale in {list(Q0_SCALES)}, gradient lr in {list(LRS)}), "
          f"{iters} iterations each")
    print(f"  {'update model':<44} {'instances':>10} {'condition held':>15} {'then pi(a*) rose':>17} "
          f"{'unchanged*':>11} {'cases with a rise':>18}")
    for model, t in tallies.items():
        name = "operator (Eq. 8 / BRS: OOD moves by -alpha)" if model == "operator" else "gradient (one step on J_CQL, Eq. 7)"
        print(f"  {name:<44} {t.instances:>10,} {t.condition:>15,} {t.failed:>17,} {t.unchanged:>11,} "
              f"{t.cases_failed:>18,}")
    print(f"  * the change of pi(a*)'s log-odds is below float64 rounding (relative {RTOL:g}; pi(a*) is within")
    print("    rounding of 1, or the in-data actions hold a share of the odds against a* below rounding)")
    for model, t in tallies.items():
        print(f"  {model}, per alpha (condition held / pi(a*) rose): "
              + ", ".join(f"{a:g}: {t.by_alpha[a][0]:,}/{t.by_alpha[a][1]:,}" for a in ALPHAS))
    ex = tallies["gradient"].example
    if ex:
        print("  a counterexample under gradient steps:")
        print(f"    {ex['S']} states, {ex['A']} actions, gamma {ex['gamma']}, alpha {ex['alpha']:g}, lr {ex['lr']:g}, "
              f"iteration {ex['iteration']}, state {ex['state']}, a* = {ex['a_star']}, in data {ex['in_data']}")
        print(f"    Q_k = {ex['q_k']}  ->  Q_k+1 = {ex['q_k1']}; largest in-data move {ex['moved']:.4f} < alpha")
        print(f"    pi_k(a*) = {ex['pi_k']:.4e}  ->  pi_k+1(a*) = {ex['pi_k1']:.4e} (rose)")
    traj = trajectories()
    path = Path(out) / "theorem1.png"
    plot(tallies, traj, path)
    print(f"plot: {path} (and .pdf)")
    op, gr = tallies["operator"], tallies["gradient"]
    print(f"Finding: the theorem holds under the Eq. 8 / BRS operator ({op.failed} counterexamples in "
          f"{op.condition:,} instances where its condition held). Under plain gradient steps on J_CQL it does "
          f"not: pi(a*) rose in {gr.failed:,} of {gr.condition:,} such instances "
          f"({100 * gr.failed / max(gr.condition, 1):.1f}%).")
    print("  (under the operator the theorem holds by construction, in one line; the gradient model is the update "
          "CQL code performs)")
    ok = op.condition > 0 and op.failed == 0 and gr.failed > 0
    print("PASS: no counterexample under the operator update; counterexamples under gradient steps, as shown" if ok
          else "FAIL: a counterexample under the operator update, no condition met, or no gradient counterexample")
    return 0 if ok else 1
