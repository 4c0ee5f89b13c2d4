"""Seeds trained as one batched program (core/seedstack.py, ``--vectorize-seeds``) equal seeds
trained one by one, from the same seeds: metrics of every update, final weights and Adam state."""

from __future__ import annotations

import pytest
import torch

from offline_rl_bench.algos import ALGORITHMS
from offline_rl_bench.algos.sac import SACAgent
from offline_rl_bench.core.agent import is_vectorizable
from offline_rl_bench.core.config import resolve
from offline_rl_bench.core.seedstack import SeedStack, check_vectorizable
from offline_rl_bench.errors import ConfigError
from tests.conftest import random_batch

OBS, ACT, B = 11, 3, 16
TINY = {"hidden": [32, 32], "batch_size": B}
SEEDS = (0, 1, 2)
UPDATES = 12  # TD3's delayed actor steps and IQL's schedule both move within it
VECTORIZABLE = sorted(n for n, c in ALGORITHMS.items() if is_vectorizable(c))


def _batch(seed: int, i: int) -> dict:
    return random_batch(B, 100_000 * seed + i, obs_dim=OBS, act_dim=ACT)


def _agent(name: str, seed: int):
    cls = ALGORITHMS[name]
    cfg, _ = resolve(cls.Config, name, "hopper-medium-replay-v2", dict(TINY))
    torch.manual_seed(seed)
    agent = cls(cfg, OBS, ACT)
    agent.horizon = UPDATES
    return agent


def test_the_vectorizable_algorithms_are_the_sac_sized_ones():
    assert VECTORIZABLE == ["bc", "iql", "sac", "td3bc"]


@pytest.mark.parametrize("name", VECTORIZABLE)
def test_a_stack_of_seeds_equals_the_seeds_trained_one_by_one(name):
    alone = {}
    for s in SEEDS:
        a = _agent(name, s)
        alone[s] = (a, [{k: float(v) for k, v in a.update(_batch(s, i)).items()} for i in range(UPDATES)])
    agents, gens = [], []
    for s in SEEDS:
        agents.append(_agent(name, s))
        g = torch.Generator()
        g.set_state(torch.get_rng_state())  # where seed s's global generator stands after building its agent
        gens.append(g)
    stack = SeedStack(agents, gens)
    stacked = {s: [] for s in SEEDS}
    for i in range(UPDATES):
        for s, m in zip(SEEDS, stack.update([_batch(s, i) for s in SEEDS]), strict=True):
            stacked[s].append({k: float(v) for k, v in m.items()})
    for k, s in enumerate(SEEDS):
        ref, ref_metrics = alone[s]
        assert agents[k].num_updates == ref.num_updates == UPDATES
        for i, (x, y) in enumerate(zip(stacked[s], ref_metrics, strict=True)):
            assert x.keys() == y.keys()
            for key in x:
                assert x[key] == pytest.approx(y[key], rel=1e-4, abs=1e-5), f"seed {s}, update {i}, {key}"
        for (n, p), (_, q) in zip(agents[k].state_dict().items(), ref.state_dict().items(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5, msg=f"seed {s}: {n}")
        for st_a, st_b in zip(agents[k].optimizer.state.values(), ref.optimizer.state.values(), strict=True):
            torch.testing.assert_close(st_a["exp_avg_sq"], st_b["exp_avg_sq"], rtol=1e-3, atol=1e-9)
            assert float(st_a["step"]) == float(st_b["step"])
    # the seeds did differ from each other: the stack did not train one seed three times
    assert stacked[0][-1] != stacked[1][-1]


def test_algorithms_that_draw_inside_their_hooks_are_refused_with_the_reason():
    with pytest.raises(ConfigError, match="cql cannot train its seeds as one batched program"):
        check_vectorizable(ALGORITHMS["cql"], "cql")
    with pytest.raises(ConfigError, match="vectorizable: bc, td3bc, iql, sac"):
        SeedStack([_agent("pbrs", 0)], [torch.Generator()])


def test_an_undeclared_random_draw_fails_loudly_instead_of_diverging_from_separate_runs():
    class Undeclared(SACAgent):  # claims vectorizable but declares none of its draws
        vectorizable = True

        def noise_shapes(self, batch_size):
            return []

    cfg, _ = resolve(SACAgent.Config, "sac", "hopper-medium-replay-v2", dict(TINY))
    agents = [Undeclared(cfg, OBS, ACT) for _ in SEEDS]
    stack = SeedStack(agents, [torch.Generator() for _ in SEEDS])
    with pytest.raises(RuntimeError, match="randomness"):
        stack.update([_batch(s, 0) for s in SEEDS])


def test_a_stack_needs_agents_at_the_same_update_with_the_same_settings():
    a, b = _agent("td3bc", 0), _agent("td3bc", 1)
    b.update(_batch(1, 0))
    with pytest.raises(ValueError, match="same update"):
        SeedStack([a, b], [torch.Generator(), torch.Generator()])
    cls = ALGORITHMS["td3bc"]
    cfg, _ = resolve(cls.Config, "td3bc", "hopper-medium-replay-v2", {**TINY, "alpha": 1.0})
    with pytest.raises(ValueError, match="class and settings"):
        SeedStack([_agent("td3bc", 0), cls(cfg, OBS, ACT)], [torch.Generator(), torch.Generator()])


# -- end to end: bench run --vectorize-seeds ---------------------------------------------------------
RUN = ["--steps", "300", "--eval-every", "100", "--eval-episodes", "2", "--log-every", "50", "--seeds", "0,1,2",
       "--no-progress", "--set", "hidden=[32,32]", "--set", "batch_size=32"]


@pytest.fixture
def tiny_file(tmp_path):
    from tests.conftest import synthetic_arrays, write_h5

    return write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))


