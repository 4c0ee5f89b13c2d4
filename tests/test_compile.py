"""``--compile``: a compiled update computes what the eager one does, to float rounding, and
compiles a few graphs, not one per update. Random draws inside compiled networks (CQL's actor
samples) are eager's numbers (``fallback_random``).

SAC, TD3+BC, IQL and BC draw all their random numbers up front, so their whole update (losses,
gradients, Adam's step, targets) is one compiled graph; CQL draws inside its losses, so each of its networks is compiled on its own and
the draws stay eager's (``Agent.compile_update``). SAC runs with a BC warm-up of 2 updates and
TD3+BC with its actor step every second update, so both branches of each are compiled."""

import copy

import pytest
import torch
from torch._dynamo.utils import counters

from offline_rl_bench.algos import ALGORITHMS
from offline_rl_bench.core.agent import is_vectorizable
from offline_rl_bench.core.config import resolve
from tests.conftest import ACT, OBS, random_batch

B = 32


def _batch(seed):
    return random_batch(B, seed, act_bound=0.9)


# Every algorithm compiled whole, and CQL for the ones compiled network by network.
WHOLE = [n for n, cls in ALGORITHMS.items() if is_vectorizable(cls)]


@pytest.mark.parametrize("name", [*WHOLE, "cql"])
def test_compiled_update_matches_eager(name):
    cls = ALGORITHMS[name]
    over = {"hidden": [32, 32], "batch_size": B}
    if name == "sac":
        over["bc_warmup_steps"] = 2
    cfg, _ = resolve(cls.Config, name, "hopper-medium-replay-v2", over)
    torch.manual_seed(0)
    eager = cls(cfg, OBS, ACT)
    eager.horizon = 20  # IQL's cosine actor schedule moves its learning rate at every update
    compiled = copy.deepcopy(eager)
    assert compiled.compile_update(torch.device("cpu")), "no C++ compiler: torch.compile's CPU backend needs one"
    assert compiled.compiled_whole == (name in WHOLE) == (name != "cql")
    graphs, before = [], counters["stats"]["unique_graphs"]  # the count is the process's
    for i in range(8):
        b = _batch(i)
        torch.manual_seed(100 + i)
        m_eager = eager.update(b)
        torch.manual_seed(100 + i)
        m_compiled = compiled.update(b)
        assert m_eager.keys() == m_compiled.keys()
        for k in m_eager:
            torch.testing.assert_close(m_compiled[k], m_eager[k], rtol=1e-4, atol=1e-5, msg=f"{name} update {i}: {k}")
        for (key, p), q in zip(eager.named_parameters(), compiled.parameters(), strict=True):  # .grad as eager leaves it
            assert (p.grad is None) == (q.grad is None), f"{name} update {i}: {key}.grad"
            if p.grad is not None:
                torch.testing.assert_close(q.grad, p.grad, rtol=1e-4, atol=1e-5, msg=f"{name} update {i}: {key}.grad")
        graphs.append(counters["stats"]["unique_graphs"] - before)
    for (key, p), q in zip(eager.state_dict().items(), compiled.state_dict().values(), strict=True):
        if torch.is_tensor(p):
            torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-5, msg=f"{name}: {key}")
    assert graphs[0] >= 1, f"{name}: nothing was compiled"  # else the comparison above was eager against eager
    if compiled.compiled_whole:  # dynamo's own 0 and 1 specialisations, then one graph per branch taken
        assert graphs[-1] == graphs[4] <= 4, f"{name}: compiled graphs after each update {graphs}"
    else:  # one graph or more per network, compiled at its first call
        assert graphs[-1] == graphs[1] >= len(compiled.networks()) - 1, f"{name}: compiled graphs {graphs}"


