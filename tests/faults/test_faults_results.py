"""Fault injection (issue 29 §7-§11): wrong results. Nothing non-finite is counted, nothing the report would
refuse is kept by evaluate, a cloned run counts nowhere, and a changed config is never skipped as done."""

from __future__ import annotations

import math
import shutil

import pytest
import yaml
from faults_common import SPLIT, cli, evaluate, flat_text, no_traceback, rewrite_episode_file, the_run

from capcli.store.runs import RunDir

# --- §8: an actor whose logits are NaN at evaluation fails the evaluation ---------------------

NAN_AT_EVAL = '''
import torch
from torch import nn
from capcli.specs import ArchSpec, Inputs
from capcli.policies.mlp import build_ca_mlp


class NanAtEval(nn.Module):
    """CA(MLP) in training; NaN logits once in eval mode (what evaluation runs)."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def inputs(self, obs, team):
        return self.inner.inputs(obs, team)

    def forward_inputs(self, x, adjacency=None):
        out = self.inner.forward_inputs(x)
        return out if self.training else out * float("nan")

    def forward(self, obs, team, adjacency=None):
        return self.forward_inputs(self.inputs(obs, team))


def build(obs_dim, cap_dim, config):
    return NanAtEval(build_ca_mlp(obs_dim, cap_dim, config))


SPEC = ArchSpec("nan_at_eval", "NaN at eval", "#123456", Inputs.CAPABILITY, False, build)
'''


def test_nan_actions_at_evaluation_fail_it_greedy_and_stochastic(tmp_path, monkeypatch):
    conf = tmp_path / "myconf"
    conf.mkdir()
    (conf / "plugins.yaml").write_text("archs: ['nan_at_eval_mod:SPEC']\n")
    (conf / "nan_at_eval_mod.py").write_text(NAN_AT_EVAL)
    monkeypatch.syspath_prepend(str(conf))
    store = tmp_path / "store"
    trained = cli("train", "--store", str(store), "--config-dir", str(conf), "arch=nan_at_eval", "experiment=smoke",
                  "algo.total_steps=256")
    assert trained.exit_code == 0, trained.output
    (run,) = [RunDir(p) for p in store.glob("smoke/*/nan_at_eval/seed_0")]
    for extra in ((), ("--stochastic",)):
        result = evaluate(store, *extra)
        assert result.exit_code == 1, result.output
        assert "logitsarenotfinite" in flat_text(result.output), result.output
        no_traceback(result)
        assert not run.eval_path(SPLIT).exists() and not list(run.eval_dir.glob(".*.tmp"))


# --- §9: a non-finite metric refuses its file, naming it and the episode ----------------------

NON_FINITE = {
    "one NaN": (lambda s: {**s, "return": math.nan} if s["episode_index"] == 1 else s, "episode 1: return is nan"),
    "all NaN": (lambda s: {**s, "return": math.nan}, "episode 0: return is nan"),
    "one +Inf": (lambda s: {**s, "return": math.inf} if s["episode_index"] == 2 else s, "episode 2: return is inf"),
    "one -Inf": (lambda s: {**s, "return": -math.inf} if s["episode_index"] == 3 else s,
                 "episode 3: return is -inf"),
}


@pytest.mark.parametrize("case", list(NON_FINITE))
def test_a_non_finite_return_refuses_the_file_by_name_and_episode(store, tmp_path, case):
    change, why = NON_FINITE[case]
    run = the_run(store)
    assert evaluate(store, "--split", "train").exit_code == 0  # a second split, so the report goes on
    hostile = run.eval_path(SPLIT)
    rewrite_episode_file(hostile, summary=change)
    out = tmp_path / "report"
    report = cli("report", "--store", str(store), "--out", str(out))
    assert report.exit_code == 0, report.output
    no_traceback(report)
    text = " ".join((out / "REPORT.md").read_text().split())
    assert f"skipped unreadable episode file {hostile}" in text and why in text, text
    summary = (out / "summary.csv").read_text()
    assert ",train," in summary and SPLIT not in summary


