"""Figures fit for a paper (issue 30): files in PNG, PDF and SVG at a chosen dpi, read back by a real PDF
renderer; env steps in thousands and millions; the seed-level interval figure beside the box plots, whose
caption and title say what they pool; the quota remaining clipped at 0; training panels that hold no
information left out, and said so."""

from __future__ import annotations

import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
from PIL import Image
from typer.testing import CliRunner

from capcli.cli import app
from capcli.errors import UserError
from capcli.report._synth import synth_frame, write_store
from capcli.report.figures import (
    box_figure,
    env_step_curves,
    seeds_figure,
    train_teams_figure,
    training_figure,
    write_figures,
)
from capcli.report.figures_base import output, parse_formats, step_label, steps_axis
from capcli.report.figures_seeds import seed_summary
from capcli.report.stats import seed_scores

ARCHS = ("id_mlp", "ca_mlp")


@pytest.fixture(scope="module")
def episodes() -> pd.DataFrame:
    return synth_frame(seeds=3, envs=("hmt", "hsn"), archs=ARCHS, splits=("train", "new-teams"), teams=2,
                       episodes=2)


def curves(flat_quota: bool = False, top: int = 10_000_000) -> pd.DataFrame:
    """Training logs of 2 envs x 2 archs x 3 seeds up to ``top`` env steps; HMT's quota panels flat or rising."""
    rows = []
    steps = np.linspace(top / 20, top, 20)
    for env in ("hmt", "hsn"):
        for arch in ARCHS:
            for seed in range(3):
                rising = steps / top
                row = pd.DataFrame({"env": env, "arch": arch, "seed": seed, "step": steps,
                                    "return": -100 * (1 - rising) + seed})
                if env == "hmt":
                    row["quota_met"] = 0.0 if flat_quota else 0.6 * rising
                    row["steps_to_quota"] = 100.0 if flat_quota else 100 - 20 * rising
                rows.append(row)
    return pd.concat(rows, ignore_index=True)


def _pixels(path: Path) -> np.ndarray:
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"))


def _not_blank(pixels: np.ndarray) -> bool:
    return pixels.std() > 10 and (pixels.reshape(-1, 3) != 255).any(axis=1).mean() > 0.02


@pytest.mark.parametrize("x, top, label", [(2e6, 1e7, "2M"), (1e7, 1e7, "10M"), (5e5, 2e6, "0.5M"),
                                           (2e5, 2e5, "200k"), (0.0, 1e7, "0"), (3e5, 1e7, "0.3M"),
                                           (5e3, 2e4, "5k"), (512, 1024, "512")])
def test_env_steps_read_in_thousands_and_millions(x, top, label):
    assert step_label(x, top) == label


def test_the_step_axis_has_no_offset_and_ticks_in_millions():
    fig, ax = plt.subplots()
    ax.plot([0, 1e7], [0, 1])
    steps_axis(ax, 1e7)
    fig.canvas.draw()
    low, high = ax.get_xlim()
    labels = [t.get_text() for t in ax.get_xticklabels() if low <= t.get_position()[0] <= high]
    plt.close(fig)
    assert ax.xaxis.get_offset_text().get_text() == ""
    assert "10M" in labels and all(re.fullmatch(r"0|\d+(\.\d+)?M", t) for t in labels), labels


def test_every_figure_in_every_format_at_the_dpi_asked(episodes, tmp_path):
    with output(("png", "pdf", "svg"), dpi=150):
        figures = write_figures(episodes, curves(), tmp_path)
    names = {f.path.name for f in figures}
    assert {"training_curves.png", "train_teams.png", "hmt_new-teams_boxes.png", "hmt_new-teams_seeds.png",
            "hmt_train_seeds.png", "hsn_new-teams_seeds.png", "hmt_new-teams_by_step.png"} <= names
    for figure in figures:
        assert figure.path.suffix == ".png"  # REPORT.md shows the PNG, and links the others
        assert f"[PDF]({figure.path.stem}.pdf)" in figure.caption and f"[SVG]({figure.path.stem}.svg)" in figure.caption
        pdf, svg = figure.path.with_suffix(".pdf"), figure.path.with_suffix(".svg")
        assert pdf.read_bytes().startswith(b"%PDF-") and b"/FontFile2" in pdf.read_bytes()  # TrueType embedded
        assert ET.parse(svg).getroot().tag.endswith("svg")
        assert _not_blank(_pixels(figure.path)), figure.path
    # the training figure's env-step ticks, as the SVG writes each text: '10M', never a '1e7' offset
    svg_text = (tmp_path / "training_curves.svg").read_text()
    assert "<!-- 10M -->" in svg_text and "<!-- 2M -->" in svg_text and "1e7" not in svg_text
    with output(("png",), dpi=100):
        training_figure(curves(), tmp_path / "at100.png")
    assert _pixels(tmp_path / "training_curves.png").shape[1] == pytest.approx(
        1.5 * _pixels(tmp_path / "at100.png").shape[1], abs=2)
    assert not (tmp_path / "at100.pdf").exists()


def test_vector_files_are_the_same_bytes_each_time(tmp_path):
    with output(("pdf", "svg")):
        first = training_figure(curves(), tmp_path / "a.png")
        training_figure(curves(), tmp_path / "b.png")
    assert first is not None and first.path.name == "a.svg"  # without a PNG, REPORT.md shows the SVG
    assert not (tmp_path / "a.png").exists()
    for suffix in (".pdf", ".svg"):
        assert (tmp_path / f"a{suffix}").read_bytes() == (tmp_path / f"b{suffix}").read_bytes(), suffix


