"""``bench verify cql-brs``: the critic gradient of CQL(H) equals that of BRS with b+ = alpha,
b- = -alpha (PBRS paper, sec. 4.3, Eq. 7-8), and where that equality breaks.

Two checks, both in float64:

1. **The algebra**, on loss functions written out here: both losses on the same networks, batch
   and sampled actions; their gradients with respect to every critic parameter are compared, and
   each condition of the equality is broken in turn.
2. **The agents that train**: a ``CQL`` agent and a ``BRS`` agent (``ood_actions = "cql"``,
   b+ = alpha/2, b- = -alpha/2 in the backbone's mean((Q - y)^2) convention) with the same
   weights take one ``update()`` each on the same batch from the same RNG state, so they draw
   the same sampled actions; the critic gradients ``update()`` leaves in ``.grad`` and the
   critic weights after its Adam step are compared. BRS as it trains by default
   (``ood_actions = "policy"``: pi(.|s) samples, equal weights) is shown to differ.

    J_CQL = 1/2 E_D (Q - y)^2 + alpha ( E_s LSE_j [Q(s, a_j) - log p(a_j)] - E_D Q(s, a) )
    J_BRS = 1/2 E_D (Q - (y + b+))^2 + E_s sum_j w_j 1/2 (Q(s, a_j) - (sg[Q(s, a_j)] + b-))^2

with w = softmax_j(sg[Q(s, a_j)] - log p(a_j)), the weights the importance-sampled log-sum-exp
induces. Since d LSE = sum_j w_j dQ(s, a_j) and (Q - sg[Q] - b-) = alpha at Q = Q_k, the two
gradients are equal term by term; the loss values are not.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from offline_rl_bench.algos.brs import BRS, BRSConfig, ood_loss
from offline_rl_bench.algos.cql import CQL, CQLConfig, cql_logsumexp
from offline_rl_bench.core.config import resolve
from offline_rl_bench.core.sac import SACConfig
from offline_rl_bench.nets import EnsembleCritic, TanhGaussianActor

CONDITIONS = [
    "the Bellman targets y are detached (no gradient through the target);",
    "the OOD target is the detached ONLINE critic sg[Q_k(s, a)] shifted by b- (not the target network);",
    "each OOD squared error is weighted by the detached softmax weights that CQL's importance-sampled "
    "log-sum-exp induces, over the same sampled actions;",
    "the scale conventions match: with 1/2 squared error b+ = alpha, b- = -alpha; with mean((Q - y)^2), "
    "as CQL code writes it, b+ = alpha/2, b- = -alpha/2.",
]


@dataclass
class Setup:
    critic: EnsembleCritic
    target: EnsembleCritic
    obs: torch.Tensor
    act: torch.Tensor
    y: torch.Tensor
    acts: torch.Tensor  # (K, B, A) uniform, pi(.|s), pi(.|s') actions
    logp: torch.Tensor  # (K, B) their log densities
    alpha: float


def make_setup(seed: int = 0, batch: int = 64, obs_dim: int = 11, act_dim: int = 3, n_actions: int = 10,
               hidden=(64, 64), alpha: float = 5.0) -> Setup:
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    critic = EnsembleCritic(obs_dim, act_dim, list(hidden), 2).double()
    target = EnsembleCritic(obs_dim, act_dim, list(hidden), 2).double()  # a (different) target network
    actor = TanhGaussianActor(obs_dim, act_dim, list(hidden)).double()
    obs = torch.randn(batch, obs_dim, generator=g, dtype=torch.float64)
    next_obs = torch.randn(batch, obs_dim, generator=g, dtype=torch.float64)
    act = torch.rand(batch, act_dim, generator=g, dtype=torch.float64) * 2 - 1
    rew = torch.randn(batch, generator=g, dtype=torch.float64)
    with torch.no_grad():
        na, _ = actor(next_obs)
        y = rew + 0.99 * target(next_obs, na).min(0).values  # detached Bellman target
        uni = torch.rand(n_actions, batch, act_dim, generator=g, dtype=torch.float64) * 2 - 1
        cur, cur_lp = actor(obs, n=n_actions)
        nxt, nxt_lp = actor(next_obs, n=n_actions)
    acts = torch.cat([uni, cur, nxt])
    logp = torch.cat([torch.full((n_actions, batch), act_dim * math.log(0.5), dtype=torch.float64), cur_lp, nxt_lp])
    return Setup(critic, target, obs, act, y, acts, logp, alpha)


def _grads(loss, critic) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, list(critic.parameters()))])


def cql_loss(s: Setup, half: bool = True) -> torch.Tensor:
    q = s.critic(s.obs, s.act)  # (E, B)
    td = ((q - s.y) ** 2).mean(-1).sum() * (0.5 if half else 1.0)
    lse = cql_logsumexp(s.critic(s.obs, s.acts), s.logp, 1.0)  # (E, B)
    return td + s.alpha * (lse.mean(-1) - q.mean(-1)).sum()


def brs_loss(s: Setup, b_plus: float, b_minus: float, half: bool = True, ood_target: str = "online",
             weighting: str = "softmax", generator: torch.Generator | None = None, draws: int = 1) -> torch.Tensor:
    scale = 0.5 if half else 1.0
    q = s.critic(s.obs, s.act)
    td = scale * ((q - (s.y + b_plus)) ** 2).mean(-1).sum()
    q_ood = s.critic(s.obs, s.acts)  # (E, K, B)
    with torch.no_grad():
        tgt = q_ood if ood_target == "online" else s.target(s.obs, s.acts)
        w = torch.softmax(q_ood - s.logp, dim=1)  # (E, K, B)
        if weighting == "sample":  # `draws` samples a_j ~ mu = w per state, averaged (unbiased, inexact)
            k, b = w.shape[1], w.shape[2]
            flat = w.permute(0, 2, 1).reshape(-1, k)
            idx = torch.multinomial(flat, draws, replacement=True, generator=generator)
            counts = torch.zeros_like(flat).scatter_add_(1, idx, torch.ones_like(idx, dtype=flat.dtype))
            w = (counts / draws).view(w.shape[0], b, k).permute(0, 2, 1)
    return td + scale * ood_loss(q_ood, tgt.detach(), b_minus, weights=w)


def run(seed: int = 0) -> dict:
    s = make_setup(seed)
    a = s.alpha
    g_cql = _grads(cql_loss(s), s.critic)
    g_cql_mean = _grads(cql_loss(s, half=False), s.critic)
    scale = float(g_cql.abs().max())
    gen = torch.Generator().manual_seed(seed + 1)

    def gap(g):
        return float((g - g_cql).abs().max())

    rows = [
        ("equal case: 1/2 squared error, b+ = alpha, b- = -alpha, softmax weights, online OOD target",
         gap(_grads(brs_loss(s, a, -a), s.critic)), True),
        ("mean((Q-y)^2) convention, b+ = alpha/2, b- = -alpha/2 (against CQL in the same convention)",
         float((_grads(brs_loss(s, a / 2, -a / 2, half=False), s.critic) - g_cql_mean).abs().max()), True),
        ("breaks: OOD target from the target network instead of sg[online Q]",
         gap(_grads(brs_loss(s, a, -a, ood_target="target"), s.critic)), False),
        ("breaks: one sample a_j ~ mu per state instead of the softmax weights",
         gap(_grads(brs_loss(s, a, -a, weighting="sample", generator=gen), s.critic)), False),
        ("  (unbiased: the same with 1000 samples per state, averaged)",
         gap(_grads(brs_loss(s, a, -a, weighting="sample", generator=gen, draws=1000), s.critic)), False),
        ("breaks: conventions mixed, mean((Q-y)^2) with b+ = alpha, b- = -alpha",
         float((_grads(brs_loss(s, a, -a, half=False), s.critic) - g_cql_mean).abs().max()), False),
        ("breaks: uniform 1/K weights over the sampled actions (plain BRS averaging)",
         gap(_grads(_uniform(s, a), s.critic)), False),
    ]
    with torch.no_grad():
        loss_gap = float((cql_loss(s) - brs_loss(s, a, -a)).abs())
    tol = 1e-10 * max(1.0, scale)
    breaks_break = all(d > 1e3 * tol for _, d, eq in rows if not eq)  # a check that cannot see a difference fails
    return {"rows": rows, "grad_scale": scale, "tolerance": tol, "loss_value_gap": loss_gap,
            "n_params": int(g_cql.numel()), "alpha": a,
            "ok": rows[0][1] <= tol and rows[1][1] <= tol and breaks_break}


def _uniform(s: Setup, a: float) -> torch.Tensor:
    q = s.critic(s.obs, s.act)
    td = 0.5 * ((q - (s.y + a)) ** 2).mean(-1).sum()
    q_ood = s.critic(s.obs, s.acts)
    return td + 0.5 * ood_loss(q_ood, q_ood.detach(), -a)


def _agents(seed: int, alpha: float, n: int, brs_over: dict, obs_dim: int, act_dim: int, hidden, batch: int):
    """A CQL agent and a BRS agent with the same SAC settings and the same weights (float64)."""
    common = {"hidden": list(hidden), "batch_size": batch}
    cql_cfg, _ = resolve(CQLConfig, "cql", "hopper-medium-v2",
                         {**common, "cql_alpha": alpha, "n_actions": n, "lagrange": False, "temperature": 1.0})
    brs_cfg, _ = resolve(BRSConfig, "brs", "hopper-medium-v2",
                         {**common, "n_ood_actions": n, "ood_temperature": 1.0, **brs_over})
    for f in dataclasses.fields(SACConfig):  # the backbone's settings, identical
        setattr(brs_cfg, f.name, getattr(cql_cfg, f.name))
    torch.manual_seed(seed)
    cql = CQL(cql_cfg, obs_dim, act_dim).double()
    with torch.no_grad():  # a target network that differs from the online critic
        for p in cql.critic_targ.parameters():
            p.add_(0.05 * torch.randn_like(p))
    brs = BRS(brs_cfg, obs_dim, act_dim).double()
    for name in ("actor", "critic", "critic_targ"):
        getattr(brs, name).load_state_dict(getattr(cql, name).state_dict())
    with torch.no_grad():
        brs.log_alpha.copy_(cql.log_alpha)
    return cql, brs


def agents_run(seed: int = 0, alpha: float = 10.0, n: int = 10, obs_dim: int = 11, act_dim: int = 3,
               hidden=(64, 64), batch: int = 64) -> dict:
    """Check 2: one ``update()`` of the CQL agent against the BRS agent, same batch and samples."""
    g = torch.Generator().manual_seed(seed + 7)
    b = {"obs": torch.randn(batch, obs_dim, generator=g, dtype=torch.float64),
         "act": torch.rand(batch, act_dim, generator=g, dtype=torch.float64) * 2 - 1,
         "rew": torch.randn(batch, generator=g, dtype=torch.float64),
         "next_obs": torch.randn(batch, obs_dim, generator=g, dtype=torch.float64),
         "done": (torch.rand(batch, generator=g) < 0.1).double()}

    def step(agent):
        torch.manual_seed(seed + 100)  # the same RNG state: the same sampled actions
        agent.update(b)
        grad = torch.cat([p.grad.reshape(-1) for p in agent.critic.parameters()])
        weights = torch.cat([p.detach().reshape(-1) for p in agent.critic.parameters()])
        return grad, weights

    cases = [("BRS, ood_actions = cql, b+ = alpha/2, b- = -alpha/2 (the special case)",
              {"ood_actions": "cql", "b_plus": alpha / 2, "b_minus": -alpha / 2}, True),
             ("breaks: BRS as it trains by default (ood_actions = policy: pi(.|s) samples, equal weights)",
              {"ood_actions": "policy", "b_plus": alpha / 2, "b_minus": -alpha / 2}, False),
             ("breaks: b+ = alpha, b- = -alpha (the 1/2-squared-error shifts in the mean((Q-y)^2) backbone)",
              {"ood_actions": "cql", "b_plus": alpha, "b_minus": -alpha}, False)]
    rows, scale = [], None
    for name, over, must_equal in cases:
        cql, brs = _agents(seed, alpha, n, over, obs_dim, act_dim, hidden, batch)
        g_cql, w_cql = step(cql)
        g_brs, w_brs = step(brs)
        scale = float(g_cql.abs().max())
        rows.append((name, float((g_cql - g_brs).abs().max()), float((w_cql - w_brs).abs().max()), must_equal))
    tol = 1e-10 * max(1.0, scale)
    ok = all(d <= tol for _, d, _, eq in rows if eq) and all(d > 1e3 * tol for _, d, _, eq in rows if not eq)
    return {"rows": rows, "grad_scale": scale, "tolerance": tol, "alpha": alpha, "n": n,
            "n_params": int(g_cql.numel()), "ok": ok}


#: Relative weight differences: the special case must stay below SAME, a deliberate break reach APART.
SAME, APART = 1e-6, 1e-3


def _relative(a: torch.nn.Module, b: torch.nn.Module) -> float:
    wa = torch.cat([p.detach().reshape(-1) for p in a.parameters()])
    wb = torch.cat([p.detach().reshape(-1) for p in b.parameters()])
    return float((wa - wb).abs().max() / wa.abs().max().clamp_min(1e-300))


def train_run(updates: int, seed: int = 0, alpha: float = 10.0, n: int = 10, hidden=(64, 64), batch: int = 64,
              data: dict | None = None, every: int | None = None) -> dict:
    """Check 3, on a whole run: a CQL agent and BRS agents from the same weights train for
    ``updates`` updates each, in float64, on the same minibatches with the same random draws
    (the torch generator is reseeded before every update, so neither agent's draws shift the
    other's). After every ``every`` updates the critics', actors' and temperatures' weights are
    compared (max |difference| / max |weight|) with CQL's, and the Q-values of the batch's
    actions. BRS with CQL's proposal and b+- = +-alpha/2 must stay within :data:`SAME`
    (float64 rounding, amplified by training); a deliberate break, b- = -alpha, must separate by
    :data:`APART`. ``data``: arrays ``obs``, ``act``, ``rew``, ``next_obs``, ``done`` (a task's
    dataset); default, a fixed random dataset of 4,096 transitions."""
    obs_dim, act_dim = (data["obs"].shape[1], data["act"].shape[1]) if data else (11, 3)
    if data is None:
        g = torch.Generator().manual_seed(seed + 11)
        m = 4096
        data = {"obs": torch.randn(m, obs_dim, generator=g, dtype=torch.float64),
                "act": torch.rand(m, act_dim, generator=g, dtype=torch.float64) * 2 - 1,
                "rew": torch.randn(m, generator=g, dtype=torch.float64),
                "next_obs": torch.randn(m, obs_dim, generator=g, dtype=torch.float64),
                "done": (torch.rand(m, generator=g) < 0.05).double()}
    data = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in data.items()}
    size = data["obs"].shape[0]
    every = every or max(1, updates // 10)
    cases = [("special case: ood_actions = cql, b+ = alpha/2, b- = -alpha/2",
              {"ood_actions": "cql", "b_plus": alpha / 2, "b_minus": -alpha / 2}, True),
             ("deliberate break: b- = -alpha (b+ = alpha/2)",
              {"ood_actions": "cql", "b_plus": alpha / 2, "b_minus": -alpha}, False)]
    rows = []
    for name, over, must_equal in cases:
        cql, brs = _agents(seed, alpha, n, over, obs_dim, act_dim, hidden, batch)
        idx_gen = torch.Generator().manual_seed(seed + 23)
        curve, first_apart = [], None
        for k in range(1, updates + 1):
            idx = torch.randint(0, size, (batch,), generator=idx_gen)
            b = {key: v[idx] for key, v in data.items()}
            for agent in (cql, brs):
                torch.manual_seed(seed * 1_000_003 + k)
                agent.update(b)
            if k % every == 0 or k == updates:
                with torch.no_grad():
                    q = (cql.critic(b["obs"], b["act"]) - brs.critic(b["obs"], b["act"])).abs().max()
                    qs = cql.critic(b["obs"], b["act"]).abs().max()
                point = {"update": k, "critic": _relative(cql.critic, brs.critic),
                         "actor": _relative(cql.actor, brs.actor),
                         "alpha": float((cql.log_alpha - brs.log_alpha).detach().abs()), "q": float(q / qs)}
                curve.append(point)
                if first_apart is None and max(point["critic"], point["actor"]) > APART:
                    first_apart = k
        end = curve[-1]
        worst = max(max(p["critic"], p["actor"]) for p in curve)
        rows.append({"case": name, "must_equal": must_equal, "curve": curve, "worst": worst,
                     "end": max(end["critic"], end["actor"]), "first_apart": first_apart})
    ok = all(r["worst"] <= SAME for r in rows if r["must_equal"]) and \
        all(r["end"] > APART for r in rows if not r["must_equal"])
    return {"rows": rows, "updates": updates, "alpha": alpha, "n": n, "ok": ok, "size": size}


def _print_train(r: dict) -> bool:
    print(f"CQL(H) = BRS on a whole run: {r['updates']:,} updates of each agent, float64, same weights, minibatches "
          f"and draws ({r['size']:,} transitions, alpha = {r['alpha']}, {r['n']} + {r['n']} + {r['n']} actions)")
    print(f"  relative weight difference from CQL's, max |w_CQL - w_BRS| / max |w_CQL| (critic, actor), and of "
          f"Q(s, a) on the batch; the special case must stay <= {SAME:.0e}, the break must exceed {APART:.0e}")
    for row in r["rows"]:
        print(f"  {row['case']}")
        for p in row["curve"]:
            print(f"    update {p['update']:>7,}: critic {p['critic']:.2e}  actor {p['actor']:.2e}  "
                  f"log-alpha {p['alpha']:.2e}  Q {p['q']:.2e}")
        if row["must_equal"]:
            print(f"    largest: {row['worst']:.2e} {'(equal to float64 rounding)' if row['worst'] <= SAME else 'NOT EQUAL'}")
        else:
            print(f"    {'separated' if row['end'] > APART else 'NOT SEPARATED'}"
                  + (f" (beyond {APART:.0e} from update {row['first_apart']:,})" if row["first_apart"] else ""))
    return r["ok"]


def main(seed: int = 0, train: int = 0, data: dict | None = None) -> int:
    ok_agents = _print_agents(agents_run(seed))
    if train:
        print()
        ok_agents = _print_train(train_run(train, seed=seed, data=data)) and ok_agents
    print()
    r = run(seed)
    print("CQL(H) = BRS (PBRS paper sec. 4.3): critic gradients compared, float64")
    print(f"  {r['n_params']} critic parameters (2 critics), batch 64, 3 x 10 sampled actions, alpha = {r['alpha']}")
    print("  convention: 1/2 squared error (the paper's Eq. 7-8): b+ = alpha, b- = -alpha")
    print(f"  largest |gradient| component: {r['grad_scale']:.3e}; equality tolerance {r['tolerance']:.1e}")
    print()
    print(f"  {'case':<96} max |grad diff|")
    for name, diff, must_be_equal in r["rows"]:
        mark = ("equal" if diff <= r["tolerance"] else "NOT EQUAL") if must_be_equal else ""
        print(f"  {name:<96} {diff:.3e} {mark}")
    print()
    print(f"  loss values differ (only gradients are equal): |J_CQL - J_BRS| = {r['loss_value_gap']:.4f}")
    print("  equality holds when:")
    for c in CONDITIONS:
        print(f"    - {c}")
    ok = r["ok"] and ok_agents
    print("PASS" if ok else "FAIL: an equal case is not equal to float64 precision, or a breaking case does not break")
    return 0 if ok else 1


def _print_agents(r: dict) -> bool:
    print("CQL(H) = BRS on the agents that train: one update() each, float64, same weights, batch and samples")
    print(f"  CQL agent (alpha = {r['alpha']}, {r['n']} + {r['n']} + {r['n']} sampled actions) against BRS agents; "
          f"{r['n_params']} critic parameters")
    print(f"  largest |gradient| component {r['grad_scale']:.3e}; equality tolerance {r['tolerance']:.1e}")
    print(f"  {'case':<96} max |grad diff|  max |weight diff| after Adam")
    for name, dg, dw, must_equal in r["rows"]:
        mark = ("equal" if dg <= r["tolerance"] else "NOT EQUAL") if must_equal else ""
        print(f"  {name:<96} {dg:.3e}        {dw:.3e} {mark}")
    return r["ok"]
