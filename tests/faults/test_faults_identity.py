"""Fault injection: what a file says it is must match where it is; links out of the store (issue 18)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
from faults_common import (
    SPLIT,
    bind_read_only,
    cli,
    evaluate,
    flat_text,
    no_traceback,
    the_run,
    train_in_process,
)
from typer.testing import CliRunner

from capcli.orchestration.config import compose
from capcli.store.runs import RunDir

runner = CliRunner()


# --- identity: what a file says it is must match where it is (issue 18) ----------------------


def _copy_run(run: RunDir, root: Path, experiment: str, env: str, arch: str, seed: int) -> RunDir:
    other = RunDir.of(root, experiment, env, arch, seed)
    shutil.copytree(run.path, other.path)
    (other.path / ".lock").unlink(missing_ok=True)
    return other


def _put_checkpoint(source: Path, target: Path) -> None:
    """Copy a checkpoint and its sidecar, as a user would."""
    from capcli.store.checksum import sidecar

    shutil.copy2(source, target)
    shutil.copy2(sidecar(source), sidecar(target))


def test_a_checkpoint_carries_its_runs_identity(store):
    import torch

    from capcli.store.identity import config_digest

    run = the_run(store)
    ckpt = torch.load(run.final_checkpoint, weights_only=True)
    assert ckpt["identity"] == {"experiment": "smoke", "env": "hsn", "arch": "ca_cc_gnn", "seed": 0, "steps": 1024,
                                "config_sha256": config_digest(run.config())}
    assert all(isinstance(v, (str, int)) for v in ckpt["identity"].values())


def test_evaluate_refuses_a_run_folder_copied_under_another_arch(store):
    """The whole CA+CC(GNN) folder copied to ca_mlp/: never evaluated and labelled CA(MLP)."""
    fake = _copy_run(the_run(store), store, "smoke", "hsn", "ca_mlp", 0)
    fake.eval_path(SPLIT).unlink()
    result = evaluate(store, "--arch", "ca_mlp")
    assert result.exit_code == 1, result.output
    flat = flat_text(result.output)
    assert "smoke/hsn/ca_cc_gnn/seed_0" in flat and "smoke/hsn/ca_mlp/seed_0" in flat and "differinarch" in flat
    assert "written" not in result.output
    no_traceback(result)
    assert not fake.eval_path(SPLIT).exists()


def test_evaluate_refuses_another_runs_checkpoint_with_its_sidecar(store, tmp_path):
    """A 2048-step seed-5 checkpoint (and its sidecar) copied over a 1024-step seed-0 one."""
    other_root = tmp_path / "other"
    assert train_in_process(other_root, "seed=5", "algo.total_steps=2048")["status"] == "done"
    other = the_run(other_root)
    run = the_run(store)
    before = run.eval_path(SPLIT).read_bytes()
    _put_checkpoint(other.final_checkpoint, run.final_checkpoint)
    result = evaluate(store, "--force")
    assert result.exit_code == 1, result.output
    flat = flat_text(result.output)
    assert "smoke/hsn/ca_cc_gnn/seed_5(2,048steps" in flat and "smoke/hsn/ca_cc_gnn/seed_0(1,024steps" in flat
    assert "differinseed,steps,config_sha256" in flat
    no_traceback(result)
    assert run.eval_path(SPLIT).read_bytes() == before


def test_resume_refuses_another_runs_checkpoint(store, tmp_path):
    other_root = tmp_path / "other"
    assert train_in_process(other_root, "seed=5", "algo.total_steps=512")["status"] == "done"
    run = the_run(store)
    run.final_checkpoint.unlink()
    run.write_status("running", steps=512)  # a run interrupted at its first checkpoint
    _put_checkpoint(the_run(other_root).latest_checkpoint, run.latest_checkpoint)
    copied = run.latest_checkpoint.read_bytes()
    outcome = train_in_process(store)
    assert outcome["status"] == "failed"
    assert "seed_5" in outcome["error"] and "seed_0" in outcome["error"] and "differ in seed" in outcome["error"]
    assert run.latest_checkpoint.read_bytes() == copied and not run.final_checkpoint.exists()


def test_a_missing_sidecar_is_a_refusal_not_a_weaker_check(store):
    from capcli.store.checksum import sidecar

    run = the_run(store)
    sidecar(run.final_checkpoint).unlink()
    result = evaluate(store, "--force")
    assert result.exit_code == 1 and "written" not in result.output
    assert "nochecksumfilefinal.pt.sha256" in flat_text(result.output)
    no_traceback(result)
    assert run.status == "corrupt" and "corrupt" in cli("runs", "--store", str(store)).output
    sidecar(run.latest_checkpoint).unlink()
    run.write_status("running", steps=512)
    run.final_checkpoint.unlink()
    outcome = train_in_process(store)
    assert outcome["status"] == "failed" and "no checksum file latest.pt.sha256" in outcome["error"]


def test_an_episode_file_carries_its_run_and_checkpoint(store):
    from capcli.store.episodes import read_metadata
    from capcli.store.identity import config_digest, episode_file_problem, file_sha256

    run = the_run(store)
    meta = read_metadata(run.eval_path(SPLIT))
    assert {k: meta[k] for k in ("experiment", "env", "arch", "seed")} == {
        "experiment": "smoke", "env": "hsn", "arch": "ca_cc_gnn", "seed": 0}
    assert meta["checkpoint_sha256"] == file_sha256(run.final_checkpoint)
    assert meta["checkpoint_steps"] == 1024 and meta["config_sha256"] == config_digest(run.config())
    assert episode_file_problem(run.path, meta) is None


def test_an_episode_file_in_another_runs_folder_is_flagged(store):
    from capcli.store.episodes import read_metadata
    from capcli.store.identity import episode_file_problem

    run = the_run(store)
    other = _copy_run(run, store, "smoke", "hsn", "ca_cc_gnn", 1)
    meta = read_metadata(other.eval_path(SPLIT))
    problem = episode_file_problem(other.path, meta)
    assert problem is not None and "seed_0" in problem and "smoke/hsn/ca_cc_gnn/seed_1" in problem
    assert "differ in seed" in problem
    elsewhere = _copy_run(run, store, "smoke", "hsn", "ca_mlp", 0)
    assert "differ in arch" in episode_file_problem(elsewhere.path, read_metadata(elsewhere.eval_path(SPLIT)))
    old_style = {k: v for k, v in meta.items() if k not in ("checkpoint_sha256", "checkpoint_steps", "config_sha256")}
    assert "no checkpoint digest" in episode_file_problem(run.path, old_style)


def test_old_episodes_never_pass_as_a_retrained_models(store, tmp_path):
    """train --force with another learning rate; the old episode file put back (as a symlinked eval/ kept it):
    flagged for the report, and evaluate re-evaluates it instead of keeping it."""
    from capcli.store.episodes import read_metadata
    from capcli.store.identity import episode_file_problem, file_sha256

    run = the_run(store)
    saved = tmp_path / "old.mcap"
    shutil.copy2(run.eval_path(SPLIT), saved)
    assert train_in_process(store, "force=true", "algo.learning_rate=0.002")["status"] == "done"
    assert not run.eval_path(SPLIT).exists()
    run.eval_dir.mkdir(exist_ok=True)
    shutil.copy2(saved, run.eval_path(SPLIT))
    problem = episode_file_problem(run.path, read_metadata(run.eval_path(SPLIT)))
    assert problem is not None and "retrained" in problem
    result = evaluate(store)
    assert result.exit_code == 0, result.output
    assert f"re-evaluate {run.name}" in result.output and "keep" not in result.output
    meta = read_metadata(run.eval_path(SPLIT))
    assert meta["checkpoint_sha256"] == file_sha256(run.final_checkpoint)
    assert meta["config"]["algo"]["learning_rate"] == 0.002
    assert episode_file_problem(run.path, meta) is None
    kept = evaluate(store)
    assert "keep" in kept.output and f"re-evaluate {run.name}" not in kept.output


def test_config_digest_ignores_only_what_cannot_change_a_result():
    from capcli.store.identity import config_digest

    base = compose(["experiment=smoke"])
    config = json.loads(json.dumps(dataclasses.asdict(base)))
    same = json.loads(json.dumps(config))
    same.update(device="cuda", torch_threads=4, force=True, store={"root": "/elsewhere"})
    same["algo"]["checkpoint_every"] = 7
    same["experiment"]["description"] = "renamed"
    same["env"]["paper_total_steps"] = float(same["env"]["paper_total_steps"])  # YAML may spell it 2.0e7
    assert config_digest(same) == config_digest(config)
    for path, value in (("algo.learning_rate", 0.002), ("seed", 1), ("env.variant", "reference"),
                        ("experiment.name", "other"), ("experiment.revision", "abc")):
        changed = json.loads(json.dumps(config))
        *groups, key = path.split(".")
        (changed[groups[0]] if groups else changed)[key] = value
        assert config_digest(changed) != config_digest(config), path


# --- symlinks: the store's walls hold against links (issue 18) -------------------------------


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _link_out(path: Path, outside: Path) -> Path:
    """Move ``path`` to ``outside`` and leave a symbolic link to it in its place."""
    shutil.move(str(path), str(outside))
    path.symlink_to(outside, target_is_directory=True)
    return outside


def test_a_run_folder_linked_outside_the_store_is_left_alone(store, tmp_path):
    run = the_run(store)
    outside = _link_out(run.path, tmp_path / "outside")
    before = _files(outside)
    result = evaluate(store, "--force")
    assert result.exit_code == 1, result.output
    assert "symboliclink" in flat_text(result.output) and str(run.path) in flat_text(result.output)
    no_traceback(result)
    outcome = train_in_process(store, "force=true")
    assert outcome["status"] == "failed" and f"{run.path} is a symbolic link" in outcome["error"]
    assert _files(outside) == before and not list(outside.glob("eval/.*.tmp"))


@pytest.mark.parametrize("sub", ["checkpoints", "eval"])
def test_force_never_retrains_over_a_linked_subfolder(store, tmp_path, sub):
    """checkpoints/ linked: --force used to fail to clear it silently and resume the old weights under the new
    config; eval/ linked: the old episodes survived and were kept as the new model's."""
    run = the_run(store)
    outside = _link_out(run.path / sub, tmp_path / f"old-{sub}")
    before = _files(outside)
    config_before = run.config_path.read_text()
    outcome = train_in_process(store, "force=true", "algo.learning_rate=0.002")
    assert outcome["status"] == "failed", outcome
    assert f"{run.path / sub} is a symbolic link (to {outside})" in outcome["error"]
    assert _files(outside) == before and run.config_path.read_text() == config_before
    result = evaluate(store)
    assert result.exit_code == 1 and "keep" not in result.output and "symboliclink" in flat_text(result.output)


