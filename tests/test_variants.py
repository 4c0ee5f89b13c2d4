"""Named variants (``algo+name``, issue 26): the two readings of the PBRS paper as their own
columns. A variant is its algorithm's TOML with a ``[variants.<name>]`` table over the defaults;
it resolves, runs, is a folder and a report column of its own, and says what it follows."""

from __future__ import annotations

import json

import pytest

from offline_rl_bench.algos import base_algo, get_algo, split_variant
from offline_rl_bench.algos.pbrs import PBRS
from offline_rl_bench.cli import main
from offline_rl_bench.core.config import algo_variants
from offline_rl_bench.errors import ConfigError
from offline_rl_bench.sweep.spec import load_preset, preset_budget, resolve_variant
from tests.conftest import synthetic_arrays, write_h5


def test_a_variant_name_splits_into_its_algorithm_and_its_table():
    assert split_variant("pbrs+cql") == ("pbrs", "cql") and split_variant("pbrs") == ("pbrs", None)
    assert base_algo("brs+cql") == "brs"
    assert get_algo("pbrs+cql") is PBRS


@pytest.mark.parametrize("name, message", [("pbrs+nope", "pbrs's variants: pbrs+cql, pbrs+tanh"),
                                           ("cql+x", "algorithms/cql.toml defines none"),
                                           ("nope+cql", "unknown algorithm 'nope+cql'")])
def test_an_unknown_variant_is_named_with_the_known_ones(name, message):
    with pytest.raises(ConfigError) as e:
        get_algo(name)
    assert message in str(e.value)


@pytest.mark.parametrize("algo", ["brs", "pbrs"])
def test_both_readings_differ_only_in_the_ood_proposal(algo):
    cpu = load_preset("cpu")
    lit, _ = resolve_variant(algo, "hopper-medium-replica", {}, "cpu", preset_budget(cpu, algo), None)
    var, src = resolve_variant(f"{algo}+cql", "hopper-medium-replica", {}, "cpu", preset_budget(cpu, f"{algo}+cql"), None)
    assert lit.ood_actions == "policy" and var.ood_actions == "cql"
    assert src["ood_actions"].endswith(f"{algo}.toml [variants.cql]")
    assert src["hidden"] == "preset cpu"  # the preset's departures apply to the variant as to its parent
    diff = {k for k in vars(lit) if getattr(lit, k) != getattr(var, k)}
    assert diff == {"ood_actions"}
    meta = algo_variants(algo)["cql"]
    assert "sec. 4.3" in meta["follows"] and "CQL proposal" in meta["label"]


def test_a_preset_inherits_another_and_overrides_some_of_it():
    cpu, long = load_preset("cpu"), load_preset("cpu-long")
    assert long["steps"] == 100_000 and cpu["steps"] == 30_000
    assert long["overrides"]["cql"] == cpu["overrides"]["cql"]
    assert long["overrides"]["pbrs"]["bc_warmup_steps"] == 4_000 and cpu["overrides"]["pbrs"]["bc_warmup_steps"] == 1_200
    assert long["overrides"]["pbrs"]["pretrain_steps"] == cpu["overrides"]["pbrs"]["pretrain_steps"]


def test_a_variant_runs_into_its_own_folder_and_column(tmp_path, capsys):
    data = write_h5(tmp_path / "hopper_tiny-v2.hdf5", synthetic_arrays(n=400))
    runs, out = tmp_path / "runs", tmp_path / "rep"
    assert main(["run", "--algo", "brs,brs+cql", "--dataset", str(data), "--steps", "100", "--eval-every", "100",
                 "--eval-episodes", "1", "--runs-dir", str(runs), "--no-progress", "--set", "hidden=[16,16]",
                 "--set", "batch_size=32"]) == 0
    cfg = json.loads((runs / "hopper_tiny-v2" / "brs+cql" / "seed0" / "config.json").read_text())
    assert cfg["algo"] == "brs+cql" and cfg["hparams"]["ood_actions"] == "cql"
    assert json.loads((runs / "hopper_tiny-v2" / "brs" / "seed0" / "config.json").read_text())["hparams"][
        "ood_actions"] == "policy"
    assert main(["report", str(runs), "--out", str(out)]) == 0
    table = (out / "table.md").read_text()
    assert "| task | brs | brs+cql |" in table
    assert "brs+cql: BRS (CQL proposal), algorithms/brs.toml [variants.cql]; follows sec. 4.3" in table


def test_bench_list_shows_variants_and_fields_show_defaults_and_per_task_values(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "pbrs+cql" in out and "[variants.cql]" in out and "cpu-long" in out
    assert main(["list", "--fields", "pbrs+cql"]) == 0
    out = capsys.readouterr().out
    assert '"cql" [variants.cql]' in out and "*-medium-*: 0.3" in out and "default" in out
