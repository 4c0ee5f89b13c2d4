"""Replicas regenerate to the bytes their policy folders ship: the drift test that CI runs on a
fresh install. For every shipped env and replica kind, the beginning of the replica is made again
(a 2,048-transition rollout of random, medium and expert, by the same process as the full one; the
first medium-replay episodes re-simulated) and compared with the digests in the manifest. A
changed MuJoCo, a changed policy forward pass or a changed sampler changes them, and the tests
below show that each does."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from offline_rl_bench import stack
from offline_rl_bench.errors import ConfigError, DatasetError
from offline_rl_bench.replicas import generate
from offline_rl_bench.replicas.generate import (
    Float64Policy,
    array_digests,
    prefix_arrays,
    set_aside_if_stale,
    verify_replica,
)
from offline_rl_bench.replicas.policies import read_manifest, shipped_dir

ENVS = {"hopper": "Hopper-v4", "walker2d": "Walker2d-v4", "halfcheetah": "HalfCheetah-v4"}
KINDS = ("random", "medium", "expert", "medium-replay")


def test_every_shipped_manifest_names_each_replica_and_its_prefix():
    for env in ENVS:
        man = read_manifest(shipped_dir(env))
        assert set(man["replicas"]) == {*KINDS, "medium-expert"}, env
        for kind, d in man["replicas"].items():
            assert len(d["sha256"]) == 64 and set(d["arrays"]) >= {"observations", "actions", "rewards"}
            assert d["transitions"] == (man["size"] * (2 if kind == "medium-expert" else 1) if kind != "medium-replay"
                                        else man["medium_replay"]["transitions"])
            assert ("prefix" in d) == (kind != "medium-expert")
            assert d["versions"]["mujoco"] == stack.pinned()["mujoco"]  # made on the pinned stack


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("env", ENVS)
def test_the_prefix_regenerates_bit_for_bit(env, kind):
    man = read_manifest(shipped_dir(env))
    got = array_digests(prefix_arrays(ENVS[env], kind, shipped_dir(env), man))
    want = man["replicas"][kind]["prefix"]
    differ = [k for k in want if got.get(k) != want[k]]
    assert not differ, (f"{env} {kind}: the regenerated prefix differs in {differ} on {stack.cpu_label()} with "
                        f"{stack.describe_installed()}; shipped made on {man['replicas'][kind]['made_on']} with "
                        f"{man['replicas'][kind]['versions']}")


def _copy_folder(tmp_path, env="hopper"):
    pdir = tmp_path / "policies" / env
    shutil.copytree(shipped_dir(env), pdir)
    return pdir


def test_a_changed_policy_forward_changes_the_prefix(tmp_path):
    """One ulp in one weight of the medium policy is another dataset: the check sees it."""
    pdir = _copy_folder(tmp_path)
    ckpt = torch.load(pdir / "medium.pt", weights_only=True)
    w = ckpt["actor"]["trunk.net.0.weight"]
    w[0, 0] = torch.nextafter(w[0, 0], torch.tensor(float("inf")))
    torch.save(ckpt, pdir / "medium.pt")
    man = read_manifest(pdir)
    got = array_digests(prefix_arrays("Hopper-v4", "medium", pdir, man))
    assert got["observations"] != man["replicas"]["medium"]["prefix"]["observations"]


def test_a_changed_simulator_changes_the_prefix(monkeypatch):
    """Another MuJoCo (here: its timestep moved by one part in 10^7) re-simulates medium-replay
    to other observations: the check sees it."""
    make_env = generate.make_env

    def other_mujoco(env_id, *a, **k):
        env = make_env(env_id, *a, **k)
        env.unwrapped.model.opt.timestep *= 1 + 1e-7
        return env

    monkeypatch.setattr(generate, "make_env", other_mujoco)
    man = read_manifest(shipped_dir("hopper"))
    got = array_digests(prefix_arrays("Hopper-v4", "medium-replay", shipped_dir("hopper"), man))
    assert got["observations"] != man["replicas"]["medium-replay"]["prefix"]["observations"]


def test_the_float64_policy_does_not_depend_on_float32_kernels():
    """The rollout policy computes in float64 and rounds once: its actions equal the float64
    forward pass rounded to float32, and differ (in a few ulps somewhere) from the float32 pass,
    whose rounding is what differs between CPUs."""
    from offline_rl_bench.replicas.behavior import load_actor

    agent, _ = load_actor(shipped_dir("hopper") / "medium.pt")
    pol = Float64Policy(agent.actor)
    obs = np.random.default_rng(0).normal(size=(512, 11)).astype(np.float32)
    a64 = pol.act(obs)
    assert a64.dtype == np.float32
    with torch.no_grad():
        ref = torch.tanh(agent.actor.double().dist_params(torch.from_numpy(obs).double())[0]).numpy()
        a32 = load_actor(shipped_dir("hopper") / "medium.pt")[0].act(obs)
    np.testing.assert_array_equal(a64, ref.astype(np.float32))
    assert not np.array_equal(a64, a32) and np.abs(a64 - a32).max() < 1e-5
    # the same numbers from the same seed, and the noise is numpy's (not torch's global generator)
    torch.manual_seed(123)
    x = pol.sample(obs[:16], np.random.default_rng(5))
    torch.manual_seed(456)
    y = pol.sample(obs[:16], np.random.default_rng(5))
    for u, v in zip(x, y, strict=True):
        np.testing.assert_array_equal(u, v)


def _fake_replica(path, value=0.0):
    with h5py.File(path, "w") as f:
        for k, shape in (("observations", (4, 2)), ("actions", (4, 1)), ("rewards", (4,))):
            f.create_dataset(k, data=np.full(shape, value, np.float32))
    return path


def test_a_mismatching_replica_is_moved_aside_with_a_clear_error(tmp_path):
    good = _fake_replica(tmp_path / "good.hdf5")
    from offline_rl_bench.data.dataset import file_sha256

    man = {"replicas": {"medium": {"sha256": file_sha256(good), "arrays": generate.file_digests(good),
                                   "made_on": "somewhere"}}}
    assert verify_replica(good, man, "medium", tmp_path) is True
    assert verify_replica(good, {}, "medium", tmp_path) is None  # nothing shipped: unchecked
    bad = _fake_replica(tmp_path / "hopper_medium-replica.hdf5", value=1.0)
    (tmp_path / "hopper_medium-replica.card.json").write_text("{}")
    with pytest.raises(DatasetError) as e:
        verify_replica(bad, man, "medium", tmp_path)
    msg = str(e.value)
    assert str(bad) in msg and "observations, actions, rewards" in msg and "mujoco" in msg
    assert not bad.exists() and (tmp_path / "hopper_medium-replica.unverified.hdf5").exists()
    assert (tmp_path / "hopper_medium-replica.unverified.card.json").exists()  # nothing lost


def test_a_stale_cached_replica_is_set_aside_and_one_of_another_size_is_left(tmp_path, monkeypatch):
    from offline_rl_bench.data.registry import get_task
    from offline_rl_bench.replicas import generate as gen

    task = get_task("hopper-medium-replica")
    task.path.parent.mkdir(parents=True, exist_ok=True)
    _fake_replica(task.path)  # 4 transitions: not a build of the shipped 1M replica
    assert set_aside_if_stale(task) is None and task.path.exists()
    real = gen.read_manifest

    def four_rows(pdir):
        man = real(pdir)
        man["replicas"]["medium"] = {**man["replicas"]["medium"], "transitions": 4}
        return man

    monkeypatch.setattr(gen, "read_manifest", four_rows)  # now the same size as the shipped one
    aside = set_aside_if_stale(task)
    assert aside is not None and aside.exists() and not task.path.exists() and ".stale-" in aside.name


def test_the_stack_check_names_the_difference_and_the_fix(monkeypatch, capsys):
    pins = stack.pinned()
    assert set(pins) == set(stack.STACK), "constraints.txt pins the five packages that define the data"
    assert stack.differences({**pins, "torch": pins["torch"] + "+cpu"}) == []  # local labels ignored
    monkeypatch.setattr(stack, "installed", lambda: {**pins, "mujoco": "4.2.0"})
    monkeypatch.setattr(stack, "_warned", set())
    assert stack.warn_if_unpinned("data") == [("mujoco", "4.2.0", pins["mujoco"])]
    stack.warn_if_unpinned("data")
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "mujoco 4.2.0 (pinned" in err and "-c constraints.txt" in err


def test_the_pins_are_the_stack_of_the_committed_runs():
    from offline_rl_bench.paths import ROOT

    pins = stack.pinned()
    for cfg in (ROOT / "reports" / "cpu-hopper" / "runs").glob("*/*/seed0/config.json"):
        v = json.loads(cfg.read_text())["versions"]
        assert {k: stack._base(str(v[k])) for k in ("mujoco", "gymnasium", "numpy", "h5py", "torch")} == \
            {k: stack._base(p) for k, p in pins.items()}, cfg


def test_bf16_is_refused_where_the_cpu_emulates_it(monkeypatch):
    monkeypatch.setattr(stack, "native_bf16", lambda: False)
    with pytest.raises(ConfigError, match="no native bf16.*--force-precision"):
        stack.resolve_precision("bf16", "cpu", "cql")
    assert stack.resolve_precision("bf16", "cpu", "cql", force=True) == "bf16"
    assert stack.resolve_precision("auto", "cpu", "cql") == "fp32"
    monkeypatch.setattr(stack, "native_bf16", lambda: True)
    assert stack.resolve_precision("bf16", "cpu", "td3bc") == "bf16"
    assert stack.resolve_precision("auto", "cpu", "cql") == "bf16"
    assert stack.resolve_precision("auto", "cpu", "td3bc") == "fp32"  # not checked against fp32


def test_bench_run_refuses_emulated_bf16_before_reading_data(monkeypatch, capsys, tmp_path):
    from offline_rl_bench.cli import main

    monkeypatch.setattr(stack, "native_bf16", lambda: False)
    code = main(["run", "--algo", "cql", "--dataset", str(tmp_path / "absent.hdf5"), "--precision", "bf16",
                 "--runs-dir", str(tmp_path / "runs")])
    assert code == 2 and "no native bf16" in capsys.readouterr().err and not (tmp_path / "runs").exists()