def test_force_reports_what_it_could_not_clear_and_trains_nothing(store):
    run = the_run(store)
    before = _files(run.checkpoints_dir)
    config_before = run.config_path.read_text()
    undo = bind_read_only(run.checkpoints_dir)
    try:
        outcome = train_in_process(store, "force=true", "algo.learning_rate=0.002")
    finally:
        undo()
    assert outcome["status"] == "failed", outcome
    assert f"--force could not clear run {run.name}: cannot remove {run.checkpoints_dir}" in outcome["error"]
    assert "nothing was changed and nothing was trained" in outcome["error"]
    assert _files(run.checkpoints_dir) == before and run.config_path.read_text() == config_before  # all or nothing
    assert run.status == "done" and run.eval_path(SPLIT).is_file() and run.progress_csv.is_file()
    assert not list(run.path.glob(".cleared-*"))
    again = train_in_process(store)  # the next plain train does not resume the old weights under a new config
    assert again["status"] == "skipped", again


def test_report_refuses_a_linked_default_folder(store, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (store / "smoke" / "report").symlink_to(elsewhere, target_is_directory=True)
    result = cli("report", "--store", str(store))
    assert result.exit_code == 2 and "symboliclink" in flat_text(result.output) and "--out" in result.output
    no_traceback(result)
    assert not list(elsewhere.iterdir())



def test_a_sweep_settings_run_is_checked_up_to_its_experiment_folder(tmp_path):
    """STORE/<experiment>/<env>/<arch>/<setting>/seed_k sits a level deeper than a plain run."""
    root, outside = tmp_path / "store", tmp_path / "outside"
    (outside / "hsn" / "ca_mlp" / "algo.ent_coef=0.05" / "seed_0").mkdir(parents=True)
    root.mkdir()
    (root / "e").symlink_to(outside, target_is_directory=True)
    run = RunDir.of(root, "e", "hsn", "ca_mlp", 0, "algo.ent_coef=0.05")
    assert run.root == root
    assert run.link_problem().startswith(f"{root / 'e'} is a symbolic link (to {outside})")
