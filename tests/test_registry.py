"""The one registry (issue 19 §1): every entry trains, specs hold their own facts, unknown names fail at
composition, the paper's claims name the paper's archs, and no config's digest moved."""

from __future__ import annotations

import dataclasses

import pytest

from capcli import registry, study
from capcli.errors import UserError
from capcli.orchestration.config import compose
from capcli.specs import ArchSpec, Inputs

TINY = ["experiment=smoke", "algo.total_steps=64", "algo.num_envs=2", "algo.num_steps=32", "algo.update_epochs=1",
        "algo.num_minibatches=1", "algo.checkpoint_every=64"]


@pytest.fixture
def scratch_arch():
    """Registers test archs and removes them afterwards, so no other test sees them."""
    names: list[str] = []

    def add(spec: ArchSpec) -> ArchSpec:
        names.append(spec.name)
        return registry.register_arch(spec, source="tests")

    yield add
    for name in names:
        registry.remove("archs", name)


@pytest.mark.parametrize("env", study.ENVS)
@pytest.mark.parametrize("arch", study.ARCHS)
def test_every_registry_entry_trains(tmp_path, env, arch):
    """A tiny train of every (env, arch) of the registry, through the real trainer, and its probe."""
    from capcli import ppo
    from capcli.policies.probe import probe
    from capcli.store.runs import RunDir

    cfg = compose([*TINY, f"env={env}", f"arch={arch}", f"store.root={tmp_path}"])
    probe(cfg.env, cfg.arch)
    run = RunDir.of(tmp_path, cfg.experiment.name, env, arch, cfg.seed)
    result = ppo.train(cfg, run)
    assert result.steps == 64 and run.final_checkpoint.is_file()


def test_the_registry_is_every_fact_of_an_arch_and_env():
    from capcli.report import spec

    assert registry.builtin_arch_names() == study.ARCHS == spec.ARCH_ORDER
    for arch in registry.BUILTIN_ARCHS:
        assert spec.arch_label(arch.name) == arch.label and spec.arch_colour(arch.name) == arch.colour
        assert study.uses_ids(arch.name) == (arch.inputs is Inputs.ID)
    for env in registry.BUILTIN_ENVS:
        assert study.EPISODE_STEPS[env.name] == env.episode_steps and study.CAP_DIMS[env.name] == env.cap_dim
        assert spec.env_title(env.name) == env.title and spec.box_metrics(env.name) == env.box_metrics
    assert {m.column for m in spec.env_metrics("hsn")} >= {"return", "steps", "overlap", "connected_final"}


def test_uses_ids_reads_the_spec_itself(scratch_arch):
    """An ArchSpec(..., Inputs.ID, ...) registered by hand is an ID architecture everywhere."""
    mine = scratch_arch(ArchSpec("my_id_arch", "Mine", "#123456", Inputs.ID, False, "capcli.policies.mlp:build_id_mlp"))
    assert mine.uses_ids and mine.extra.value == "id"
    assert study.uses_ids("my_id_arch") and not study.applies("hsn", "new-robots", "my_id_arch")
    assert study.applies("hsn", "new-teams", "my_id_arch")


def test_a_users_arch_never_joins_the_papers_claims(scratch_arch):
    from capcli.report import claims, spec

    scratch_arch(ArchSpec("my_ca_arch", "Mine", "#123456", Inputs.CAPABILITY_COMM, True,
                          "capcli.policies.gnn:build_ca_cc_gnn"))
    assert claims.CA_ARCHS == ("ca_mlp", "ca_gnn", "ca_cc_gnn") and claims.ID_ARCHS == ("id_mlp", "id_gnn")
    named = {a for c in claims.CLAIMS for check in c.checks for a in (check.a, check.b)}
    assert named <= set(claims.PAPER_ARCHS) and "my_ca_arch" not in named
    assert spec.arch_label("my_ca_arch") == "Mine"  # it is drawn and tabled all the same


def test_a_plugin_cannot_take_a_builtin_name():
    with pytest.raises(UserError, match="clashes with capcli's own architecture 'ca_mlp'"):
        registry.register_arch(ArchSpec("ca_mlp", "x", "#000000", Inputs.CAPABILITY, False, "m:f"), source="tests")
    with pytest.raises(UserError, match="misses field.*builder"):
        registry.register_arch({"name": "half", "label": "h", "colour": "#000000", "inputs": "id", "graph": False},
                               source="tests")


@pytest.mark.parametrize("override, message", [
    ("arch.name=nope", "unknown architecture 'nope'"),
    ("env.name=nope", "unknown env 'nope'"),
    ("env.variant=per_unit", "env.variant must be one of"),
    ("algo.advantage=td", "algo.advantage must be one of"),
])
def test_unknown_names_fail_at_composition_before_a_run_folder(tmp_path, override, message):
    from capcli.orchestration.sweep import train_command

    with pytest.raises(UserError, match=message):
        compose(["experiment=smoke", override])
    with pytest.raises(UserError, match=message):
        train_command(["experiment=smoke", override, f"store.root={tmp_path}"], multirun=False, force=False)
    assert not (tmp_path / "smoke").exists()


PINNED = {  # config digests of the preset being trained, computed before issue 19 changed anything (converged_hsn
    # moved to 5M on main since, by design: its digest is whatever main's code gives it)
    ("converged_hmt", "id_mlp"): "925593ee6e461a0fdedbdaf06d9c27219686a421f39d23319f675728ddf65258",
    ("converged_hmt", "ca_cc_gnn"): "3d31e741c2994deae4220ff3985d97e9d3b3549211670806976b764ddd7ea2d1",
    ("converged_hmt", "ca_gnn"): "acffafdc65b21294ca6b1036c5ae7158db12ba55af52f3ce278f4ae6a8bef83b",
    ("converged_hmt", "id_gnn"): "b4a57ee41f6cce81813fb722d574c8510ad3b81c4073316a875488e7b7c2ac2f",
    ("smoke", "ca_mlp"): "ae729f92aeb9498814ab7d8a4c7ebfe4a0dc5fb2ad8d93d793ce2eaceb00c8d9",
}


@pytest.mark.parametrize("experiment, arch", sorted(PINNED))
def test_config_digests_did_not_move(experiment, arch):
    from capcli.store.identity import config_digest

    cfg = compose([f"experiment={experiment}", f"arch={arch}"] + (["env=hsn"] if experiment == "smoke" else []))
    assert config_digest(dataclasses.asdict(cfg)) == PINNED[(experiment, arch)]


def test_incidental_keys_are_marked_once_on_the_schema():
    from capcli.orchestration.sweep import _config_diff
    from capcli.report.setup import NOT_SETUP
    from capcli.schema import incidental_paths
    from capcli.store.identity import DIGEST_EXCLUDED, config_digest

    config = dataclasses.asdict(compose(["experiment=smoke"]))
    logged = {**config, "algo": {**config["algo"], "log_every": 5, "log_stdout": True}}
    assert _config_diff(config, logged) == []  # resume accepts it, as the report always did
    assert {"algo.log_every", "algo.log_stdout", "algo.checkpoint_every"} <= NOT_SETUP
    assert set(DIGEST_EXCLUDED) < set(incidental_paths())
    assert config_digest(logged) != config_digest(config)  # the digest keeps its first generation, for old stores
    changed = {**config, "algo": {**config["algo"], "learning_rate": 0.1}}
    assert _config_diff(config, changed) == ["algo.learning_rate: 0.0005 -> 0.1"]
