"""``capcli evaluate --on-env ENV`` (issue 31 §4): a battery-HMT policy evaluated on plain HMT with the battery fixed
full, into a file of its own that says where it was evaluated and that the report keeps apart; an incompatible
layout is one message naming both; ``load_actor`` of a checksum file is one line; the scene shows a declared
state."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from capcli.cli import app
from capcli.errors import UserError

pytest.importorskip("capcli_plugin_example", reason="pip install -e examples/capcli-plugin-example")

runner = CliRunner()
EVAL = ["--split", "new-teams", "--teams", "2", "--episodes", "1", "--sizes", "4", "--steps", "first"]
RUN = "smoke/hmt_battery/ca_mlp/seed_0"


@pytest.fixture(scope="module", autouse=True)
def _forget_the_plugins():
    from capcli import registry

    yield
    for kind, name in (("archs", "ca_attn"), ("envs", "hsn_speed"), ("envs", "hmt_battery")):
        registry.remove(kind, name)
    registry._LOADED.clear()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("other_env") / "store"
    result = runner.invoke(app, ["train", "experiment=smoke", "env=hmt_battery", "arch=ca_mlp", "algo.total_steps=64",
                                 "algo.num_envs=2", "algo.num_steps=32", "algo.update_epochs=1",
                                 "algo.num_minibatches=1", "algo.checkpoint_every=64", "arch.hidden=16",
                                 "--store", str(root)])
    assert result.exit_code == 0, result.output
    return root


def test_a_battery_policy_on_plain_hmt_with_the_battery_full(store):
    from capcli.store.episodes import read_metadata

    out = runner.invoke(app, ["evaluate", *EVAL, "--on-env", "hmt", "--store", str(store)])
    assert out.exit_code == 0 and "written" in out.output, out.output
    path = store / RUN / "eval/new-teams@env=hmt.mcap"
    meta = read_metadata(path)
    assert meta["env"] == "hmt_battery" and meta["evaluated_env"] == "hmt"
    assert "capability battery at 1" in meta["eval_fill"] and "state charge at 1" in meta["eval_fill"]
    assert meta["world"] and len(meta["teams"]["4"]["capabilities"][0][0]) == 2  # plain HMT's teams
    again = runner.invoke(app, ["evaluate", *EVAL, "--on-env", "hmt", "--store", str(store)])
    assert again.exit_code == 0 and "already there" in again.output, again.output
    # the run's own split, and the report: the file evaluated elsewhere is not pooled with it
    assert runner.invoke(app, ["evaluate", *EVAL, "--store", str(store)]).exit_code == 0
    reported = runner.invoke(app, ["report", "--store", str(store)])
    assert reported.exit_code == 0, reported.output
    report = (store / "smoke/report/REPORT.md").read_text()
    assert "episode files read: 1; episodes: 2" in report


def test_an_incompatible_layout_is_one_message_naming_both(store):
    out = runner.invoke(app, ["evaluate", *EVAL, "--on-env", "hsn", "--store", str(store)])
    assert out.exit_code == 2, out.output
    line = " ".join(out.output.split())
    assert "--on-env hsn: a policy trained on hmt_battery: observation 17 wide, capabilities (lumber capacity, " \
           "concrete capacity, battery) cannot act in hsn: observation 2 wide, capabilities (sensing radius)" in line
    assert not (store / RUN / "eval/new-teams@env=hsn.mcap").exists()
    both = runner.invoke(app, ["evaluate", *EVAL, "--on-env", "hmt", "--comm-radius", "0.5", "--store", str(store)])
    assert both.exit_code == 2 and "give one of them" in both.output


def test_load_actor_of_a_checksum_file_is_one_line(store):
    from capcli.policies.acting import load_actor

    sidecar = next((store / RUN / "checkpoints").glob("final.pt.sha256"))
    with pytest.raises(UserError, match="is not a capcli checkpoint .*not its checksum file") as err:
        load_actor(sidecar)
    assert "\n" not in str(err.value)
    actor, meta = load_actor(store / RUN / "checkpoints/final.pt")
    assert meta["obs_dim"] == 17


def test_the_scene_shows_a_declared_states_value():
    from capcli.store.episodes.scene import LOAD_COLOURS, ROBOT_COLOUR, extra_state, robot_colour

    assert robot_colour("hmt_battery", [0.0, 0.0, 1.0]) == ROBOT_COLOUR  # a full charge is not a load
    assert robot_colour("hmt_battery", [0.0, 0.5, 0.3]) == LOAD_COLOURS[1]
    assert extra_state("hmt_battery", [0.0, 0.5, 0.3]) == [0.3] and extra_state("hmt", [0.0, 0.5]) == []