@pytest.mark.skipif(shutil.which("pdftoppm") is None, reason="pdftoppm (poppler-utils) is not installed")
def test_pdfs_render_with_pdftoppm(episodes, tmp_path):
    with output(("pdf",)):
        figures = write_figures(episodes[episodes["env"] == "hmt"], curves(), tmp_path)
    assert figures and all(f.path.suffix == ".pdf" for f in figures)
    for name in ("training_curves", "hmt_new-teams_seeds", "hmt_new-teams_boxes"):
        pdf = tmp_path / f"{name}.pdf"
        subprocess.run(["pdftoppm", "-png", "-r", "60", "-singlefile", str(pdf), str(tmp_path / f"page_{name}")],
                       check=True, capture_output=True, timeout=60)
        pixels = _pixels(tmp_path / f"page_{name}.png")
        assert _not_blank(pixels), name
        info = subprocess.run(["pdfinfo", str(pdf)], check=True, capture_output=True, text=True).stdout
        assert re.search(r"^Pages:\s+1$", info, re.M), info


def test_formats_are_checked(tmp_path):
    assert parse_formats("PNG, pdf,.svg,pdf") == ("png", "pdf", "svg")
    with pytest.raises(UserError, match="bmp"):
        parse_formats("png,bmp")
    with pytest.raises(UserError):
        parse_formats(" , ")
    runner = CliRunner()
    bad = runner.invoke(app, ["report", "--store", str(tmp_path), "--format", "png,bmp"])
    assert bad.exit_code == 2 and "unknown figure format 'bmp'" in bad.output and "Traceback" not in bad.output
    low = runner.invoke(app, ["report", "--store", str(tmp_path), "--dpi", "10"])
    assert low.exit_code == 2
    assert "--format" in runner.invoke(app, ["report", "--help"]).output


def test_cli_report_format_pdf_writes_pdfs(tmp_path):
    store = tmp_path / "store"
    write_store(store, seeds=2, teams=1, episodes=2, envs=("hmt",), archs=("ca_mlp",))
    result = CliRunner().invoke(app, ["report", "--store", str(store), "--format", "pdf,png", "--dpi", "80"])
    assert result.exit_code == 0, result.output
    report = store / "default" / "report"
    pdfs = {p.stem for p in report.glob("*.pdf")}
    assert {"training_curves", "train_teams", "hmt_new-teams_boxes", "hmt_new-teams_seeds"} <= pdfs
    assert pdfs == {p.stem for p in report.glob("*.png")}
    text = (report / "REPORT.md").read_text()
    assert "](hmt_new-teams_seeds.png)" in text and "[PDF](hmt_new-teams_seeds.pdf)" in text


def test_the_seed_level_view_is_one_value_per_run(episodes, tmp_path):
    part = episodes[(episodes["env"] == "hmt") & (episodes["split"] == "new-teams")]
    scores, summary = seed_summary(part)
    ret = scores[(scores["metric"] == "return") & (scores["team_size"] == 4)]
    assert len(ret) == len(ARCHS) * 3  # one value per run, however many episodes it has
    by_hand = part[part["team_size"] == 4].groupby(["arch", "seed"])["return"].mean()
    assert np.allclose(ret.set_index(["arch", "seed"])["value"].sort_index(), by_hand.sort_index())
    row = summary[(summary["metric"] == "return") & (summary["team_size"] == 4)].set_index("arch")
    assert np.allclose(row["mean"], by_hand.groupby("arch").mean().loc[row.index])
    assert (row["ci_low"] <= row["mean"]).all() and (row["mean"] <= row["ci_high"]).all()
    assert len(seed_scores(part)) == len(scores)


def test_box_plots_say_what_they_pool(episodes, tmp_path):
    hmt = episodes[episodes["env"] == "hmt"]
    with output(("svg",)):
        boxes = box_figure(hmt[hmt["split"] == "new-teams"], "hmt", "new-teams", tmp_path / "boxes.png")
        train = train_teams_figure(hmt[hmt["split"] == "train"], tmp_path / "train.png")
        seeds = seeds_figure(hmt[hmt["split"] == "new-teams"], "hmt", "new-teams", tmp_path / "seeds.png")
    assert boxes is not None and train is not None and seeds is not None
    assert "every episode of every seed" in boxes.caption and "every episode of every seed" in train.caption
    assert "one run's mean over its episodes" in seeds.caption
    assert "<!-- HMT: new teams (boxes pool every episode of every seed) -->" in boxes.path.read_text()
    assert "one value per run" in seeds.path.read_text()


def test_quota_remaining_is_clipped_at_zero_per_episode(episodes):
    frame = episodes[(episodes["env"] == "hmt") & (episodes["split"] == "new-teams")].copy()
    over = [np.linspace(1.0, -0.5, len(row)).round(6).tolist() for row in frame["lumber_remaining_by_step"]]
    frame["lumber_remaining_by_step"] = over  # every team over-delivers lumber by half its quota
    curve = env_step_curves(frame, "hmt")["lumber_remaining_by_step"]
    for c in curve.values():
        assert np.nanmin(c.mean) == 0.0 and c.mean[-1] == 0.0 and c.mean[0] == pytest.approx(100.0)


def test_training_panels_without_information_are_left_out_and_said_so(tmp_path):
    flat = training_figure(curves(flat_quota=True), tmp_path / "flat.png")
    full = training_figure(curves(), tmp_path / "full.png")
    assert flat is not None and full is not None
    assert "Left out" in flat.caption and "% episodes meeting the quota (0 in every update" in flat.caption
    assert "steps to quota (100 in every update" in flat.caption and "per_unit" in flat.caption
    assert "Left out" not in full.caption
    # two panels (HMT and HSN return) against four
    assert _pixels(tmp_path / "flat.png").shape[1] < 0.6 * _pixels(tmp_path / "full.png").shape[1]
