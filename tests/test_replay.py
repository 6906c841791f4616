"""``capcli replay``: images drawn from an episode file alone."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from capcli.cli import app
from capcli.envs.world import world_geometry
from capcli.errors import UserError
from capcli.replay import replay_episode
from capcli.store.episodes import write_episode_file
from capcli.store.episodes.scene import LOAD_COLOURS

runner = CliRunner()
LUMBER_RGB = tuple(round(255 * c) for c in LOAD_COLOURS[0])


def _hmt_run(tmp_path: Path, carrying: bool, length: int = 6) -> Path:
    run_dir = tmp_path / f"store/t/hmt/ca_gnn/seed_{int(carrying)}"
    n = 2
    positions = np.zeros((length + 1, n, 2))
    positions[:, 0, 0] = np.linspace(0.0, 0.6, length + 1)
    positions[:, 1] = [-0.4, -0.8]
    loads = np.zeros((length + 1, n, 2))
    loads[-1, 0] = (0.7, 0.0) if carrying else (0.0, 0.0)  # robot 0 ends carrying lumber
    steps = {"positions": positions, "velocities": np.zeros_like(positions), "actions": np.full((length, n), 2),
             "rewards": np.full(length, -0.01), "loads": loads}
    summary = {
        "split": "new-robots",
        "team_index": 0,
        "team_size": n,
        "episode": 0,
        "capabilities": [[0.7, 0.3], [0.0, 1.0]],
        "ids": [-1, -1],
        "return": -0.06,
        "steps": length,
        "quota_met": False,
        "quota_lumber": 2,
        "quota_concrete": 3,
    }
    meta = {"env": "hmt", "arch": "ca_gnn", "seed": 0, "split": "new-robots", "experiment": "t",
            "world": world_geometry("hmt"), "num_episodes": 1}
    write_episode_file(run_dir / "eval" / "new-robots.mcap", meta, [summary], [steps], step_seconds=0.1)
    return run_dir


def _count_rgb(path: Path, rgb: tuple[int, int, int]) -> int:
    pixels = np.asarray(Image.open(path).convert("RGB")).astype(int)
    return int((np.abs(pixels - np.array(rgb)).max(-1) <= 2).sum())


def test_png_shows_loads_in_their_material_colour(tmp_path: Path) -> None:
    loaded = replay_episode(_hmt_run(tmp_path, True), "new-robots", 0, tmp_path / "loaded.png")
    empty = replay_episode(_hmt_run(tmp_path, False), "new-robots", 0, tmp_path / "empty.png")
    assert Image.open(loaded).format == "PNG" and Image.open(loaded).size[0] > 400
    assert _count_rgb(loaded, LUMBER_RGB) > 30  # the filled marker of the lumber carrier
    assert _count_rgb(empty, LUMBER_RGB) < 5


def test_gif_has_one_frame_per_step_and_cli_writes_it(tmp_path: Path) -> None:
    run_dir = _hmt_run(tmp_path, True, length=4)
    out = tmp_path / "ep.gif"
    result = runner.invoke(app, ["replay", str(run_dir), "--split", "new-robots", "--episode", "0", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert f"wrote {out}" in result.output.replace("\n", "")
    assert Image.open(out).n_frames == 5
    assert not list(tmp_path.glob(".ep.*"))  # no temporary left behind


def test_hsn_png_draws_sensing_discs(tmp_path: Path) -> None:
    run_dir = tmp_path / "store/t/hsn/ca_gnn/seed_0"
    positions = np.tile(np.array([[-0.8, 0.0], [0.8, 0.0]]), (3, 1, 1))
    steps = {"positions": positions, "velocities": np.zeros_like(positions), "actions": np.zeros((2, 2), int),
             "rewards": np.zeros(2), "loads": np.zeros((3, 2, 0))}
    summaries = [
        {
            "team_index": 0,
            "team_size": 2,
            "capabilities": [[r], [0.3]],
            "ids": [0, 1],
            "return": 0.0,
            "steps": 2,
            "overlap": 0.0,
            "connected_final": False,
        }
        for r in (0.2, 0.6)
    ]
    write_episode_file(run_dir / "eval/train.mcap", {"env": "hsn", "seed": 0}, summaries, [steps, steps])
    small = replay_episode(run_dir, "train", 0, tmp_path / "small.png")
    large = replay_episode(run_dir, "train", 1, tmp_path / "large.png")
    # robot 0's disc: matplotlib's C0 at alpha 0.15 over white; a larger radius tints more pixels
    disc_rgb = tuple(round(0.15 * c + 0.85 * 255) for c in (31, 119, 180))
    assert _count_rgb(large, disc_rgb) > 4 * _count_rgb(small, disc_rgb) > 0


def test_replay_errors_say_what_to_do(tmp_path: Path) -> None:
    run_dir = _hmt_run(tmp_path, True)
    with pytest.raises(UserError, match=r"\.png .* or \.gif"):
        replay_episode(run_dir, "new-robots", 0, tmp_path / "x.jpg")
    with pytest.raises(UserError, match="this run has: new-robots"):
        replay_episode(run_dir, "new-teams", 0, tmp_path / "x.png")
    with pytest.raises(UserError, match="no episode 3"):
        replay_episode(run_dir, "new-robots", 3, tmp_path / "x.png")
    result = runner.invoke(
        app, ["replay", str(tmp_path / "nowhere"), "--split", "train", "--out", str(tmp_path / "x.png")]
    )
    assert result.exit_code == 2 and "nowhere does not exist" in result.output and "evaluate" not in result.output
    assert "capcli runs" in result.output
    (tmp_path / "empty_run").mkdir()
    with pytest.raises(UserError, match="capcli evaluate --split train"):
        replay_episode(tmp_path / "empty_run", "train", 0, tmp_path / "x.png")


def test_gif_takes_a_few_pngs_worth_of_time(tmp_path: Path) -> None:
    """A 40-step GIF costs a handful of PNGs (the static scene is drawn once); redrawing every frame took ~30.
    Counted in this process's CPU time, so that other test processes on the cores do not move the ratio."""
    run_dir = _hmt_run(tmp_path, True, length=40)
    replay_episode(run_dir, "new-robots", 0, tmp_path / "warm.png")  # fonts, caches
    png = []
    for k in range(3):
        start = time.process_time()
        replay_episode(run_dir, "new-robots", 0, tmp_path / f"one{k}.png")
        png.append(time.process_time() - start)
    start = time.process_time()
    replay_episode(run_dir, "new-robots", 0, tmp_path / "ep.gif")
    gif = time.process_time() - start
    assert Image.open(tmp_path / "ep.gif").n_frames == 41
    assert gif < 15 * sorted(png)[1], f"GIF {gif:.2f} s vs one PNG {sorted(png)[1]:.2f} s"
