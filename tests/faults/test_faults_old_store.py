"""Fault injection: a store from before checksums (issue 29 §15).

``data/old_store`` is a run that capcli at 8352c86~1 trained (``PYTHONPATH=<a worktree at 8352c86~1> python -m
capcli train experiment=smoke env=hsn arch=ca_mlp seed=0 arch.hidden=8 algo.total_steps=256
algo.checkpoint_every=256``): its checkpoints have no .sha256 sidecar and no identity, and its config.yaml
lacks the keys added since (``experiment.revision`` among them). Only final.pt is kept; latest.pt was the same
bytes and is copied back here. Every check goes through the CLI.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
from faults_common import EVAL_ARGS, SMOKE, cli, flat_text, no_traceback, the_run

from capcli.store.runs import RunDir

FIXTURE = Path(__file__).parent / "data" / "old_store"
OLD_RUN = ["env=hsn", "arch=ca_mlp", "seed=0", "arch.hidden=8", "algo.total_steps=256", "algo.checkpoint_every=256"]


def _old_store(tmp_path: Path) -> tuple[Path, RunDir]:
    root = tmp_path / "old"
    shutil.copytree(FIXTURE, root)
    run = the_run(root)
    shutil.copy2(run.final_checkpoint, run.latest_checkpoint)
    return root, run


def _listing(root: Path) -> dict:
    result = cli("runs", "--store", str(root), "--json")
    assert result.exit_code == 0, result.output
    (record,) = [json.loads(line) for line in result.output.splitlines() if line.strip()]
    return record


def _train(root: Path, *extra: str):
    return cli("train", *SMOKE, *OLD_RUN, f"store.root={root}", *extra)


def test_an_old_store_is_outdated_everywhere_with_one_fix_and_upgrade_brings_it_back(tmp_path):
    root, run = _old_store(tmp_path)
    upgrade = f"capcli store upgrade --store {root}"
    listed = _listing(root)
    assert listed["status"] == "outdated" and upgrade in listed["note"] and "--force" not in listed["note"], listed

    trained = _train(root)
    assert trained.exit_code == 1, trained.output
    assert upgrade.replace(" ", "") in flat_text(trained.output), trained.output
    assert "differentconfig" not in flat_text(trained.output) and "--force" not in trained.output
    no_traceback(trained)

    report = cli("report", "--store", str(root), "--out", str(tmp_path / "report"))
    assert report.exit_code == 2 and upgrade in " ".join(report.output.split()), report.output
    assert "--force" not in report.output
    no_traceback(report)

    evaluated = cli("evaluate", "--store", str(root), *EVAL_ARGS)
    assert upgrade.replace(" ", "") in flat_text(evaluated.output), evaluated.output
    no_traceback(evaluated)
    assert not run.eval_path("new-teams").exists()

    upgraded = cli("store", "upgrade", "--store", str(root))
    assert upgraded.exit_code == 0, upgraded.output
    assert "a checksum added to 2 checkpoint(s)" in " ".join(upgraded.output.split()), upgraded.output
    assert (run.checkpoints_dir / "final.pt.sha256").is_file() and (run.checkpoints_dir / "latest.pt.sha256").is_file()
    assert "revision: ''" in run.config_path.read_text()
    again = cli("store", "upgrade", "--store", str(root))
    assert again.exit_code == 0 and "already current" in again.output, again.output

    assert _listing(root)["status"] == "done"
    skipped = _train(root)
    assert skipped.exit_code == 0 and "alreadydone" in flat_text(skipped.output), skipped.output
    # the checkpoint's own config (made before experiment.revision existed) is recognised as config.yaml's
    evaluated = cli("evaluate", "--store", str(root), *EVAL_ARGS)
    assert evaluated.exit_code == 0 and run.eval_path("new-teams").is_file(), evaluated.output
    report = cli("report", "--store", str(root), "--out", str(tmp_path / "report"))
    assert report.exit_code == 0, report.output


def test_a_key_added_later_at_its_default_is_no_change(tmp_path):
    """The old config.yaml (no experiment.revision, nor any key added since) against today's command: the same
    run. Skipped when done, and resumed from its checkpoint (whose digest predates the key) when interrupted."""
    root, run = _old_store(tmp_path)
    old_config = run.config_path.read_text()
    assert "revision" not in old_config
    assert cli("store", "upgrade", "--store", str(root)).exit_code == 0
    run.config_path.write_text(old_config)  # as an older capcli wrote it; the checksums stay

    skipped = _train(root)
    assert skipped.exit_code == 0 and "alreadydone" in flat_text(skipped.output), skipped.output
    assert "experiment.revision" not in skipped.output

    record = json.loads(run.run_json_path.read_text())
    run.run_json_path.write_text(json.dumps({**record, "status": "interrupted"}))
    for name in ("final.pt", "final.pt.sha256"):
        (run.checkpoints_dir / name).unlink()
    resumed = _train(root)
    assert resumed.exit_code == 0, resumed.output
    assert "notthisrun" not in flat_text(resumed.output) and run.final_checkpoint.is_file()
    assert json.loads(run.run_json_path.read_text())["status"] == "done"


def test_a_key_added_later_moves_no_digest():
    """Digests of stored configs stay what they were: the old config (no experiment.revision) digests as today's
    composed config of the same run, and a key the schema gained since, at its default, counts for nothing."""
    from capcli.orchestration.config import compose
    from capcli.store.identity import DIGESTED_KEYS, config_digest
    from capcli.store.stored_yaml import load_mapping

    old = load_mapping(FIXTURE / "smoke/hsn/ca_mlp/seed_0/config.yaml", "")
    today = dataclasses.asdict(compose(["experiment=smoke", *OLD_RUN]))
    assert config_digest(old) == config_digest(today)
    later = json.loads(json.dumps(today))
    later["algo"]["a_key_added_next_year"] = 1
    assert config_digest(later) != config_digest(today)  # not the schema's: digested as stored
    assert "experiment.revision" in DIGESTED_KEYS


def test_upgrade_never_signs_a_checkpoint_that_is_not_its_runs(tmp_path):
    root, run = _old_store(tmp_path)
    moved = RunDir(run.path.parent / "seed_3")
    run.path.rename(moved.path)  # the old checkpoint says seed 0
    result = cli("store", "upgrade", "--store", str(root))
    assert result.exit_code == 2, result.output
    assert "is not this run's" in result.output and "seed" in result.output
    assert not list(moved.checkpoints_dir.glob("*.sha256"))
    no_traceback(result)


@pytest.mark.parametrize("gone", ["final.pt.sha256", "latest.pt.sha256"])
def test_a_deleted_checksum_of_todays_checkpoint_stays_refused(store, gone):
    """A checkpoint that records its identity was written with a checksum: without it, it is not an old store's,
    and upgrade leaves it unsigned."""
    run = the_run(store)
    (run.checkpoints_dir / gone).unlink()
    if gone.startswith("final"):
        listed = _listing(store)
        assert listed["status"] == "corrupt" and "upgrade" not in listed["note"], listed
    result = cli("store", "upgrade", "--store", str(store))
    assert result.exit_code == 2 and "has no checksum file" in " ".join(result.output.split()), result.output
    assert not (run.checkpoints_dir / gone).exists()
    no_traceback(result)


def test_an_interrupted_old_run_resumes_once_upgraded(tmp_path):
    root, run = _old_store(tmp_path)
    record = json.loads(run.run_json_path.read_text())
    run.run_json_path.write_text(json.dumps({**record, "status": "interrupted"}))
    run.final_checkpoint.unlink()
    upgrade = f"capcli store upgrade --store {root}"
    assert _listing(root)["status"] == "outdated"
    refused = _train(root)
    assert refused.exit_code == 1 and upgrade.replace(" ", "") in flat_text(refused.output), refused.output
    listed = _listing(root)  # the refused resume recorded the run failed: still one fix, the upgrade
    assert listed["status"] == "outdated" and upgrade in listed["note"], listed
    assert cli("store", "upgrade", "--store", str(root)).exit_code == 0
    resumed = _train(root)
    assert resumed.exit_code == 0 and run.final_checkpoint.is_file(), resumed.output
    assert _listing(root)["status"] == "done"
