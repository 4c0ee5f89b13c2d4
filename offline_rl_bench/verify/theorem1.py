"""``bench verify theorem1``: a tabular demonstration of Theorem 1 of the PBRS paper (sec. 4.3).

Setting: one state, discrete actions, rewards r; the optimal action a* is absent from the data
(pi_beta(a*) = 0). gamma = 0, so the Bellman target is r. Each iteration k takes one gradient
step of size ``lr`` on an objective with Q_k as the starting point, and the Boltzmann policy is
pi_k = softmax(Q_k).

- CQL(H):  J(Q) = 1/2 sum_a pi_beta(a) (Q(a) - r(a))^2 + alpha (log sum_a exp Q(a) - E_pi_beta Q(a))
- PBRS:    J(Q) = 1/2 sum_a pi_beta(a) (Q(a) - (r(a) + b_k))^2 + 1/2 sum_(a not in D) pi_k(a) (Q(a) - (Q_k(a) - b_k))^2
           b_k = c softplus(clip(KL(pi_k || pi_hat_beta), 0, u))   (Eq. 5, 6)

Theorem 1 says: if max over in-data actions |Q_k(a) - Q_(k+1)(a)| < alpha, then
pi_(k+1)(a*) < pi_k(a*) under CQL. The demonstration checks the condition and the decrease at
every iteration, with a large alpha, and shows what PBRS's adaptive shift does in the same
setting. For PBRS's KL, pi_hat_beta is the behaviour policy's MLE fit with add-epsilon
smoothing (epsilon = 0.01 on every action), as any density model fitted to the data puts some
mass everywhere; with the exact pi_beta the KL would be infinite and clipped to u.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

R = np.array([1.0, 0.6, 0.3, 2.0])  # a* = 3, the best action, never in the data
PI_BETA = np.array([0.5, 0.3, 0.2, 0.0])
A_STAR = 3
IN_DATA = PI_BETA > 0


def softmax(q):
    e = np.exp(q - q.max())
    return e / e.sum()


def cql_step(q, alpha, lr):
    pi = softmax(q)
    grad = PI_BETA * (q - R) + alpha * (pi - PI_BETA)
    return q - lr * grad


def pbrs_shift(q, c, u=10.0, eps=0.01):
    pi = softmax(q)
    beta_hat = (PI_BETA + eps) / (PI_BETA + eps).sum()
    kl = float(np.sum(pi * (np.log(pi) - np.log(beta_hat))))
    return c * np.log1p(np.exp(np.clip(kl, 0.0, u))), kl


def pbrs_step(q, c, lr):
    pi = softmax(q)
    b, kl = pbrs_shift(q, c)
    grad = np.where(IN_DATA, PI_BETA * (q - (R + b)), 0.0)
    # OOD term: (Q - (sg[Q_k] - b)) = b at Q = Q_k, weighted by pi_k(a)
    grad = grad + np.where(~IN_DATA, pi * b, 0.0)
    return q - lr * grad, b, kl


def simulate(iters: int = 200, alpha: float = 5.0, c: float = 0.5, lr: float = 0.5) -> dict:
    q0 = np.zeros_like(R)
    out = {"cql": [], "cql_cond": [], "cql_dec": [], "pbrs": [], "pbrs_b": [], "pbrs_kl": [],
           "cql_small": []}
    q = q0.copy()
    for _ in range(iters):
        nq = cql_step(q, alpha, lr)
        cond = np.max(np.abs(q - nq)[IN_DATA]) < alpha
        out["cql"].append(softmax(q)[A_STAR])
        out["cql_cond"].append(bool(cond))
        out["cql_dec"].append(bool(softmax(nq)[A_STAR] < softmax(q)[A_STAR]))
        q = nq
    out["cql"].append(softmax(q)[A_STAR])
    out["cql_final_q"] = q
    q = q0.copy()
    for _ in range(iters):
        out["cql_small"].append(softmax(q)[A_STAR])
        q = cql_step(q, 0.1, lr)
    out["cql_small"].append(softmax(q)[A_STAR])
    q = q0.copy()
    for _ in range(iters):
        out["pbrs"].append(softmax(q)[A_STAR])
        q, b, kl = pbrs_step(q, c, lr)
        out["pbrs_b"].append(b)
        out["pbrs_kl"].append(kl)
    out["pbrs"].append(softmax(q)[A_STAR])
    out["pbrs_final_q"] = q
    out.update(alpha=alpha, c=c, lr=lr, iters=iters)
    return out


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    k = np.arange(res["iters"] + 1)
    ax1.plot(k, res["cql"], label=f"CQL(H), alpha = {res['alpha']}")
    ax1.plot(k, res["cql_small"], label="CQL(H), alpha = 0.1", linestyle="--")
    ax1.plot(k, res["pbrs"], label=f"PBRS, c = {res['c']}")
    ax1.axhline(0.25, color="grey", lw=0.5)
    ax1.set_xlabel("iteration k")
    ax1.set_ylabel("Boltzmann probability of a*, pi_k(a*)")
    ax1.set_title("Theorem 1: a* absent from the data")
    ax1.set_yscale("log")
    ax1.legend(loc="lower left")
    ax2.plot(np.arange(res["iters"]), res["pbrs_b"], label="PBRS shift b_k")
    ax2.axhline(res["alpha"], color="C0", linestyle=":", label=f"CQL's constant shift (alpha = {res['alpha']})")
    ax2.set_xlabel("iteration k")
    ax2.set_ylabel("reward shift")
    ax2.set_title("Shift: adaptive (PBRS) vs constant (CQL)")
    ax2.legend(loc="center right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(out: str = "reports/theorem1") -> int:
    res = simulate()
    n = res["iters"]
    cond, dec = np.array(res["cql_cond"]), np.array(res["cql_dec"])
    print("Theorem 1 (PBRS paper sec. 4.3), tabular: one state, actions with r =", R.tolist(),
          f"a* = {A_STAR} (r = {R[A_STAR]}), pi_beta = {PI_BETA.tolist()}")
    print(f"CQL(H) with alpha = {res['alpha']}, one gradient step of size {res['lr']} per iteration, {n} iterations")
    print(f"  condition max_in |Q_k - Q_k+1| < alpha held at {cond.sum()}/{n} iterations")
    print(f"  pi_k+1(a*) < pi_k(a*) at {dec.sum()}/{n} iterations; at every iteration where the condition held: "
          f"{bool(dec[cond].all())}")
    for k in (0, 1, 5, 20, 50, n):
        print(f"  k = {k:>3}: pi_k(a*) CQL alpha={res['alpha']}: {res['cql'][k]:.3e}   CQL alpha=0.1: "
              f"{res['cql_small'][k]:.3e}   PBRS c={res['c']}: {res['pbrs'][k]:.3e}"
              + (f"  (b_k = {res['pbrs_b'][k]:.3f}, KL = {res['pbrs_kl'][k]:.3f})" if k < n else ""))
    print(f"  final Q, CQL:  {np.round(res['cql_final_q'], 3).tolist()}")
    print(f"  final Q, PBRS: {np.round(res['pbrs_final_q'], 3).tolist()}")
    path = Path(out) / "theorem1.png"
    plot(res, path)
    print(f"plot: {path}")
    ok = bool(dec[cond].all()) and cond.any()
    print("PASS: under CQL, pi(a*) decreased at every iteration where the theorem's condition held" if ok
          else "FAIL: pi(a*) did not decrease where the condition held")
    return 0 if ok else 1
