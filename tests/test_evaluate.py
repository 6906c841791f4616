"""``capcli evaluate``: real (tiny) training runs, real rollouts, real MCAP files."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from capcli.cli import app
from capcli.errors import UserError
from capcli.evaluation import EvalOptions, env_seed, evaluate_store
from capcli.orchestration.config import compose
from capcli.store.episodes import iter_steps, read_episodes, read_metadata, read_summaries
from capcli.store.runs import RunDir, write_config

runner = CliRunner()
RUNS = (("hsn", "ca_gnn"), ("hsn", "id_mlp"), ("hmt", "ca_cc_gnn"))
SMALL = dict(teams=3, episodes=2)


def _train(root: Path, env: str, arch: str, seed: int = 0) -> RunDir:
    from capcli import ppo

    cfg = compose([f"env={env}", f"arch={arch}", "arch.hidden=16", "algo.total_steps=128", "algo.num_envs=4",
                   "algo.num_steps=32", f"algo.checkpoint_every={10**9}", "experiment.name=t", f"seed={seed}"])
    path = RunDir.of(root, "t", env, arch, seed).path
    result = ppo.train(cfg, RunDir(path))
    write_config(path, cfg)
    run = RunDir(path)
    run.write_status("done", steps=result.steps)
    return run


@pytest.fixture(scope="session")
def trained(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("trained")
    for env, arch in RUNS:
        _train(root, env, arch)
    partial = RunDir.of(root, "t", "hsn", "ca_mlp", 0)
    partial.path.mkdir(parents=True)
    partial.write_status("running", steps=0)  # no lock held: reads as interrupted
    return root


@pytest.fixture
def store(trained: Path, tmp_path: Path) -> Path:
    """A private copy of the trained store (tests write eval files into it)."""
    root = tmp_path / "store"
    shutil.copytree(trained, root)
    return root


def _eval(store: Path, split: str = "new-teams", **kw) -> int:
    return evaluate_store(EvalOptions(split=split, store=store, **{**SMALL, **kw}))


def _manual_rollout(run: RunDir, split: str, size: int, teams: int, episodes: int) -> dict[str, np.ndarray]:
    """The episodes of one size, stepped by hand: an independent check of the rollout code."""
    from capcli.envs import make_env
    from capcli.envs.teams import sample_split
    from capcli.policies import act, load_actor

    actor, _ = load_actor(run.final_checkpoint)
    team = sample_split(run.env, split, size, teams, 2023).repeat_interleave(episodes)
    env = make_env(run.env, team.num_envs, size, seed=env_seed(2023, split, size), eval_penalty=True)
    obs = env.reset(team)
    ret = torch.zeros(team.num_envs)
    overlap = torch.zeros(team.num_envs)
    steps = torch.zeros(team.num_envs, dtype=torch.long)
    running = torch.ones(team.num_envs, dtype=torch.bool)
    first_positions = env.positions.clone()
    for _ in range(env.max_steps):
        result = env.step(act(actor, obs, team, env.adjacency))
        obs = result.obs
        ret += result.reward * running
        if "overlap" in result.metrics:
            overlap += result.metrics["overlap"] * running
        steps += running.long()
        running &= ~result.done
    return {"return": ret.numpy(), "steps": steps.numpy(), "overlap": (overlap / steps).numpy(),
            "first_positions": first_positions.numpy(), "capabilities": team.capabilities.numpy()}


def test_metrics_in_the_file_equal_an_independent_rollout(store: Path) -> None:
    assert _eval(store, env="hsn", arch="ca_gnn") == 0
    run = RunDir.of(store, "t", "hsn", "ca_gnn", 0)
    df = read_episodes([run.eval_path("new-teams")])
    assert len(df) == 3 * 3 * 2 and list(df["team_size"].unique()) == [3, 4, 5]
    assert list(df["episode_index"]) == list(range(18))
    for size in (3, 4, 5):
        rows = df[df["team_size"] == size]
        manual = _manual_rollout(run, "new-teams", size, **SMALL)
        np.testing.assert_allclose(rows["return"].to_numpy(), manual["return"], rtol=1e-5)
        np.testing.assert_array_equal(rows["steps"].to_numpy(), manual["steps"])
        np.testing.assert_allclose(rows["overlap"].to_numpy(), manual["overlap"], rtol=1e-5)
        np.testing.assert_allclose(np.array(rows["capabilities"].tolist()), manual["capabilities"], rtol=1e-6)
        assert list(rows["team_index"]) == [0, 0, 1, 1, 2, 2] and list(rows["episode"]) == [0, 1] * 3
        k = int(rows["episode_index"].iloc[1])
        first = next(iter_steps(run.eval_path("new-teams"), k))
        np.testing.assert_allclose(first["positions"], manual["first_positions"][1], atol=1e-4)
    row = df.iloc[0]
    assert len(row["connected_by_step"]) == 81 and row["connected_final"] == row["connected_by_step"][-1]
    assert row["connected_frac"] == pytest.approx(np.mean(row["connected_by_step"]))
    assert {"violations", "collisions", "boundary_violations"} <= set(df.columns)
    meta = read_metadata(run.eval_path("new-teams"))
    assert meta["split"] == "new-teams" and meta["split_seed"] == 2023 and meta["arch"] == "ca_gnn"
    assert meta["config"]["env"]["name"] == "hsn" and meta["git_rev"] and meta["capcli_version"]
    assert set(meta["teams"]) == {"3", "4", "5"} and meta["num_episodes"] == 18


def test_hmt_summaries_and_official_reader_counts(store: Path) -> None:
    from mcap.reader import make_reader

    assert _eval(store, env="hmt", scene="first") == 0
    path = RunDir.of(store, "t", "hmt", "ca_cc_gnn", 0).eval_path("new-teams")
    summaries = read_summaries(path)
    for s in summaries:
        n = s["team_size"]
        assert int(0.5 * n) <= s["quota_lumber"] < int(2 * n) and int(0.5 * n) <= s["quota_concrete"] < int(2 * n)
        for key in ("quota_met_by_step", "lumber_remaining_by_step", "concrete_remaining_by_step"):
            assert len(s[key]) == 100
        assert s["lumber_remaining_by_step"][s["steps"] - 1 :] == [s["lumber_remaining_by_step"][-1]] * (
            101 - s["steps"]
        )
        assert s["steps_to_quota"] == (s["steps"] if s["quota_met"] else 100)
        assert s["quota_met"] == s["quota_met_by_step"][-1]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    counts = {topics[c]: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts["/episode"] == 18
    assert counts["/state"] == sum(s["steps"] + 1 for s in summaries)
    assert counts["/scene"] == sum(s["steps"] + 1 for s in summaries if s["episode"] == 0)
    first = next(iter_steps(path, 0))
    assert first["loads"].shape == (3, 2) and (first["loads"] == 0).all()


def test_same_teams_and_starts_for_two_architectures_and_greedy_is_deterministic(store: Path) -> None:
    assert _eval(store, env="hsn") == 0
    a = RunDir.of(store, "t", "hsn", "ca_gnn", 0).eval_path("new-teams")
    b = RunDir.of(store, "t", "hsn", "id_mlp", 0).eval_path("new-teams")
    assert read_metadata(a)["teams"] == read_metadata(b)["teams"]
    da, db = read_episodes([a]), read_episodes([b])
    assert da["capabilities"].tolist() == db["capabilities"].tolist() and da["ids"].tolist() == db["ids"].tolist()
    for k in (0, 7, 17):
        np.testing.assert_array_equal(next(iter_steps(a, k))["positions"], next(iter_steps(b, k))["positions"])
    assert (read_metadata(a)["arch"], read_metadata(b)["arch"]) == ("ca_gnn", "id_mlp")

    assert _eval(store, env="hsn", arch="ca_gnn", force=True) == 0
    again = read_episodes([a])
    cols = ["return", "steps", "overlap", "connected_by_step"]
    assert again[cols].equals(da[cols])
    steps_before = [s["positions"] for s in iter_steps(a, 5)]
    assert all(np.array_equal(x, y["positions"]) for x, y in zip(steps_before, iter_steps(a, 5)))

    assert _eval(store, env="hsn", arch="ca_gnn", force=True, stochastic=True) == 0
    sampled = read_episodes([a])
    assert not np.allclose(sampled["return"], da["return"])
    assert _eval(store, env="hsn", arch="ca_gnn", force=True, stochastic=True) == 0
    assert read_episodes([a])["return"].tolist() == sampled["return"].tolist()


def test_id_runs_skipped_on_new_robots_and_partial_runs_noted(store: Path, capsys) -> None:
    assert _eval(store, split="new-robots", env="hsn") == 0
    err = capsys.readouterr().err
    skips = [line for line in err.splitlines() if "skip" in line]
    assert len([s for s in skips if "id_mlp" in s]) == 1 and "training pool" in err
    assert any("ca_mlp" in s and "not finished" in s for s in skips)
    assert RunDir.of(store, "t", "hsn", "ca_gnn", 0).eval_path("new-robots").exists()
    assert not RunDir.of(store, "t", "hsn", "id_mlp", 0).eval_path("new-robots").exists()
    ids = read_episodes([RunDir.of(store, "t", "hsn", "ca_gnn", 0).eval_path("new-robots")])["ids"]
    assert all(i == -1 for team in ids for i in team)
    # only ID runs left to evaluate: a note each, not an error
    assert _eval(store, split="new-robots", arch="id_mlp") == 0


def test_large_teams_run_id_architectures(store: Path) -> None:
    assert _eval(store, split="large-teams", env="hsn", arch="id_mlp", teams=1, episodes=1) == 0
    df = read_episodes([RunDir.of(store, "t", "hsn", "id_mlp", 0).eval_path("large-teams")])
    assert sorted(df["team_size"]) == [8, 10, 15]


def test_existing_file_kept_unless_force_and_cli_errors(store: Path) -> None:
    args = [
        "evaluate",
        "--split",
        "train",
        "--store",
        str(store),
        "--env",
        "hsn",
        "--arch",
        "ca_gnn",
        "--teams",
        "2",
        "--episodes",
        "1",
    ]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    path = RunDir.of(store, "t", "hsn", "ca_gnn", 0).eval_path("train")
    assert "written" in first.output and path.is_file()
    stamp = path.stat().st_mtime_ns
    second = runner.invoke(app, args)
    assert second.exit_code == 0 and "keep" in second.output and path.stat().st_mtime_ns == stamp
    assert "2 episodes already there" in second.output
    assert runner.invoke(app, [*args, "--force"]).exit_code == 0 and path.stat().st_mtime_ns != stamp
    data = path.read_bytes()
    path.write_bytes(data[:-100])
    cut = runner.invoke(app, args)
    assert cut.exit_code == 0 and "truncated or corrupt" in cut.output and path.stat().st_size == len(data) - 100
    path.write_bytes(data)
    assert read_summaries(path)[0]["capabilities"] == read_metadata(path)["teams"]["4"]["capabilities"][0]

    for bad, message in ((["--split", "nope"], "unknown split"), (["--split", "train", "--env", "xyz"], "unknown env"),
                         (["--split", "new-teams", "--scene", "some"], "unknown --scene"),
                         (["--split", "new-teams", "--arch", "mlp"], "unknown architecture")):
        result = runner.invoke(app, ["evaluate", "--store", str(store), *bad])
        assert result.exit_code == 2 and message in result.output, result.output
    empty = runner.invoke(app, ["evaluate", "--split", "new-teams", "--store", str(store / "nothing")])
    assert empty.exit_code == 2 and "capcli train" in empty.output
    unfinished = runner.invoke(app, ["evaluate", "--split", "new-teams", "--store", str(store), "--arch", "ca_mlp"])
    assert unfinished.exit_code == 2 and "no finished runs" in unfinished.output


def test_a_broken_run_fails_alone_with_exit_code_1(store: Path, capsys) -> None:
    RunDir.of(store, "t", "hsn", "id_mlp", 0).final_checkpoint.write_bytes(b"not a checkpoint")
    assert _eval(store, env="hsn") == 1
    assert "FAILED t/hsn/id_mlp/seed_0" in capsys.readouterr().err
    assert RunDir.of(store, "t", "hsn", "ca_gnn", 0).eval_path("new-teams").exists()
    assert not RunDir.of(store, "t", "hsn", "id_mlp", 0).eval_path("new-teams").exists()


def test_killed_evaluation_leaves_no_final_file(store: Path) -> None:
    run = RunDir.of(store, "t", "hmt", "ca_cc_gnn", 0)
    cmd = [sys.executable, "-m", "capcli", "evaluate", "--split", "new-teams", "--store", str(store), "--env", "hmt",
           "--teams", "60", "--episodes", "10", "--scene", "all"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            temps = list(run.eval_dir.glob(".new-teams.mcap.*.tmp")) if run.eval_dir.exists() else []
            if temps and temps[0].stat().st_size > 0:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "evaluation finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not run.eval_path("new-teams").exists()
    assert list(run.eval_dir.glob(".new-teams.mcap.*.tmp"))  # the partial file lies under a temporary name only
    assert _eval(store, env="hmt") == 0 and len(read_summaries(run.eval_path("new-teams"))) == 18


def test_truncated_file_reported_by_name_and_repaired_via_cli(store: Path) -> None:
    assert _eval(store, env="hsn", arch="ca_gnn") == 0
    path = RunDir.of(store, "t", "hsn", "ca_gnn", 0).eval_path("new-teams")
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.8)])
    with pytest.raises(UserError) as err:
        read_episodes([path])
    assert str(path) in str(err.value) and "capcli store repair" in str(err.value)
    shown = runner.invoke(
        app, ["replay", str(path.parent.parent), "--split", "new-teams", "--out", str(path.parent / "x.png")]
    )
    assert shown.exit_code == 2 and "truncated" in shown.output and "new-teams.mcap" in shown.output.replace("\n", "")
    fixed = runner.invoke(app, ["store", "repair", str(path)])
    assert fixed.exit_code == 0, fixed.output
    repaired = read_episodes([path.with_suffix(".repaired.mcap")])
    assert 0 < len(repaired) < 18 and list(repaired["episode_index"]) == list(range(len(repaired)))
    assert json.loads(json.dumps(repaired["return"].tolist()))


def test_steps_first_keeps_every_summary_but_states_of_first_episodes_only(store: Path):
    assert _eval(store, steps="all", env="hmt") == 0
    run = RunDir.of(store, "t", "hmt", "ca_cc_gnn", 0)
    full = run.eval_path("new-teams")
    full_size, full_summaries = full.stat().st_size, read_summaries(full)
    assert _eval(store, steps="first", env="hmt", force=True) == 0
    slim = run.eval_path("new-teams")
    summaries = read_summaries(slim)
    assert [s["return"] for s in summaries] == [s["return"] for s in full_summaries]  # same numbers
    assert read_metadata(slim)["per_step"] == "first"
    episodes = SMALL["episodes"]
    first = [s["episode_index"] for s in summaries if s["episode_index"] % episodes == 0]
    assert len(list(iter_steps(slim, first[0]))) == summaries[first[0]]["steps"] + 1
    assert list(iter_steps(slim, first[0] + 1)) == []  # not the first of its team: summary only
    assert slim.stat().st_size < full_size
    result = CliRunner().invoke(app, ["replay", str(run.path), "--split", "new-teams", "--episode",
                                      str(first[0] + 1), "--out", str(store / "x.png")])
    assert result.exit_code != 0 and "has no per-step record" in result.output
    with pytest.raises(UserError, match="unknown --steps 'some'"):
        _eval(store, steps="some")
