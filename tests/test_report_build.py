"""`capcli report` end to end on synthetic stores of real MCAP files."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from typer.testing import CliRunner

from capcli.cli import app
from capcli.report import build_report
from capcli.report._synth import synth_episodes, write_run_record, write_store
from capcli.report.figures import write_figures
from capcli.report.spec import ARCH_COLOUR
from capcli.store.episodes import write_episode_file
from capcli.store.identity import file_sha256
from capcli.store.runs import RunDir

ARCHS = ("id_mlp", "ca_mlp", "ca_cc_gnn")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A 3-seed store with one truncated file, one missing split and two broken training logs."""
    store = tmp_path_factory.mktemp("store")
    write_store(store, seeds=3, teams=2, episodes=2, archs=ARCHS)
    corrupt = RunDir.of(store, "default", "hsn", "ca_mlp", 1).path / "eval" / "new-teams.mcap"
    data = corrupt.read_bytes()
    corrupt.write_bytes(data[: len(data) // 2])
    (RunDir.of(store, "default", "hmt", "ca_mlp", 2).path / "eval" / "large-teams.mcap").unlink()
    (RunDir.of(store, "default", "hmt", "id_mlp", 0).path / "train" / "progress.csv").write_text("a,b\n1,2\n")
    (RunDir.of(store, "default", "hmt", "id_mlp", 1).path / "train" / "progress.csv").unlink()
    logger = logging.getLogger("capcli.report")
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]
    logger.addHandler(handler)
    try:
        out = build_report(store, None, None)
    finally:
        logger.removeHandler(handler)
    return store, out, corrupt, [r.getMessage() for r in records]


def test_report_files_written_in_default_place(built):
    store, out, _, _ = built
    assert out == store / "default" / "report"
    for name in ("REPORT.md", "claims.md", "summary.csv", "summary.parquet", "summary.md", "episodes.parquet"):
        assert (out / name).stat().st_size > 0, name
    report = (out / "REPORT.md").read_text()
    assert f"store: `{store.resolve()}`" in report and "command: `" in report
    for i in range(1, 8):
        assert f"### C{i}: " in report
    assert "![" in report and "](train_teams.png)" in report


def test_corrupt_file_is_named_and_the_rest_is_produced(built):
    _, out, corrupt, messages = built
    assert any(str(corrupt) in m for m in messages)  # the warning names the file
    assert str(corrupt) in (out / "REPORT.md").read_text()
    episodes = pd.read_parquet(out / "episodes.parquet", columns=["env", "arch", "seed", "split", "file"])
    assert str(corrupt) not in set(episodes["file"])
    same_run = episodes[(episodes["env"] == "hsn") & (episodes["arch"] == "ca_mlp") & (episodes["seed"] == 1)]
    assert set(same_run["split"]) == {"train", "new-robots", "large-teams"}
    summary = pd.read_csv(out / "summary.csv")
    row = summary[(summary.env == "hsn") & (summary.split == "new-teams") & (summary.team_size == 3)
                  & (summary.arch == "ca_mlp") & (summary.metric == "return")]
    assert row["n_seeds"].item() == 2  # seed 1 dropped with its file


def test_missing_split_and_logs_are_listed_not_fatal(built):
    _, out, _, _ = built
    report = (out / "REPORT.md").read_text()
    assert "default/hmt/ca_mlp/seed_2: no evaluation of split large-teams" in report
    assert "id_mlp/seed_0: no evaluation of split new-robots" not in report  # ID archs skip it by design
    assert "default/hmt/id_mlp/seed_1: no training log" in report
    assert "progress.csv has no 'time/total_timesteps'" in report


def test_summary_has_every_group_and_statistic(built):
    _, out, _, _ = built
    summary = pd.read_parquet(out / "summary.parquet")
    assert {"n_seeds", "n_episodes", "mean", "std", "iqm", "ci_low", "ci_high", "episode_std"} <= set(summary.columns)
    three = summary[summary["n_seeds"] == 3]
    assert (three["ci_low"] <= three["mean"] + 1e-9).all() and (three["mean"] <= three["ci_high"] + 1e-9).all()
    assert list(summary["split"].drop_duplicates()) == ["train", "new-teams", "new-robots", "large-teams"]
    md = (out / "summary.md").read_text()
    assert "## HMT: new teams (`new-teams`)" in md and "| 3 | CA(MLP) | 3 |" in md


def _image(path: Path) -> np.ndarray:
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"))


def test_figures_are_sane_and_not_blank(built):
    _, out, _, _ = built
    expected = {"training_curves.png", "train_teams.png", "hmt_new-teams_boxes.png", "hmt_new-teams_by_step.png",
                "hmt_large-teams_boxes.png", "hsn_new-robots_by_step.png", "hsn_new-teams_boxes.png"}
    names = {p.name for p in out.glob("*.png")}
    assert expected <= names
    for path in out.glob("*.png"):
        assert 10_000 < path.stat().st_size < 3_000_000, path
        pixels = _image(path)
        h, w, _ = pixels.shape
        assert 300 <= h <= 4000 and 500 <= w <= 5000, (path, pixels.shape)
        assert pixels.std() > 10, path  # not a blank canvas
        assert (pixels.reshape(-1, 3) != 255).any(axis=1).mean() > 0.02, path


def test_each_arch_has_its_colour_in_the_figures(built):
    _, out, _, _ = built
    pixels = _image(out / "train_teams.png").reshape(-1, 3).astype(int)
    for arch, hex_colour in ARCH_COLOUR.items():
        rgb = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)])
        present = (np.abs(pixels - rgb).sum(axis=1) < 12).sum()
        assert (present > 200) == (arch in ARCHS), (arch, present)


