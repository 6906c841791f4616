"""The command line people expect from a Typer and Hydra tool (issue 30 §2), through the CLI itself."""

from __future__ import annotations

import json
import re

import pytest
import typer
from typer.testing import CliRunner

from capcli.cli import app
from capcli.cli_parts import DRAWS, SCENES
from capcli.specs import SPLITS

runner = CliRunner()
WIDE = {"COLUMNS": "200", "TERMINAL_WIDTH": "200"}


def cli(*args: str):
    return runner.invoke(app, list(args), env=WIDE)


def _command_paths(command, path=()):
    """Every command and group under ``command``, as the words that reach it."""
    yield path
    for name, sub in getattr(command, "commands", {}).items():
        yield from _command_paths(sub, (*path, name))


def test_dash_h_is_help_on_every_command_and_completion_is_on():
    paths = list(_command_paths(typer.main.get_command(app)))
    assert ("bench", "env") in paths and ("report", "calibrate") in paths and ("store", "repair") in paths
    for path in paths:
        short, long = cli(*path, "-h"), cli(*path, "--help")
        assert short.exit_code == 0 and "Usage:" in short.output, (path, short.output)
        assert short.output == long.output, path
    top = cli("-h").output
    assert "--install-completion" in top and "--show-completion" in top


def test_fixed_choices_are_shown_in_help():
    evaluate = cli("evaluate", "-h").output
    for shown in ("<" + "|".join((*SPLITS, "all")) + ">", "<first|all|none>", "<cpu|cuda|cuda:<index>|auto>"):
        assert shown in evaluate, shown
    assert "<job|hydra|all>" in cli("train", "-h").output
    assert "<cpu|cuda|cuda:<index>|auto>" in cli("bench", "env", "-h").output
    assert "<gaussian|resample>" in cli("report", "calibrate", "-h").output
    assert "<train|new-teams|new-robots|large-teams>" in cli("replay", "-h").output


def test_the_shown_choices_are_the_ones_the_commands_take():
    from capcli.evaluation.options import SCENES as EVAL_SCENES
    from capcli.report.calibrate import DRAWS as CALIBRATE_DRAWS

    assert SCENES == EVAL_SCENES and DRAWS == CALIBRATE_DRAWS


@pytest.mark.parametrize("args, valid", [
    (["evaluate", "--split", "nope"], "train, new-teams, new-robots or large-teams, a comma list of them, or all"),
    (["evaluate", "--split", "train,nope"], "unknown split 'nope'"),
    (["evaluate", "--split", "new-teams", "--scene", "some"], "unknown --scene 'some'; expected first, all or none"),
    (["evaluate", "--split", "new-teams", "--steps", "most"], "expected first, all or none"),
    (["evaluate", "--split", "train", "--device", "gpu"], "expected cpu, cuda, cuda:<index> or auto"),
    (["evaluate", "--split", "train", "--device", "cuda:x"], "expected cpu, cuda, cuda:<index> or auto"),
    (["bench", "env", "--device", "tpu"], "expected cpu, cuda, cuda:<index> or auto"),
    (["train", "--cfg", "yaml"], "unknown --cfg 'yaml'; expected job, hydra or all"),
    (["report", "calibrate", "--draw", "bootstrap"], "expected gaussian or resample"),
])
def test_a_value_outside_the_choices_is_one_line_listing_them(args, valid, tmp_path):
    result = cli(*args, "--store", str(tmp_path)) if args[0] == "evaluate" else cli(*args)
    assert result.exit_code == 2, result.output
    assert result.output.strip().splitlines() == [result.output.strip()], result.output
    assert result.output.startswith("error: ") and valid in result.output and "Traceback" not in result.output


def test_comma_lists_all_and_cuda_index_still_parse(tmp_path):
    for split in ("train,new-robots", "all", "new-teams"):
        for device in ("cpu", "auto", "cuda:0"):
            result = cli("evaluate", "--split", split, "--device", device, "--store", str(tmp_path / "none"))
            assert result.exit_code == 2 and "unknown" not in result.output, result.output


def test_extras_are_shown_with_their_brackets():
    assert "capcli[tune]" in cli("train", "-h").output
    assert "capcli[mlflow]" in cli("export", "mlflow", "-h").output
    assert "capcli[vmas]" in cli("bench", "env", "-h").output


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    result = cli("train", "experiment=smoke", "env=hsn", "arch=ca_mlp", f"store.root={root}")
    assert result.exit_code == 0, result.output
    return root