def test_compiled_adam_step_is_torchs_adam():
    """The compiled update's Adam step (``core.agent.adam_step_``, with the scalars it is given,
    ``adam_scalars``, as float32 tensors) takes ``torch.optim.Adam(fused=True)``'s steps to float
    rounding: 30 steps, gradients from 1e-3 to 10, the learning rate changed midway."""
    from offline_rl_bench.core.agent import AdamGroup, adam_scalars, adam_step_

    g = torch.Generator().manual_seed(0)
    shapes = [(5, 7), (3,), ()]
    ref = [torch.nn.Parameter(torch.randn(s, generator=g)) for s in shapes]
    ours = [p.detach().clone() for p in ref]
    opt = torch.optim.Adam(ref, lr=3e-4, fused=True)
    group = AdamGroup("x", tuple("abc"), tuple(ours), tuple(torch.zeros_like(p) for p in ours),
                      tuple(torch.zeros_like(p) for p in ours), tuple(torch.zeros(()) for _ in ours), 0.9, 0.999, 1e-8)
    for t in range(1, 31):
        grads = [torch.randn(s, generator=g) * 10.0 ** (t % 5 - 3) for s in shapes]
        lr = 3e-4 if t <= 15 else 1e-3
        opt.param_groups[0]["lr"] = lr
        for p, gr in zip(ref, grads, strict=True):
            p.grad = gr.clone()
        opt.step()
        step_size, bc2_sqrt = (torch.tensor(x, dtype=torch.float32) for x in adam_scalars(group, t, lr))
        adam_step_(ours, grads, group, step_size, bc2_sqrt)
        for i, p in enumerate(ref):
            st = opt.state[p]
            torch.testing.assert_close(ours[i], p.detach(), rtol=1e-6, atol=1e-7, msg=f"step {t}: parameter {i}")
            torch.testing.assert_close(group.exp_avgs[i], st["exp_avg"], rtol=1e-6, atol=1e-9)
            torch.testing.assert_close(group.exp_avg_sqs[i], st["exp_avg_sq"], rtol=1e-6, atol=1e-12)
            assert float(group.steps[i]) == float(st["step"]) == t


@pytest.mark.parametrize("name", ["td3bc", "iql"])
def test_compiled_update_resumes_from_a_checkpoint(name):
    """A compiled agent that loads a checkpoint (written by an eager run, whose TD3+BC actor and
    critic have taken different numbers of Adam steps) goes on as the eager run does: the
    compiled step reads the loaded optimiser state and its step counts, not those it read
    before the load."""
    cls = ALGORITHMS[name]
    cfg, _ = resolve(cls.Config, name, "hopper-medium-replay-v2", {"hidden": [32, 32], "batch_size": B})
    torch.manual_seed(0)
    eager = cls(cfg, OBS, ACT)
    eager.horizon = 20
    compiled = copy.deepcopy(eager)
    assert compiled.compile_update(torch.device("cpu")) and compiled.compiled_whole
    for i in range(2):  # the compiled agent's own first updates, on other batches: state the load replaces
        compiled.update(_batch(50 + i))
    for i in range(3):
        torch.manual_seed(100 + i)
        eager.update(_batch(i))
    compiled.load_full_state(copy.deepcopy(eager.full_state()))
    for i in range(3, 8):
        b = _batch(i)
        torch.manual_seed(100 + i)
        m_eager = eager.update(b)
        torch.manual_seed(100 + i)
        m_compiled = compiled.update(b)
        for k in m_eager:
            torch.testing.assert_close(m_compiled[k], m_eager[k], rtol=1e-4, atol=1e-5, msg=f"{name} update {i}: {k}")
    for (key, p), q in zip(eager.state_dict().items(), compiled.state_dict().values(), strict=True):
        if torch.is_tensor(p):
            torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-5, msg=f"{name}: {key}")
    steps = [[float(st["step"]) for st in o.state.values()] for o in (eager.optimizer, compiled.optimizer)]
    assert steps[0] == steps[1]


def test_compiled_relu_has_autograds_gradient():
    """The ReLU that ``--compile`` traces (``nets.layers.relu``: grad * sign(out), so that the
    compiled graph saves no bool mask) gives autograd's ReLU gradient, zeros included."""
    from offline_rl_bench.nets.layers import relu

    x = torch.tensor([-2.0, -0.0, 0.0, 1e-30, 3.0], requires_grad=True)
    g = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    (torch.compile(relu, fullgraph=True)(x * 1.0) * g).sum().backward()
    compiled = x.grad.clone()
    x.grad = None
    (torch.relu(x) * g).sum().backward()
    assert torch.equal(compiled, x.grad) and torch.equal(compiled, torch.tensor([0.0, 0.0, 0.0, 4.0, 5.0]))