def _records(runs, algo: str, seed: int) -> list[dict]:
    from offline_rl_bench.records import read_records

    return read_records(runs / "hopper_tiny-v2" / algo / f"seed{seed}" / "metrics.jsonl")


def _assert_same_records(a: list[dict], b: list[dict], rel: float) -> None:
    assert [(r["type"], r["step"]) for r in a] == [(r["type"], r["step"]) for r in b]
    for x, y in zip(a, b, strict=True):
        for k, v in x.items():
            if isinstance(v, float) and "steps_per_s" not in k:
                assert v == pytest.approx(y[k], rel=rel, abs=1e-4), f"{x['type']} step {x['step']}: {k}"


@pytest.mark.parametrize("algo", ["td3bc", "sac"])
def test_bench_run_vectorize_seeds_writes_the_runs_a_run_alone_writes(tmp_path, tiny_file, algo):
    from offline_rl_bench.cli import main

    assert main(["run", "--algo", algo, "--dataset", str(tiny_file), "--runs-dir", str(tmp_path / "one"), *RUN]) == 0
    assert main(["run", "--algo", algo, "--dataset", str(tiny_file), "--runs-dir", str(tmp_path / "vec"),
                 "--vectorize-seeds", *RUN]) == 0
    for s in SEEDS:
        one, vec = _records(tmp_path / "one", algo, s), _records(tmp_path / "vec", algo, s)
        # the first train record (50 updates) to float tolerance; later ones drift apart as
        # batched and separate matmuls round differently and training amplifies it
        _assert_same_records(vec[:1], one[:1], rel=1e-4)
        _assert_same_records(vec, one, rel=2e-2)
        assert (tmp_path / "vec" / "hopper_tiny-v2" / algo / f"seed{s}" / "checkpoint.pt").exists()


def test_a_cut_stacked_run_resumes_stacked_or_alone(tmp_path, tiny_file, monkeypatch):
    from offline_rl_bench.cli import main

    args = ["run", "--algo", "td3bc", "--dataset", str(tiny_file), *RUN]
    assert main([*args, "--runs-dir", str(tmp_path / "full"), "--vectorize-seeds"]) == 0
    real, calls = SeedStack.update, {"n": 0}

    def cut(self, batches):
        calls["n"] += 1
        if calls["n"] == 251:  # after the checkpoints at 200
            raise KeyboardInterrupt
        return real(self, batches)

    monkeypatch.setattr(SeedStack, "update", cut)
    for d in ("b", "c"):
        calls["n"] = 0
        assert main([*args, "--runs-dir", str(tmp_path / d), "--vectorize-seeds"]) == 130  # "interrupted"
        assert [r["step"] for r in _records(tmp_path / d, "td3bc", 2) if r["type"] == "eval"] == [100, 200]
    monkeypatch.setattr(SeedStack, "update", real)
    assert main([*args, "--runs-dir", str(tmp_path / "b"), "--vectorize-seeds"]) == 0  # resumed as a stack
    assert main([*args, "--runs-dir", str(tmp_path / "c")]) == 0  # resumed one by one
    for s in SEEDS:
        full = _records(tmp_path / "full", "td3bc", s)
        _assert_same_records(_records(tmp_path / "b", "td3bc", s), full, rel=1e-6)
        _assert_same_records(_records(tmp_path / "c", "td3bc", s), full, rel=2e-2)