def test_runs_json_is_one_object_per_run(trained):
    result = cli("runs", "--store", str(trained), "--json")
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.output.splitlines()]
    assert len(rows) == 1
    row = rows[0]
    assert (row["experiment"], row["env"], row["arch"], row["seed"], row["status"]) == ("smoke", "hsn", "ca_mlp", 0,
                                                                                         "done")
    assert isinstance(row["steps"], int) and row["steps"] > 0 and isinstance(row["return"], float)
    assert row["path"] == str(trained / "smoke" / "hsn" / "ca_mlp" / "seed_0")
    assert row["plugins"] is None  # capcli's own env and arch (a plugin run's: tests/test_plugin_code.py)



def test_runs_json_of_an_empty_store_is_no_lines(tmp_path):
    empty = cli("runs", "--store", str(tmp_path), "--json")
    assert empty.exit_code == 0 and empty.output == ""


def test_runs_piped_is_plain_text(trained):
    result = cli("runs", "--store", str(trained))  # CliRunner's stdout is not a terminal
    assert result.exit_code == 0, result.output
    assert not set("│┃━─┏┗╇┡└┘") & set(result.output), result.output
    header, row = result.output.splitlines()[1:3]
    assert header.split()[:5] == ["experiment", "env", "arch", "seed", "status"]
    assert row.split()[:5] == ["smoke", "hsn", "ca_mlp", "0", "done"]


def test_cfg_hydra_says_where_capcli_writes(tmp_path):
    for what in ("hydra", "all"):
        result = cli("train", "--cfg", what, "--store", str(tmp_path))
        assert result.exit_code == 0, result.output
        assert "outputs/${now" not in result.output and "multirun/${now" not in result.output
        assert "dir: ${store.root}/.hydra/" in result.output
        assert "STORE/<experiment>/<env>/<arch>/seed_<k>" in result.output
    assert not list(tmp_path.iterdir())  # showing writes nothing
    for key in ("hydra.run.dir", "hydra.sweep.dir"):
        refused = cli("train", f"{key}=/tmp/elsewhere", "--store", str(tmp_path))
        assert refused.exit_code == 2 and "not allowed" in refused.output and "Traceback" not in refused.output


def test_each_run_records_the_command_and_its_overrides(trained):
    from omegaconf import OmegaConf

    run = trained / "smoke" / "hsn" / "ca_mlp" / "seed_0"
    record = json.loads((run / "run.json").read_text())
    assert record["command"] == f"capcli train experiment=smoke env=hsn arch=ca_mlp store.root={trained}"
    assert record["overrides"][:3] == ["experiment=smoke", "env=hsn", "arch=ca_mlp"]
    assert OmegaConf.to_container(OmegaConf.load(run / ".hydra" / "overrides.yaml")) == record["overrides"]
    assert (run / "config.yaml").is_file()


def test_a_sweep_says_run_k_of_n_with_an_eta(tmp_path):
    result = cli("train", "-m", "experiment=smoke", "env=hsn", "arch=ca_mlp", "seed=0,1", f"store.root={tmp_path}")
    assert result.exit_code == 0, result.output
    for shown in ("run 1 of 2: smoke/hsn/ca_mlp/seed_0", "run 2 of 2: smoke/hsn/ca_mlp/seed_1", "ETA", "sweep ETA"):
        assert shown in result.output, result.output


def test_report_says_what_it_does(trained, tmp_path):
    result = cli("report", "--store", str(trained), "--out", str(tmp_path / "r"))
    assert f"report: smoke of {trained}: loading runs and episodes; tables" in result.output, result.output
    assert "Traceback" not in result.output


def test_evaluate_says_an_eta_until_its_last_step(trained, tmp_path):
    import shutil

    store = shutil.copytree(trained, tmp_path / "store")
    result = cli("evaluate", "--store", str(store), "--split", "new-teams", "--teams", "2", "--episodes", "1",
                 "--steps", "none")
    assert result.exit_code == 0, result.output
    lines = [line for line in result.output.splitlines() if line.startswith("[evaluate] ") and "/3 " in line]
    assert [line.split()[1] for line in lines] == ["1/3", "2/3", "3/3"], result.output
    assert all(re.search(r", ETA \d+m\d\ds$", line) for line in lines[:2]), lines
    assert "ETA" not in lines[2]