@pytest.mark.parametrize("name", ["sac", "td3bc"])
def test_compiled_bf16_keeps_the_td_term_in_fp32(name):
    """``--precision bf16 --compile``: inside the compiled update the TD term still runs in
    float32 (``nets.td_in_fp32``, an autocast-disabled region), in its backward too: the critic's
    gradient (for SAC and TD3+BC its TD term alone) is fp32's, while the actor's is bf16's."""
    cls = ALGORITHMS[name]
    cfg, _ = resolve(cls.Config, name, "hopper-medium-replay-v2", {"hidden": [64, 64], "batch_size": B})
    grads = {}
    for bf16, compile_ in ((False, False), (True, True)):
        torch.manual_seed(0)
        agent = cls(cfg, OBS, ACT)
        agent.num_updates = 1  # TD3+BC: an actor step
        agent.autocast_dtype = torch.bfloat16 if bf16 else None
        if compile_:
            assert agent.compile_update(torch.device("cpu")) and agent.compiled_whole
        before = counters["stats"]["unique_graphs"]
        torch.manual_seed(3)
        agent.update(_batch(0))
        assert (counters["stats"]["unique_graphs"] > before) == compile_, "the bf16 update was not compiled"
        grads[bf16] = {o: torch.cat([p.grad.reshape(-1) for p in ps]) for o, (ps, _) in agent.owners().items()}
    torch.testing.assert_close(grads[True]["critic"], grads[False]["critic"], rtol=1e-4, atol=1e-6)
    assert not torch.allclose(grads[True]["actor"], grads[False]["actor"], rtol=1e-3, atol=1e-5)


def test_compiled_update_refuses_a_parameter_its_owners_loss_does_not_reach():
    """Eager Adam skips a parameter whose gradient is None; the compiled step would not, so an
    owner with a parameter its loss never reaches fails to compile (the runner then goes on
    eager, as after any compile failure) instead of stepping it with a made-up gradient."""
    from offline_rl_bench.algos.bc import BC as BCAgent

    class Unreached(BCAgent):
        vectorizable = True

        def __init__(self, *a):
            super().__init__(*a)
            self.spare = torch.nn.Parameter(torch.zeros(3))

        def owners(self):
            return {"actor": ([*self.actor.parameters(), self.spare], self.cfg.actor_lr)}

    cfg, _ = resolve(BCAgent.Config, "bc", "hopper-medium-replay-v2", {"hidden": [16, 16], "batch_size": B})
    agent = Unreached(cfg, OBS, ACT)
    assert agent.compile_update(torch.device("cpu")) and agent.compiled_whole
    with pytest.raises(Exception, match="parameter spare gets no gradient"):
        agent.update(_batch(0))


def test_a_copy_of_a_compiled_agent_steps_itself_and_rereads_a_replaced_optimiser_state():
    """``copy.deepcopy`` of a compiled agent updates the copy, not the original; and an optimiser
    state loaded behind the compiled step's back (``optimizer.load_state_dict``) is what it steps."""
    cls = ALGORITHMS["td3bc"]
    cfg, _ = resolve(cls.Config, "td3bc", "hopper-medium-replay-v2", {"hidden": [16, 16], "batch_size": B})
    torch.manual_seed(0)
    agent = cls(cfg, OBS, ACT)
    assert agent.compile_update(torch.device("cpu"))
    agent.update(_batch(0))
    twin = copy.deepcopy(agent)
    before = {k: v.clone() for k, v in agent.state_dict().items() if torch.is_tensor(v)}
    twin.update(_batch(1))
    assert all(torch.equal(agent.state_dict()[k], v) for k, v in before.items())  # the original did not move
    assert not all(torch.equal(twin.state_dict()[k], v) for k, v in before.items())
    saved = copy.deepcopy(agent.optimizer.state_dict())  # after update 0: critic at step 1, actor at 0
    agent.update(_batch(1))  # an actor step: critic 2, actor 1
    agent.optimizer.load_state_dict(saved)  # new state tensors, back at critic 1, actor 0
    agent.update(_batch(2))  # a critic-only update, on the loaded tensors
    steps = sorted(float(agent.optimizer.state[p]["step"]) for p in (*agent.actor.parameters(),
                                                                      *agent.critic.parameters()))
    assert steps == [0.0] * 6 + [2.0] * 6