# --- §10: evaluate rewrites what the report would refuse --------------------------------------

def _renamed_split(run: RunDir) -> None:
    run.eval_path(SPLIT).rename(run.eval_path("train"))


def _renamed_variant(run: RunDir) -> None:
    run.eval_path(SPLIT).rename(run.eval_dir / f"{SPLIT}@comm_radius=0.6.mcap")


KEPT_BUT_REFUSED = {
    "metadata config not JSON": ({"config": "{not json"}, None, None, SPLIT),
    "seed abc": ({"seed": "abc"}, None, None, SPLIT),
    "/episode not an object": (None, lambda s: [s], None, SPLIT),
    "return abc": (None, lambda s: {**s, "return": "abc"}, None, SPLIT),
    "return NaN": (None, lambda s: {**s, "return": math.nan}, None, SPLIT),
    "renamed to another split": (None, None, _renamed_split, "train"),
    "renamed comm-radius variant": (None, None, _renamed_variant, f"{SPLIT}@comm_radius=0.6"),
}


@pytest.mark.parametrize("case", list(KEPT_BUT_REFUSED))
def test_evaluate_rewrites_a_file_the_report_would_refuse(store, case):
    metadata, summary, move, split = KEPT_BUT_REFUSED[case]
    run = the_run(store)
    if metadata or summary:
        rewrite_episode_file(run.eval_path(SPLIT), metadata, summary)
    if move:
        move(run)
    path = run.eval_path(split)
    before = path.read_bytes()
    args = ["--split", split.split("@")[0]] + (["--comm-radius", "0.6"] if "@" in split else [])
    result = cli("evaluate", "--store", str(store), *args, "--teams", "2", "--episodes", "2", "--sizes", "4")
    assert result.exit_code == 0, result.output
    assert "re-evaluate" in result.output and "keep" not in result.output, result.output
    assert path.read_bytes() != before
    report = cli("report", "--store", str(store), "--out", str(store.parent / "report"))
    assert report.exit_code == 0 and "skipped unreadable" not in (store.parent / "report" / "REPORT.md").read_text()


# --- §7: a cloned run folder counts nowhere ------------------------------------------------


def test_a_cloned_run_folder_counts_nowhere(store, tmp_path):
    run = the_run(store)
    clone = run.path.parent / "seed_7"
    shutil.copytree(run.path, clone, symlinks=True)
    out = tmp_path / "report"
    report = cli("report", "--store", str(store), "--out", str(out))
    assert report.exit_code == 0, report.output
    no_traceback(report)
    text = " ".join((out / "REPORT.md").read_text().split())
    assert f"skipped run folder {clone}: its config.yaml is run {run.name}" in text, text
    without = text.replace(str(clone), "")
    assert "seed 7" not in without and "seed_7" not in without and "7" not in _seed_lists(without), text
    assert "missing runs" not in text


def _seed_lists(text: str) -> str:
    """The seed lists REPORT.md prints ("seeds 0, 1, 7, 8")."""
    import re

    return " ".join(re.findall(r"seeds? [0-9, ]+", text))


# --- §11: a lost config.yaml is compared through the checkpoint's config digest ------------------


def test_a_lost_config_yaml_is_compared_through_the_checkpoint(store):
    run = the_run(store)
    kept = run.config_path.read_text()
    run.config_path.unlink()
    changed = cli("train", "--store", str(store), "experiment=smoke", "algo.learning_rate=0.003")
    assert changed.exit_code == 1, changed.output
    text = flat_text(changed.output)
    assert "skipped" not in changed.output and "ismissing" in text and "--force" in text, changed.output
    assert not run.config_path.exists()
    same = cli("train", "--store", str(store), "experiment=smoke")
    assert same.exit_code == 0 and "skipped" in same.output, same.output
    restored = yaml.safe_load(run.config_path.read_text())  # put back: the checkpoint vouches for it
    original = yaml.safe_load(kept)
    assert {k: v for k, v in restored.items() if k != "store"} == {k: v for k, v in original.items() if k != "store"}