def test_vectorize_seeds_refuses_what_it_cannot_do(tmp_path, tiny_file, capsys):
    from offline_rl_bench.cli import main

    base = ["run", "--dataset", str(tiny_file), "--runs-dir", str(tmp_path), "--vectorize-seeds", *RUN]
    assert main([*base, "--algo", "td3bc,cql"]) == 2
    assert "cql cannot train its seeds as one batched program" in capsys.readouterr().err
    for extra in (["--jobs", "2"], ["--compile"]):
        assert main([*base, "--algo", "td3bc", *extra]) == 2
        assert "choose one" in capsys.readouterr().err
    assert not any(tmp_path.rglob("config.json"))  # refused before anything ran


def test_seeds_that_resume_from_different_updates_are_trained_one_by_one(tmp_path, tiny_file, capsys):
    from offline_rl_bench.cli import main

    def run(d, steps, seeds, *extra):
        return main(["run", "--algo", "td3bc", "--dataset", str(tiny_file), "--runs-dir", str(tmp_path / d),
                     "--steps", str(steps), "--seeds", seeds, "--eval-every", "100", "--eval-episodes", "2",
                     "--log-every", "50", "--no-progress", "--set", "hidden=[32,32]", "--set", "batch_size=32", *extra])

    for d, extra in (("one", ()), ("vec", ("--vectorize-seeds",))):
        assert run(d, 100, "0") == 0  # seed 0 trained to 100 first, then both seeds to 300
        capsys.readouterr()
        assert run(d, 300, "0,1", *extra) == 0
    assert "resume from different updates ([0, 100]); training them one by one" in capsys.readouterr().err
    for s in (0, 1):
        _assert_same_records(_records(tmp_path / "vec", "td3bc", s), _records(tmp_path / "one", "td3bc", s), rel=1e-6)


def test_a_refused_seed_leaves_the_other_seeds_folders_as_they_were(tmp_path, tiny_file, capsys):
    from offline_rl_bench.cli import main

    def run(*extra):
        return main(["run", "--algo", "td3bc", "--dataset", str(tiny_file), "--runs-dir", str(tmp_path),
                     "--vectorize-seeds", *RUN, *extra])

    assert main(["run", "--algo", "td3bc", "--dataset", str(tiny_file), "--runs-dir", str(tmp_path),
                 "--steps", "100", "--eval-every", "100", "--eval-episodes", "2", "--seeds", "1", "--no-progress",
                 "--set", "hidden=[32,32]", "--set", "batch_size=32", "--set", "alpha=5.0"]) == 0
    seed0 = tmp_path / "hopper_tiny-v2" / "td3bc" / "seed0"
    assert run() == 2  # seed 1's folder holds a run with alpha 5.0
    assert "different alpha (5.0 there, 2.5 here)" in capsys.readouterr().err
    assert not (seed0 / "config.json").exists() and not (seed0 / "metrics.jsonl").exists()


def test_restart_moves_no_folder_aside_while_another_seeds_folder_is_busy(tmp_path, tiny_file, capsys):
    from offline_rl_bench.cli import main
    from offline_rl_bench.runner import FolderLock

    args = ["run", "--algo", "td3bc", "--dataset", str(tiny_file), "--runs-dir", str(tmp_path), "--vectorize-seeds",
            *RUN]
    assert main(args) == 0
    folders = [tmp_path / "hopper_tiny-v2" / "td3bc" / f"seed{s}" for s in SEEDS]
    with FolderLock(folders[2]):  # another writer holds seed 2
        assert main([*args, "--restart"]) == 75  # cut: another writer holds it (not a failure)
    assert "another process" in capsys.readouterr().err
    assert all((f / "checkpoint.pt").exists() for f in folders)
    assert not list(folders[0].parent.glob("*.old-*"))


def test_stacked_runs_say_so_and_share_the_stacks_rates(tmp_path, tiny_file):
    import json

    from offline_rl_bench.cli import main

    assert main(["run", "--algo", "bc", "--dataset", str(tiny_file), "--runs-dir", str(tmp_path), "--vectorize-seeds",
                 *RUN]) == 0
    recs = {s: [r for r in _records(tmp_path, "bc", s) if r["type"] == "train"] for s in SEEDS}
    for s in SEEDS:
        cfg = json.loads((tmp_path / "hopper_tiny-v2" / "bc" / f"seed{s}" / "config.json").read_text())
        assert cfg["seed_stack"] == [0, 1, 2]
        assert all(r["seed_stack"] == [0, 1, 2] for r in recs[s])
    # one clock for the stack: every seed advances at the stack's rate, whichever seed was evaluating
    last = [recs[s][-1]["update_steps_per_s"] for s in SEEDS]
    assert max(last) < 1.2 * min(last)