def test_known_values_from_mcap_files(tmp_path):
    seed_means = {0: 1.0, 1: 2.0, 2: 3.0, 3: 10.0}
    for seed, mean in seed_means.items():
        df = synth_episodes("hsn", "ca_gnn", seed, "train", teams=2, episodes=2)
        df["return"] = mean + np.array([-0.5, 0.5, -1.0, 1.0])
        df["connected_final"] = [True, False, False, False]
        write_run_record(tmp_path, "exp", "hsn", "ca_gnn", seed)
        path = RunDir.of(tmp_path, "exp", "hsn", "ca_gnn", seed).path / "eval" / "train.mcap"
        rows = df.drop(columns=["experiment", "env", "arch", "seed"]).to_dict("records")
        run = RunDir.of(tmp_path, "exp", "hsn", "ca_gnn", seed)
        meta = {"experiment": "exp", "env": "hsn", "arch": "ca_gnn", "seed": seed, "split": "train",
                "checkpoint_sha256": file_sha256(run.final_checkpoint)}
        write_episode_file(path, meta,
                           [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()} for r in rows])
    out = build_report(tmp_path, "exp", tmp_path / "rep")
    summary = pd.read_csv(out / "summary.csv").set_index("metric")
    r = summary.loc["return"]
    assert (r["n_seeds"], r["n_episodes"]) == (4, 16)
    assert r["mean"] == pytest.approx(4.0) and r["iqm"] == pytest.approx(2.5)
    assert r["std"] == pytest.approx(np.std([1, 2, 3, 10], ddof=1))
    assert summary.loc["connected_final", "mean"] == pytest.approx(25.0)
    claims = (out / "claims.md").read_text()
    assert "**0 hold, 0 do not hold, 7 inconclusive.**" in claims and "runs missing" in claims


def test_parallel_figures_match_serial(tmp_path):
    frame = pd.concat([synth_episodes("hsn", a, s, "new-teams", teams=2, episodes=2) for a in ("ca_mlp", "ca_gnn")
                       for s in range(2)], ignore_index=True)
    curves = pd.DataFrame(columns=["env", "arch", "seed", "step", "return"])
    serial = write_figures(frame, curves, tmp_path / "a", workers=1)
    parallel = write_figures(frame, curves, tmp_path / "b", workers=2)
    assert [f.path.name for f in serial] == [f.path.name for f in parallel] == [
        "hsn_new-teams_boxes.png", "hsn_new-teams_seeds.png", "hsn_new-teams_by_step.png"]
    for f in serial:
        assert (tmp_path / "b" / f.path.name).read_bytes() == f.path.read_bytes()


def test_cli_report_and_its_errors(built, tmp_path):
    store, out, _, _ = built
    runner = CliRunner()
    result = runner.invoke(app, ["report", "--store", str(store), "--out", str(tmp_path / "again")])
    assert result.exit_code == 0, result.output
    assert f"report: {tmp_path / 'again' / 'REPORT.md'}" in result.output
    # Re-runnable and deterministic: the same store gives the same tables.
    assert (tmp_path / "again" / "summary.csv").read_text() == (out / "summary.csv").read_text()
    assert (tmp_path / "again" / "claims.md").read_text() == (out / "claims.md").read_text()

    missing = runner.invoke(app, ["report", "--store", str(tmp_path / "nowhere")])
    assert missing.exit_code == 2 and "no store at" in missing.output

    two = tmp_path / "two"
    for name in ("alpha", "beta"):
        write_store(two, seeds=1, teams=1, episodes=1, envs=("hsn",), archs=("ca_mlp",), splits=("train",),
                    experiment=name)
    ambiguous = runner.invoke(app, ["report", "--store", str(two)])
    assert ambiguous.exit_code == 2 and "alpha, beta" in ambiguous.output and "--experiment" in ambiguous.output
    unknown = runner.invoke(app, ["report", "--store", str(two), "--experiment", "gamma"])
    assert unknown.exit_code == 2 and "no experiment 'gamma'" in unknown.output
    one = runner.invoke(app, ["report", "--store", str(two), "--experiment", "beta"])
    assert one.exit_code == 0, one.output
    assert (two / "beta" / "report" / "REPORT.md").exists()


def test_box_stats_are_matplotlibs_boxplot_stats():
    from matplotlib.cbook import boxplot_stats

    from capcli.report.figures import box_stats

    rng = np.random.default_rng(3)
    cases = [rng.normal(size=2001), np.r_[rng.normal(size=300), 40.0, -55.0], np.array([0.0, 10, 10, 10]),
             np.array([2.5]), rng.integers(0, 3, 64).astype(float)]
    for values in cases:
        want = boxplot_stats(values)[0]  # whis=1.5, as Axes.boxplot
        got = box_stats(values)
        np.testing.assert_allclose(got, [want[k] for k in ("q1", "med", "q3", "whislo", "whishi", "mean")])
    # known answer: the outliers stay beyond the whiskers, which stop at the furthest inlier
    got = box_stats(np.array([1.0, 2, 3, 4, 5, 100]))
    assert (got.q1, got.median, got.q3) == (2.25, 3.5, 4.75) and (got.whislo, got.whishi) == (1.0, 5.0)
    assert got.mean == pytest.approx(115 / 6)
