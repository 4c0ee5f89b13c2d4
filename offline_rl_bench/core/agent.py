"""The Agent base class: one optimiser, one backward pass, namespaced metrics.

An agent declares its trainable parts as *owners* (``"actor"``, ``"critic"``, ``"alpha"``,
``"behavior"`` ...), each a list of parameters with its learning rate, and computes one loss per
owner in :meth:`losses`. A loss may only move its owner's parameters: values from other networks
enter it detached (or, for the actor's Q term, through the critic evaluated with detached
weights). That contract, checked by ``tests/test_contract.py``, is what lets :meth:`update` sum the
losses and run a single backward pass and a single fused Adam step (``torch.optim.Adam(fused=True)``:
one kernel per parameter group on CPU and CUDA instead of foreach's op-by-op loop; the same
arithmetic to float rounding).

``update`` returns detached 0-dim tensors keyed ``"<part>/<name>"`` and never logs or syncs: the
runner decides when to read them.
"""

from __future__ import annotations

import contextlib
import copy
import math
import shutil
import sys
from typing import NamedTuple

import numpy as np
import torch
from torch import nn


class CompileUnsupported(RuntimeError):
    """What ``--compile`` cannot compile for this agent, found before the compiled update changed
    anything (when tracing it, or in :meth:`Agent._adam_view`): the runner goes on eager."""


