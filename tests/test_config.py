import pytest

from offline_rl_bench.algos import ALGORITHMS, get_algo
from offline_rl_bench.algos.td3bc import TD3BCConfig
from offline_rl_bench.core.config import algo_toml, parse_override, resolve
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.sweep.spec import load_preset, split_overrides


@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_every_algorithm_toml_gives_every_field(algo):
    cfg, sources = resolve(get_algo(algo).Config, algo, "hopper-medium-v2")
    assert all(src.endswith("[defaults]") or "[tasks." in src for src in sources.values())
    # the suite's own file by its place in the checkout, so records from two checkouts read the same
    assert all(src.startswith(f"algorithms/{algo}.toml [") for src in sources.values())


def test_td3bc_defaults_are_the_papers():
    cfg, _ = resolve(TD3BCConfig, "td3bc", "hopper-medium-v2")
    assert (cfg.alpha, cfg.policy_noise, cfg.noise_clip, cfg.policy_freq, cfg.tau) == (2.5, 0.2, 0.5, 2, 0.005)
    assert cfg.normalize_states and cfg.hidden == [256, 256]


def test_task_overrides_and_cli_overrides(tmp_path):
    toml = tmp_path / "x.toml"
    text = algo_toml("td3bc").read_text() + '\n[tasks."*-expert-v2"]\nalpha = 4.0\n[tasks."hopper-expert-v2"]\nactor_lr = 1e-4\n'
    toml.write_text(text)
    cfg, src = resolve(TD3BCConfig, "td3bc", "hopper-expert-v2", toml_path=toml)
    assert cfg.alpha == 4.0 and cfg.actor_lr == 1e-4 and '[tasks."*-expert-v2"]' in src["alpha"]
    cfg, _ = resolve(TD3BCConfig, "td3bc", "hopper-medium-v2", toml_path=toml)
    assert cfg.alpha == 2.5
    cfg, src = resolve(TD3BCConfig, "td3bc", "hopper-expert-v2", {"alpha": 1}, toml_path=toml)
    assert cfg.alpha == 1.0 and isinstance(cfg.alpha, float) and src["alpha"] == "--set"


def test_unknown_and_mistyped_fields():
    with pytest.raises(ConfigError, match="--set: unknown field 'alhpa' for td3bc"):
        resolve(TD3BCConfig, "td3bc", "t", {"alhpa": 1.0})
    with pytest.raises(ConfigError, match="field 'policy_freq' must be int"):
        resolve(TD3BCConfig, "td3bc", "t", {"policy_freq": "two"})
    with pytest.raises(ConfigError, match="field 'hidden' must be list"):
        resolve(TD3BCConfig, "td3bc", "t", {"hidden": 64})


def test_parse_override_and_scoping():
    assert parse_override("hidden=[32, 32]") == ("hidden", [32, 32])
    assert parse_override("actor_lr=1e-4") == ("actor_lr", 1e-4)
    assert parse_override("reward_transform=affine") == ("reward_transform", "affine")
    per = split_overrides(["alpha=3.0", "bc.actor_lr=1e-3", "hidden=[8]"], ["bc", "td3bc"])
    assert per == {"bc": {"actor_lr": 1e-3, "hidden": [8]}, "td3bc": {"alpha": 3.0, "hidden": [8]}}
    with pytest.raises(ConfigError, match="no algorithm among bc has a field 'alpha'"):
        split_overrides(["alpha=3"], ["bc"])
    with pytest.raises(ConfigError, match="expected key=value"):
        parse_override("alpha")


def test_unknown_algo_and_preset():
    with pytest.raises(ConfigError, match="unknown algorithm 'cql2'; known: "):
        get_algo("cql2")
    with pytest.raises(ConfigError, match="unknown preset 'fast'"):
        load_preset("fast")
    assert load_preset("paper") == {"steps": 1_000_000, "eval_every": 5_000, "eval_episodes": 10, "log_every": 1_000}


def test_a_reward_scale_or_shift_that_would_be_ignored_is_refused():
    with pytest.raises(ConfigError, match=r"reward_scale = 1e\+25 has no effect with reward_transform = 'none'"):
        resolve(TD3BCConfig, "td3bc", "hopper-medium-v2", {"reward_scale": 1e25})
    with pytest.raises(ConfigError, match="reward_shift = -1.0 has no effect with reward_transform = 'return_range'"):
        resolve(get_algo("cql").Config, "cql", "hopper-medium-v2", {"reward_shift": -1.0})
    cfg, _ = resolve(TD3BCConfig, "td3bc", "hopper-medium-v2", {"reward_scale": 2.0, "reward_transform": "affine"})
    assert (cfg.reward_transform, cfg.reward_scale) == ("affine", 2.0)


def test_bench_list_summaries_are_plain_whole_sentences():
    from offline_rl_bench.algos import ALGORITHMS
    from offline_rl_bench.progress import summary_line

    for name, cls in ALGORITHMS.items():
        line = summary_line(__import__(cls.__module__, fromlist=["x"]).__doc__)
        assert line and not line.endswith(":") and "``" not in line, (name, line)
    assert summary_line("A thing (sec. 3):\n\n    x = 1") == "A thing (sec. 3)."
