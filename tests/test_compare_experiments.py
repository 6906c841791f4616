"""scripts/compare_experiments.py: two experiments' run_scores.csv, tested run by run (known answers)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "compare_experiments.py"
SIZES = (8, 10, 15)


def _scores(values: dict[str, np.ndarray]) -> pd.DataFrame:
    """run_scores.csv rows: values[arch] is (seeds x sizes) of quota_met on hmt large-teams."""
    rows = [dict(env="hmt", split="large-teams", team_size=n, arch=arch, seed=seed, metric="quota_met",
                 value=float(v[seed, j]), n_episodes=1000)
            for arch, v in values.items() for seed in range(len(v)) for j, n in enumerate(SIZES)]
    rows.append(dict(env="hmt", split="train", team_size=4, arch="ca_gnn", seed=0, metric="quota_met", value=99.0,
                     n_episodes=1000))  # another split: never read
    return pd.DataFrame(rows)


def _run(tmp_path: Path, base: pd.DataFrame, variant: pd.DataFrame, *extra: str) -> subprocess.CompletedProcess:
    base.to_csv(tmp_path / "base.csv", index=False)
    variant.to_csv(tmp_path / "variant.csv", index=False)
    return subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "base.csv"), str(tmp_path / "variant.csv"),
                           "--env", "hmt", "--split", "large-teams", "--metric", "quota_met", *extra],
                          capture_output=True, text=True, timeout=120)


def test_separated_runs_get_the_smallest_p_holm_corrected_and_equal_ones_do_not(tmp_path):
    rng = np.random.default_rng(0)
    low = rng.uniform(0, 0.2, (5, 3))
    base = _scores({"ca_gnn": low, "ca_cc_gnn": low + 0.05})
    variant = _scores({"ca_gnn": low + 0.7, "ca_cc_gnn": low + 0.05})  # ca_cc_gnn: the very same runs
    done = _run(tmp_path, base, variant, "--json", str(tmp_path / "out.json"))
    assert done.returncode == 0, done.stderr
    rows = {r["arch"]: r for r in json.loads((tmp_path / "out.json").read_text())}
    assert rows["ca_gnn"]["smallest_p"] == pytest.approx(1 / 252)
    # every relabelling but the true one puts fewer of the high runs on the variant's side: p = 1/252 exactly,
    # then Holm over the two archs doubles the smaller p
    assert rows["ca_gnn"]["p_variant_above"] == pytest.approx(1 / 252)
    assert rows["ca_gnn"]["holm_above"] == pytest.approx(2 / 252)
    assert rows["ca_gnn"]["p_variant_below"] > 0.9
    assert rows["ca_cc_gnn"]["p_variant_above"] > 0.4 and rows["ca_cc_gnn"]["p_variant_below"] > 0.4
    assert rows["ca_gnn"]["sizes"] == list(SIZES)
    assert rows["ca_gnn"]["variant"] == pytest.approx((low + 0.7).mean(axis=0).round(4).tolist())
    assert "ca_gnn (5 vs 5 runs) 8:" in done.stdout


def test_different_sizes_or_a_missing_file_are_named(tmp_path):
    base = _scores({"ca_gnn": np.zeros((3, 3))})
    variant = _scores({"ca_gnn": np.ones((3, 3))})
    variant = variant[variant["team_size"] != 15]
    done = _run(tmp_path, base, variant)
    assert done.returncode != 0 and "the variant was scored at sizes [8, 10], the base at [8, 10, 15]" in done.stderr
    missing = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "nowhere.csv"), str(tmp_path / "base.csv"),
                              "--env", "hmt", "--split", "large-teams", "--metric", "quota_met"],
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode != 0 and "nowhere.csv: no such file" in missing.stderr
