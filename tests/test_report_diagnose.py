"""The report names HMT runs that never deliver a material (a known local optimum), and only those."""

from __future__ import annotations

import pandas as pd

from capcli.report.diagnose import one_material_runs
from capcli.report.document import render_report
from capcli.report.load import StoreData


def _episodes(arch: str, seed: int, lumber_end: list[float], concrete_end: list[float], env: str = "hmt") -> list:
    return [dict(env=env, split="new-teams", team_size=4, arch=arch, seed=seed,
                 lumber_remaining_by_step=[1.0, 0.5, lum], concrete_remaining_by_step=[1.0, 1.0, con])
            for lum, con in zip(lumber_end, concrete_end)]


def test_lumber_only_run_and_idle_run_are_named_and_working_runs_are_not():
    rows = (_episodes("ca_mlp", 0, [-0.1] * 20, [0.0] * 20)           # both delivered
            + _episodes("ca_mlp", 2, [0.0] * 20, [1.0] * 20)          # never any concrete
            + _episodes("id_mlp", 1, [1.0] * 20, [1.0] * 20)          # nothing at all
            + _episodes("ca_gnn", 0, [0.0] * 20, [1.0] * 18 + [0.2, 0.3])  # concrete in 2 of 20: 90% < 95%
            + _episodes("ca_cc_gnn", 0, [0.0] * 20, [0.995] * 20))    # 0.5% of the quota: still untouched
    lines = one_material_runs(pd.DataFrame(rows))
    assert lines == [
        "HMT ID(MLP) seed 1 delivered neither material in 100% of its 20 evaluation episodes: it meets no quota, "
        "and it pulls ID(MLP)'s mean down with it",
        "HMT CA(MLP) seed 2 delivered no concrete in 100% of its 20 evaluation episodes: it meets no quota, "
        "and it pulls CA(MLP)'s mean down with it",
        "HMT CA+CC(GNN) seed 0 delivered no concrete in 100% of its 20 evaluation episodes: it meets no quota, "
        "and it pulls CA+CC(GNN)'s mean down with it",
    ]


def test_hsn_and_empty_frames_name_nothing():
    assert one_material_runs(pd.DataFrame()) == []
    hsn = pd.DataFrame([dict(env="hsn", arch="ca_mlp", seed=0, overlap=0.1)])
    assert one_material_runs(hsn) == []


def test_report_has_the_section_only_when_a_run_is_named(tmp_path):
    def report(rows: list) -> str:
        data = StoreData(tmp_path, "x", [], pd.DataFrame(rows), pd.DataFrame())
        return render_report(data, pd.DataFrame(), [], [], "# Claims\n", tmp_path, 0.0)

    assert "### Runs that never deliver a material" not in report(_episodes("ca_mlp", 0, [0.0], [0.0]))
    text = report(_episodes("ca_mlp", 2, [0.0], [1.0]))
    assert "### Runs that never deliver a material" in text
    assert "- HMT CA(MLP) seed 2 delivered no concrete in 100% of its 1 evaluation episodes" in text
