"""The config tree composes: every option of every group, against the typed schema, with one home for defaults."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from capcli.orchestration import schema
from capcli.orchestration.config import GROUPS, compose, conf_dir, group_options
from capcli.orchestration.schema import TrainConfig

OPTIONS = [(group, option) for group in GROUPS for option in group_options(group)]


def test_every_group_has_options():
    assert {g: group_options(g) for g in GROUPS} == {
        "env": ["hmt", "hsn"],
        "arch": ["ca_cc_gnn", "ca_gnn", "ca_mlp", "id_gnn", "id_mlp"],
        "algo": ["mappo", "mappo_paper"],
        "experiment": ["converged_hmt", "converged_hsn", "default", "hour_hmt", "hour_hsn", "paper", "quick",
                       "reference", "smoke"],
    }


@pytest.mark.parametrize("preset, env, name", [("converged_hmt", "hmt", "converged"),
                                               ("converged_hsn", "hsn", "converged"),
                                               ("hour_hmt", "hmt", "hour"), ("hour_hsn", "hsn", "hour")])
def test_pinned_presets_pin_every_setting(preset, env, name):
    """A pinned preset names every env, arch (but its name) and algo field, so a later change of
    a schema default cannot change what it trains; it records the revision it was trained at."""
    values = yaml.safe_load((conf_dir() / "experiment" / f"{preset}.yaml").read_text())
    for group, cls in (("env", schema.EnvConfig), ("arch", schema.ArchConfig), ("algo", schema.AlgoConfig)):
        fields = {f.name for f in dataclasses.fields(cls)} - {"name"} | ({"name"} if group == "algo" else set())
        left = sorted(fields - set(values[group]))
        assert not left, f"{preset} leaves {group}.{left} to defaults"
    assert values["experiment"]["revision"] and values["experiment"]["name"] == name
    cfg = compose([f"experiment={preset}", "arch=ca_mlp"])
    assert cfg.env.name == env and cfg.algo.total_steps == values["algo"]["total_steps"]
    assert dataclasses.asdict(cfg.algo) == {**dataclasses.asdict(cfg.algo), **values["algo"]}


@pytest.mark.parametrize("group, option", OPTIONS)
def test_every_option_composes(group, option):
    cfg = compose([f"{group}={option}"])
    assert isinstance(cfg, TrainConfig)
    # the halves of a pinned study (converged_hmt, converged_hsn) share one store folder
    assert getattr(cfg, group).name == option or (group == "experiment" and cfg.experiment.revision)
    assert cfg.algo.total_steps >= 1 and cfg.env.team_size == 4


def test_yaml_restates_no_default():
    """A group option's YAML holds only what it changes: no value equal to the dataclass default (the field's
    own default: env.paper_total_steps defaults to None, which ``__post_init__`` fills from capcli.study)."""
    defaults = {f.name: {g.name: g.default for g in dataclasses.fields(f.default_factory())}
                for f in dataclasses.fields(TrainConfig) if f.name in ("env", "arch", "algo")}
    for group in ("env", "arch", "algo"):
        for option in group_options(group):
            values = yaml.safe_load((conf_dir() / group / f"{option}.yaml").read_text())
            same = {k: v for k, v in values.items() if k != "name" and defaults[group].get(k) == v}
            assert not same, f"{group}/{option}.yaml restates defaults {same}"


def test_config_yaml_has_no_dead_hydra_dirs():
    hydra = yaml.safe_load((conf_dir() / "config.yaml").read_text())["hydra"]
    assert "run" not in hydra and "dir" not in hydra.get("sweep", {})


def test_paper_experiment_takes_the_env_budget():
    assert compose(["experiment=paper", "env=hmt"]).algo.total_steps == 40_000_000
    assert compose(["experiment=paper", "env=hsn"]).algo.total_steps == 20_000_000
    assert compose(["experiment=paper"]).algo.advantage == "nstep"


def test_paper_budget_of_a_config_built_in_python_is_the_envs():
    """Without Hydra (no conf/env/*.yaml) each env still gets the study's budget, not one shared default."""
    from capcli.orchestration.schema import EnvConfig
    from capcli.study import PAPER_TOTAL_STEPS

    assert EnvConfig(name="hmt").paper_total_steps == 40_000_000 == PAPER_TOTAL_STEPS["hmt"]
    assert EnvConfig(name="hsn").paper_total_steps == 20_000_000 == PAPER_TOTAL_STEPS["hsn"]
    assert EnvConfig(name="hmt", paper_total_steps=5).paper_total_steps == 5
    assert compose(["env=hmt"]).env.paper_total_steps == 40_000_000
    assert compose(["env=hsn"]).env.paper_total_steps == 20_000_000
