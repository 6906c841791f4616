"""Fault injection (issue 29 §1-§6): nothing deleted that capcli did not write, nothing written outside the
store. Each test is one of the issue's repros; a listing of the file system around the store (its parent
folder, recursively) before and after shows that nothing else moved."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from faults_common import cli, flat_text, no_traceback

MARKER = ".capcli-report"  # capcli.store.report_folder.MARKER, spelled here so the test runs on older code


def listing(around: Path, skip: tuple[str, ...] = ()) -> dict[str, tuple[int, int]]:
    """Every path below ``around`` with its size and mtime (folders: 0 and their mtime), but those under ``skip``."""
    seen = {}
    for dirpath, dirnames, filenames in os.walk(around):
        for name in dirnames + filenames:
            path = Path(dirpath) / name
            rel = str(path.relative_to(around))
            if any(rel == s or rel.startswith(s + "/") for s in skip):
                continue
            stat = path.lstat()
            seen[rel] = (0 if path.is_dir() else stat.st_size, stat.st_mtime_ns if not path.is_dir() else 0)
    return seen


# --- §1: report --out replaces only its own report, or an empty folder ------------------------


def _run_folder(store: Path) -> Path:
    return next(store.glob("smoke/*/*/seed_0"))


OUT_TARGETS = {
    "the store": lambda store, tmp: store,
    "the experiment folder": lambda store, tmp: store / "smoke",
    "an env folder": lambda store, tmp: _run_folder(store).parent.parent,
    "a run folder": lambda store, tmp: _run_folder(store),
    "eval/": lambda store, tmp: _run_folder(store) / "eval",
    "a user's folder": lambda store, tmp: _thesis(tmp),
    "the working folder": lambda store, tmp: Path("."),
}


def _thesis(tmp: Path) -> Path:
    folder = tmp / "thesis"
    folder.mkdir(exist_ok=True)
    (folder / "thesis.tex").write_text("\\documentclass{article}\n")
    return folder


@pytest.mark.parametrize("case", list(OUT_TARGETS))
def test_report_out_refuses_a_folder_that_is_not_a_report(store, tmp_path, monkeypatch, case):
    work = tmp_path / "work"
    work.mkdir()
    (work / "notes.txt").write_text("mine\n")
    monkeypatch.chdir(work)
    target = OUT_TARGETS[case](store, tmp_path)
    before = listing(tmp_path)
    result = cli("report", "--store", str(store), "--out", str(target))
    assert result.exit_code == 2, result.output
    assert "not a capcli report" in result.output and flat_text(str(target)) in flat_text(result.output)
    assert "new or empty folder" in result.output
    no_traceback(result)
    assert listing(tmp_path) == before


def test_report_out_replaces_its_own_report_and_an_empty_folder(store, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    first = cli("report", "--store", str(store), "--out", str(empty))
    assert first.exit_code == 0, first.output
    assert (empty / MARKER).is_file() and (empty / "REPORT.md").is_file()
    again = cli("report", "--store", str(store), "--out", str(empty))  # its own report: replaced
    assert again.exit_code == 0, again.output
    (empty / "thesis.tex").write_text("added by hand")  # still a report's folder: the marker vouches for it
    default = cli("report", "--store", str(store))
    assert default.exit_code == 0 and (store / "smoke" / "report" / MARKER).is_file(), default.output
    assert cli("report", "--store", str(store)).exit_code == 0


def test_a_report_from_before_markers_is_replaced_at_its_own_place_only(store, tmp_path):
    assert cli("report", "--store", str(store)).exit_code == 0
    own = store / "smoke" / "report"
    (own / MARKER).unlink()
    assert cli("report", "--store", str(store)).exit_code == 0  # flat report files at the default place
    (own / MARKER).unlink()
    (own / "thesis.tex").write_text("mine")
    refused = cli("report", "--store", str(store))
    assert refused.exit_code == 2 and "not a capcli report" in refused.output, refused.output
    assert (own / "thesis.tex").read_text() == "mine"


# --- §2: no env may take a name capcli uses inside an experiment folder -----------------------

PLUGIN_ENV = '''
from dataclasses import replace
from capcli.registry import get_env
SPEC = replace(get_env("hsn"), name="{name}")
'''


@pytest.mark.parametrize("name", ["report", "search", "mlflow"])
def test_a_plugin_env_named_like_a_folder_of_capcli_is_refused(tmp_path, monkeypatch, name):
    conf = tmp_path / "myconf"
    conf.mkdir()
    (conf / "plugins.yaml").write_text(f"envs: ['reserved_env_{name}:SPEC']\n")  # a module per name: imported once
    (conf / f"reserved_env_{name}.py").write_text(PLUGIN_ENV.format(name=name))
    monkeypatch.syspath_prepend(str(conf))
    store = tmp_path / "store"
    result = cli("train", "--store", str(store), "--config-dir", str(conf), f"env={name}", "experiment=smoke")
    assert result.exit_code == 2, result.output
    text = " ".join(result.output.split())
    assert f"its env '{name}'" in text and "report, search, mlflow are reserved" in text, result.output
    no_traceback(result)
    assert not store.exists()


# --- §3, §5: the Hydra keys that move output are refused, with where capcli writes -------------

MOVING = ["output_subdir at another run", "output_subdir outside", "job.chdir", "++job.chdir", "run.dir", "sweep.dir",
          "sweep.subdir", "runtime.output_dir", "a log file", "a sweep over the store"]


def _moving_overrides(store: Path, tmp: Path) -> dict[str, list[str]]:
    other = _run_folder(store)
    return {
        "output_subdir at another run": [f"hydra.output_subdir={other}"],
        "output_subdir outside": [f"hydra.output_subdir={tmp / 'outside'}"],
        "job.chdir": ["hydra.job.chdir=true"],
        "++job.chdir": ["++hydra.job.chdir=true"],
        "run.dir": [f"hydra.run.dir={tmp / 'outside'}"],
        "sweep.dir": ["-m", f"hydra.sweep.dir={tmp / 'outside'}"],
        "sweep.subdir": ["-m", "hydra.sweep.subdir=../../../../X"],
        "runtime.output_dir": [f"hydra.runtime.output_dir={tmp / 'outside'}"],
        "a log file": ["hydra/job_logging=default", f"hydra.job_logging.handlers.file.filename={tmp / 'x.log'}"],
        "a sweep over the store": [f"store.root={store},{tmp / 'other'}"],
    }


@pytest.mark.parametrize("case", MOVING)
def test_hydra_keys_that_move_output_are_refused(store, tmp_path, monkeypatch, case):
    monkeypatch.chdir(tmp_path)
    args = _moving_overrides(store, tmp_path)[case]
    before = listing(tmp_path)
    store_args = [] if any(a.startswith("store.root=") for a in args) else ["--store", str(store)]
    result = cli("train", *store_args, "experiment=smoke", "seed=1", *args)
    assert result.exit_code == 2, result.output
    text = flat_text(result.output)
    if case == "a sweep over the store":
        assert "sweepsoverthestore" in text, result.output
    else:
        assert "wouldmovewhatHydrawrites" in text and flat_text(f"{store}/.hydra/") in text, result.output
    no_traceback(result)
    assert listing(tmp_path) == before


def test_a_config_file_that_moves_hydras_output_is_refused(store, tmp_path):
    conf = tmp_path / "myconf"
    (conf / "experiment").mkdir(parents=True)
    (conf / "experiment" / "moved.yaml").write_text(
        "# @package _global_\ndefaults:\n  - smoke\nhydra:\n  output_subdir: " + str(_run_folder(store)) + "\n")
    before = listing(tmp_path)
    result = cli("train", "--store", str(store), "--config-dir", str(conf), "experiment=moved", "seed=1")
    assert result.exit_code == 2 and "hydra.output_subdir" in result.output, result.output
    assert "(from a config file)" in result.output
    assert listing(tmp_path) == before


# --- §4: --store is a path to every command, whatever it holds ---------------------------------

ODD_NAME = "ö=[it's](x),y${oc.env:HOME}"


def test_a_store_path_with_hydra_syntax_is_a_path_to_every_command(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    store = tmp_path / "sb" / ODD_NAME
    result = cli("train", "--store", str(store), "experiment=smoke", "algo.total_steps=256")
    assert result.exit_code == 0, result.output
    made = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if store not in [p, *p.parents])
    assert made == ["sb"], made  # nothing beside the store: not ./y, not $HOME interpolated
    run = next(store.glob("smoke/*/*/seed_0"))
    assert (run / "checkpoints" / "final.pt").is_file()
    again = cli("train", "--store", str(store), "experiment=smoke", "algo.total_steps=256")
    assert again.exit_code == 0 and "skipped" in again.output, again.output
    assert cli("runs", "--store", str(store)).exit_code == 0
    evaluated = cli("evaluate", "--store", str(store), "--split", "new-teams", "--teams", "1", "--episodes", "1",
                    "--sizes", "4")
    assert evaluated.exit_code == 0, evaluated.output
    report = cli("report", "--store", str(store))
    assert report.exit_code == 0, report.output


def test_a_store_path_that_is_not_utf8_is_one_message_from_every_command(tmp_path):
    store = os.fsdecode(bytes(tmp_path) + b"/st\xffre")
    for args in (["train", "experiment=smoke"], ["runs"], ["evaluate", "--split", "new-teams"], ["report"],
                 ["export", "mlflow"]):
        result = cli(*args, "--store", store)
        assert result.exit_code == 2 and "is not valid UTF-8" in result.output, (args, result.output)
        no_traceback(result)
    assert list(tmp_path.iterdir()) == []


# --- §6: a split is a name, not a path ---------------------------------------------------------


def test_replay_split_is_a_name_not_a_path(store, tmp_path):
    run = _run_folder(store)
    other = run.parent / "seed_9" / "eval"
    other.mkdir(parents=True)
    (other / "new-teams.mcap").write_bytes((run / "eval" / "new-teams.mcap").read_bytes())
    result = cli("replay", str(run), "--split", "../../seed_9/eval/new-teams", "--out", str(tmp_path / "x.png"))
    assert result.exit_code == 2 and "is not a split" in result.output, result.output
    no_traceback(result)
    assert not (tmp_path / "x.png").exists()