class Agent(nn.Module):
    #: Filled by subclasses; used by the registry and the CLI.
    name: str = ""
    Config: type = None  # type: ignore[assignment]
    #: Whether batches carry ``next_act``, the dataset's action at s' (ReBRAC).
    needs_next_actions: bool = False
    #: Whether seeds of this algorithm can train as one batched program (``--vectorize-seeds``,
    #: core/seedstack.py). Read from each class's own body (:func:`is_vectorizable`), never
    #: inherited: a subclass may draw random numbers the stack would not reproduce, so it
    #: declares it again once its draws all come from :meth:`noise_shapes`.
    vectorizable: bool = False

    def __init__(self, cfg, obs_dim: int, act_dim: int):
        super().__init__()
        self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
        self.num_updates = 0  # a Python int (no device sync); saved via get_extra_state
        self._opt: torch.optim.Optimizer | None = None
        #: Main-phase updates of the run (set by the runner from the protocol): the horizon of
        #: learning-rate schedules (IQL's cosine actor schedule). None: no schedule applies.
        self.horizon: int | None = None
        #: The autocast type of the update's forward pass (``--precision bf16``: torch.bfloat16,
        #: set by the runner); None: no autocast of the agent's own (float32, or whatever autocast
        #: the caller has entered). See :meth:`forward`.
        self.autocast_dtype: torch.dtype | None = None
        #: ``--compile`` of an agent compiled whole (:meth:`compile_update`): the compiled update step.
        self._whole_step = None
        #: The optimiser's groups as the compiled step reads them (:meth:`_adam_view`) and each
        #: group's Adam step count, kept on the host; None until its first compiled update.
        self._adam_groups: tuple[AdamGroup, ...] | None = None
        self._adam_counts: list[int] = []

    # -- what subclasses provide -------------------------------------------------------------
    def owners(self) -> dict[str, tuple[list[nn.Parameter], float]]:
        """owner name -> (parameters, learning rate)."""
        raise NotImplementedError

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Main-phase losses, one per owner that steps now, and metrics."""
        raise NotImplementedError

    def pretrain_losses(self, batch):
        """Losses of the pretraining phase (extra models); only agents with pretrain_steps > 0."""
        raise NotImplementedError

    def noise_shapes(self, batch_size: int) -> list[tuple[int, ...]]:
        """The standard-normal draws of the next update, in order, for agents that draw all of
        theirs up front (:attr:`vectorizable`). :meth:`update` draws them from torch's global
        generator and passes them as ``batch["noise"]``; a seed stack draws each seed's from
        that seed's generator, so both give the same numbers. []: the agent draws inside its
        losses, if at all."""
        return []

    def attach_data(self, buffer) -> None:
        """Called by the runner once, before any update (and before a checkpoint is loaded), with the
        dataset on the training device (a ``TensorBuffer``): agents that use more of the data
        than the minibatches keep a reference (MOPO: its held-out split and rollout starts)."""

    def after_step(self) -> None:
        """Called after each optimiser step (target-network updates)."""

    def lr_factors(self) -> dict[str, float]:
        """owner -> factor on its base learning rate for this update ({}: constant rates)."""
        return {}

    def policy(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic evaluation action for (normalised) observations."""
        raise NotImplementedError

    def sample_action(self, obs: torch.Tensor) -> torch.Tensor:
        """a_hat ~ pi(.|s) (the deterministic action for deterministic actors)."""
        return self.policy(obs)

    def q_value(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor | None:
        """The Q the policy maximises, (..., B); None for agents without a critic."""
        return None

    @torch.no_grad()
    def diagnostics(self, batch: dict[str, torch.Tensor], ood_samples: int = 10) -> dict[str, torch.Tensor]:
        """The properties of PBRS paper sec. 5.3 (Figure 1), off the hot path:

        - ``policy/action_dist``: E_(s,a)~D, a_hat~pi(.|s) ||a_hat - a||^2 (and its per-state
          values, ``policy/action_dist_values``, for the histograms);
        - ``q/value_gap``: E_(s,a)~D [Q(s, a) - E_a_ood Q(s, a_ood)], a_ood drawn half from
          U(-1, 1) and half from pi.
        """
        obs, act = batch["obs"], batch["act"]
        dist = ((self.sample_action(obs) - act) ** 2).sum(-1)
        out = {"policy/action_dist": dist.mean(), "policy/action_dist_values": dist}
        q_data = self.q_value(obs, act)
        if q_data is not None:
            half = ood_samples // 2
            uni = torch.rand(half, *act.shape, device=act.device) * 2 - 1
            pi = torch.stack([self.sample_action(obs) for _ in range(ood_samples - half)])
            q_ood = self.q_value(obs.expand(ood_samples, *obs.shape), torch.cat([uni, pi]))
            out["q/value_gap"] = (q_data - q_ood.mean(0)).mean()
        return out

    # -- shared machinery --------------------------------------------------------------------
    @property
    def optimizer(self) -> torch.optim.Optimizer:
        if self._opt is None:
            groups = [{"params": ps, "lr": lr, "base_lr": lr, "name": name} for name, (ps, lr) in self.owners().items()]
            self._opt = torch.optim.Adam(groups, fused=True)
        return self._opt

    def _use_fused_adam(self) -> None:
        """Loading an optimizer state restores the saved groups' settings, including how Adam ran
        (``foreach`` in checkpoints written before fused Adam): keep the fused step, whose step
        counts live on the parameters' device."""
        opt = self.optimizer
        for g in opt.param_groups:
            g["foreach"], g["fused"] = None, True
        for p, st in opt.state.items():
            if torch.is_tensor(st.get("step")):
                st["step"] = st["step"].to(device=p.device, dtype=torch.float32)

    @property
    def in_pretraining(self) -> bool:
        return self.num_updates < self.cfg.pretrain_steps

    def forward(self, batch: dict[str, torch.Tensor]):
        """(losses by owner, metrics) of the next update: the pretraining or the main-phase losses
        (the module call that ``torch.func.functional_call`` runs for a seed stack).

        With :attr:`autocast_dtype` set, the losses are computed under autocast and nothing else
        is: the backward pass runs after this returns, outside it, so each backward op takes the
        types of its forward op (PyTorch's AMP guidance: autocast wraps the forward pass only).
        Under an autocast that also wrapped ``backward()``, autocast would recast the backward
        matmuls of float32 regions (the TD term, ``nets.td_in_fp32``) to bf16: 0.2% relative error
        on those gradients, measured (``tests/test_precision.py``)."""
        with self._forward_autocast(batch["obs"].device):
            return self.pretrain_losses(batch) if self.in_pretraining else self.losses(batch)

    def _forward_autocast(self, device: torch.device):
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device.type, dtype=self.autocast_dtype)

    def draw_noise(self, batch_size: int, device, generator: torch.Generator | None = None) -> tuple:
        """The next update's :meth:`noise_shapes` draws (from ``generator``, or the global one)."""
        shapes = [] if self.in_pretraining else self.noise_shapes(batch_size)
        return tuple(torch.randn(s, device=device, generator=generator) for s in shapes)

    def update(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """One gradient step on every loss; returns detached metrics. ``generator``: where the
        :meth:`noise_shapes` draws come from (default: torch's global generator)."""
        noise = self.draw_noise(len(batch["obs"]), batch["obs"].device, generator)
        if noise:
            batch = {**batch, "noise": noise}
        if self._whole_step is not None:
            return self._compiled_update(batch)
        losses, metrics = self(batch)
        opt = self.optimizer
        opt.zero_grad(set_to_none=True)
        sum(losses.values()).backward()
        self.apply_step()
        return {k: v.detach() for k, v in metrics.items()}

    def apply_step(self) -> None:
        """The optimiser step on the gradients in ``.grad`` (learning-rate factors first), the
        after-step hook (targets) and the update count."""
        pre = self.in_pretraining
        self._set_learning_rates()
        self.optimizer.step()
        if not pre:
            self.after_step()
        self.num_updates += 1

    def _set_learning_rates(self) -> None:
        """Each group's learning rate for this update: its base rate times :meth:`lr_factors`."""
        factors = {} if self.in_pretraining else self.lr_factors()
        if factors:
            for g in self.optimizer.param_groups:
                if g["name"] in factors:
                    g["lr"] = g["base_lr"] * factors[g["name"]]

    # -- --compile of a whole update ---------------------------------------------------------
    def _adam_view(self) -> tuple[AdamGroup, ...]:
        """The optimiser's groups as the compiled step reads them: each group's parameters with
        their Adam state, built at the first compiled update and again whenever the optimiser's
        state tensors were replaced (a checkpoint loaded, ``optimizer.load_state_dict``). State that Adam has not made yet (an owner
        that has not stepped) is made here as Adam makes it: zeros, at step 0. The step counts
        are read once, here, and then kept on the host."""
        opt = self.optimizer
        if self._adam_groups is not None and not all(
                opt.state[g.params[0]].get("exp_avg") is g.exp_avgs[0] for g in self._adam_groups):
            self._adam_groups = None  # the optimiser's state was replaced (a load_state_dict, a new optimiser)
        if self._adam_groups is None:
            names = {id(p): n for n, p in self.named_parameters()}
            groups, counts = [], []
            for g in opt.param_groups:
                if g["weight_decay"] or g["amsgrad"] or g["maximize"]:
                    raise CompileUnsupported(f"the compiled update's Adam has no weight decay, amsgrad or maximize "
                                             f"(group {g['name']!r})")
                ps = tuple(g["params"])
                for q in ps:
                    st = opt.state[q]
                    if not st:
                        st["step"] = torch.zeros((), dtype=torch.float32, device=q.device)
                        st["exp_avg"] = torch.zeros_like(q, memory_format=torch.preserve_format)
                        st["exp_avg_sq"] = torch.zeros_like(q, memory_format=torch.preserve_format)
                steps = {int(opt.state[q]["step"]) for q in ps}
                if len(steps) != 1:
                    raise CompileUnsupported(f"Adam group {g['name']!r}: its parameters are at different steps "
                                             f"{sorted(steps)}")
                groups.append(AdamGroup(g["name"], tuple(names[id(q)] for q in ps), ps,
                                        tuple(opt.state[q]["exp_avg"] for q in ps),
                                        tuple(opt.state[q]["exp_avg_sq"] for q in ps),
                                        tuple(opt.state[q]["step"] for q in ps), *g["betas"], g["eps"]))
                counts.append(steps.pop())
            self._adam_groups, self._adam_counts = tuple(groups), counts
        return self._adam_groups

    def _compiled_update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One update through the compiled whole step (:meth:`_step_graph`). Adam's scalars for
        the coming step, lr / (1 - beta1^t) and sqrt(1 - beta2^t), are computed here on the host in
        double precision (as torch's fused Adam computes them) from the host's step counts, and
        passed in as one small tensor: inside the graph, inductor would recompute the powers once
        per vector of every parameter (1 ms of a 5 ms TD3+BC update, measured)."""
        groups = self._adam_view()
        self._set_learning_rates()
        lrs = [g["lr"] for g in self.optimizer.param_groups]
        vals = [x for g, n, lr in zip(groups, self._adam_counts, lrs, strict=True) for x in adam_scalars(g, n + 1, lr)]
        device = groups[0].params[0].device
        scalars = torch.tensor(vals, dtype=torch.float32).view(len(groups), 2)
        if device.type != "cpu":  # pinned, so that the copy does not wait for the device
            scalars = scalars.pin_memory().to(device, non_blocking=True)
        with torch.no_grad():  # the graph takes its own gradients (torch.autograd.grad), under enable_grad
            metrics, grads, stepped = self._whole_step(self, batch, scalars)
        for i, g in enumerate(groups):
            if g.name in stepped:
                self._adam_counts[i] += 1
            for q, gr in zip(g.params, grads[i] or [None] * len(g.params), strict=True):
                q.grad = gr  # as an eager update leaves them (None: the owner did not step)
        self.num_updates += 1
        return metrics

    def _step_graph(self, batch: dict[str, torch.Tensor], scalars: torch.Tensor):
        """The whole update as one function for ``torch.compile``, written as the eager update
        is: the losses (:meth:`forward`), the gradients of their sum with respect to the
        parameters of the owners whose losses are present (``torch.autograd.grad``, which dynamo
        traces into the graph: ``trace_autograd_ops``), Adam's step on those owners
        (:func:`adam_step_`) and :meth:`after_step` (targets). Returns the metrics, each group's
        gradients (None for a group that did not step) and the names of the groups that stepped."""
        groups = self._adam_groups
        # the parameters from the modules, not from the groups (which hold the same tensors): read
        # through two paths, dynamo would check at every call that both are still one tensor
        named = dict(self.named_parameters())
        with torch.enable_grad():
            losses, metrics = self(batch)
            stepped = [g for g in groups if g.name in losses]
            params = [named[n] for g in stepped for n in g.names]
            grads = torch.autograd.grad(sum(losses.values()), params, allow_unused=True)
        if any(gr is None for gr in grads):  # known when tracing: compiling fails, the run goes on eager
            unused = [n for g in stepped for n in g.names][[gr is None for gr in grads].index(True)]
            raise CompileUnsupported(f"the compiled update: parameter {unused} gets no gradient from its owner's "
                                     f"loss (eager Adam skips it; the compiled step does not)")
        out, at = [], 0
        for i, g in enumerate(groups):
            if g.name not in losses:
                out.append(None)
                continue
            part = slice(at, at + len(g.names))
            at = part.stop
            adam_step_(params[part], list(grads[part]), g, scalars[i, 0], scalars[i, 1])
            out.append(list(grads[part]))
        if not self.in_pretraining:
            self.after_step()
        return {k: v.detach() for k, v in metrics.items()}, out, tuple(g.name for g in stepped)

    def networks(self) -> list[nn.Module]:
        """The agent's direct sub-networks (actor, critics, targets, extra models)."""
        return [m for m in self.children() if any(True for _ in m.parameters())]

    @property
    def compiled_whole(self) -> bool:
        """Whether the whole update runs compiled (:meth:`compile_update` on an agent of
        :data:`COMPILE_WHOLE`)."""
        return self._whole_step is not None

    def compile_update(self, device: torch.device) -> bool:
        """``torch.compile`` the update, in place (parameters, state-dict keys and checkpoints
        stay as they are). Returns whether anything was compiled; on a CPU without a C++ compiler (inductor needs one) nothing is, with a
        warning. A failure to compile (dynamo's and inductor's errors, :class:`CompileUnsupported`),
        at whichever update a new graph is compiled, is caught by the runner, which calls
        :meth:`eager_update` and repeats that update eager, from the same random state.

        - Agents whose random draws all come up front (:attr:`vectorizable`: SAC, TD3+BC, IQL,
          BC): the whole update as one graph (:meth:`_step_graph`): every loss and its
          metrics, their gradients (``torch.autograd.grad``), Adam's step (:func:`adam_step_`) and
          the target updates, so that inductor fuses the element-wise work between the matmuls,
          each parameter's Adam step into the kernel that makes its gradient, and no Python,
          autograd engine or optimiser code runs between kernels. The draws stay eager's, so
          the compiled update computes what the eager one does, to float rounding, and leaves
          the gradients in ``.grad`` as it does. The update count is read as a dynamic
          integer: the update-count branches (TD3's actor step, the BC warm-up) give one graph
          per branch taken, not one per update.
        - Agents that draw inside their losses (CQL, BRS, PBRS ...): every network on its own
          (the loss code stays eager, and its update-count branches with it). Draws inside
          compiled networks run aten's kernels (``fallback_random``), so they are the numbers
          an eager run draws from torch's generator.
        """
        if device.type == "cpu" and not any(shutil.which(c) for c in ("c++", "g++", "clang++")):
            print("--compile: no C++ compiler on this machine (torch.compile's CPU backend needs one); "
                  "running eager", file=sys.stderr)
            return False
        # One compiled agent at a time per process: the code compiled for earlier agents (the runs
        # before this one in a multi-algorithm or multi-seed `bench run`) is dropped. Kept, it
        # counted against dynamo's recompile limit (8 graphs per function: the networks' forward
        # code is shared by every agent), which a `--algo cql,brs,pbrs,td3bc,sac` run reached
        # within its third algorithm, after which the networks' new shapes ran eager.
        torch._dynamo.reset()
        # Random draws inside compiled code (the actor's samples in CQL's compiled actor) come
        # from torch's generator through aten's own kernels, the numbers an eager run draws;
        # inductor's default draws its own (seeded from torch's generator, but other numbers:
        # a compiled CQL run was another random stream than the eager one of the same seed).
        import torch._inductor.config as inductor_config

        inductor_config.fallback_random = True
        # On the CPU, the compiled graphs' wrapper (the code that allocates buffers and calls each
        # kernel) is C++ rather than Python: 4-5% of a compiled TD3+BC or IQL update (4.31 against
        # 4.05 ms, 5.92 against 5.61), for a slower first compile (about 10 s more with an empty
        # inductor cache). Off on other devices. Set for the process, over TORCHINDUCTOR_CPP_WRAPPER.
        inductor_config.cpp_wrapper = device.type == "cpu"
        whole = compile_mode(type(self)) == COMPILE_WHOLE
        # The agent's integer attributes (num_updates) are read as dynamic integers, not baked into
        # the graph: dynamo's default for module attributes recompiled at every update until its
        # limit of 8, then ran eager; and from the first compile, not after one specialised graph
        # (dynamo's automatic dynamic). Set for the process (one compiled agent at a time, as
        # above), and off for agents compiled network by network, whose graphs then keep their
        # specialised sizes. (Entering a config patch around each call instead cost 46 µs an update.)
        torch._dynamo.config.allow_unspec_int_on_nn_module = whole
        # torch.autograd.grad inside the compiled update (_step_graph) traced into its graph, not a
        # graph break: 5% of a TD3+BC update against torch.func.grad over functional_call (4.67
        # against 4.92 ms, one process), whose guards on the functional machinery cost the rest
        torch._dynamo.config.trace_autograd_ops = whole
        torch.compiler.config.dynamic_sources = "L['self'].num_updates" if whole else ""
        if whole:
            self._adam_groups = None  # its host step counts are read again: eager steps may have come between
            # the function, not the bound method: a copy of the agent (copy.deepcopy) then steps itself
            self._whole_step = torch.compile(type(self)._step_graph)
        else:
            for m in self.networks():
                m.compile()
        return True

    def eager_update(self) -> None:
        """Undo :meth:`compile_update`."""
        self._whole_step = None
        for m in self.networks():
            m._compiled_call_impl = None

    def get_extra_state(self):
        return {"num_updates": self.num_updates}

    def set_extra_state(self, state) -> None:
        self.num_updates = int(state["num_updates"])

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        device = next(self.parameters()).device
        return self.policy(torch.as_tensor(obs, dtype=torch.float32, device=device)).cpu().numpy()

    def full_state(self) -> dict:
        """Networks, targets, counters and optimiser state: everything needed to resume."""
        return {"model": self.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_full_state(self, state: dict) -> None:
        self.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self._use_fused_adam()  # (the compiled step's view of the state is rebuilt: _adam_view)


class AdamGroup(NamedTuple):
    """One optimiser group as the compiled update steps it (:meth:`Agent._adam_view`): the
    parameters (and their names in the agent), Adam's state tensors for each, and its settings."""

    name: str
    names: tuple[str, ...]
    params: tuple[nn.Parameter, ...]
    exp_avgs: tuple[torch.Tensor, ...]
    exp_avg_sqs: tuple[torch.Tensor, ...]
    steps: tuple[torch.Tensor, ...]
    beta1: float
    beta2: float
    eps: float


def adam_scalars(group: AdamGroup, step: int, lr: float) -> tuple[float, float]:
    """Adam's scalars at step ``step`` (counted from 1), in double precision on the host as
    torch's fused Adam computes them: the step size lr / (1 - beta1^t) and sqrt(1 - beta2^t)."""
    return lr / (1 - group.beta1 ** step), math.sqrt(1 - group.beta2 ** step)


def adam_step_(params: list[torch.Tensor], grads: list[torch.Tensor], group: AdamGroup, step_size: torch.Tensor,
               bias_correction2_sqrt: torch.Tensor) -> None:
    """Adam's step on one group's ``params`` (``group.params``), in place, as ``torch.optim.Adam`` takes it (no weight decay,
    amsgrad or maximize): m <- beta1 m + (1 - beta1) g, v <- beta2 v + (1 - beta2) g^2,
    p <- p - step_size m / (sqrt(v) / sqrt(1 - beta2^t) + eps), step_size = lr / (1 - beta1^t), and
    the step count + 1. Written in foreach ops for the compiled update (:meth:`Agent._step_graph`),
    where inductor fuses each parameter's step into the kernel that computes its gradient;
    ``tests/test_compile.py`` checks it against ``torch.optim.Adam(fused=True)``."""
    torch._foreach_add_(group.steps, 1)
    torch._foreach_lerp_(group.exp_avgs, grads, 1 - group.beta1)
    torch._foreach_mul_(group.exp_avg_sqs, group.beta2)
    torch._foreach_addcmul_(group.exp_avg_sqs, grads, grads, 1 - group.beta2)
    denom = torch._foreach_sqrt(group.exp_avg_sqs)
    torch._foreach_div_(denom, bias_correction2_sqrt)
    torch._foreach_add_(denom, group.eps)
    update = torch._foreach_div(group.exp_avgs, denom)
    torch._foreach_mul_(update, step_size)
    torch._foreach_sub_(params, update)


#: What ``--compile`` compiles (:meth:`Agent.compile_update`), as config.json's ``compile_detail`` says.
COMPILE_WHOLE = ("the whole update as one graph: losses, their gradients, Adam's step and the "
                 "targets; random draws up front, eager")
COMPILE_NETWORKS = "each network on its own; the loss code and its update-count branches eager"


def compile_mode(cls: type) -> str:
    """What ``--compile`` compiles for agents of ``cls``: :data:`COMPILE_WHOLE` for those whose
    draws all come up front (:attr:`Agent.vectorizable`), else :data:`COMPILE_NETWORKS`."""
    return COMPILE_WHOLE if is_vectorizable(cls) else COMPILE_NETWORKS


def is_vectorizable(cls: type) -> bool:
    """Whether ``cls`` itself declares ``vectorizable = True`` (see :attr:`Agent.vectorizable`)."""
    return bool(cls.__dict__.get("vectorizable", False))


def make_target(net: nn.Module) -> nn.Module:
    """A frozen copy of ``net`` for Polyak-averaged targets."""
    target = copy.deepcopy(net)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source, over all parameters at once."""
    t, s = list(target.parameters()), list(source.parameters())
    torch._foreach_lerp_(t, s, tau)
