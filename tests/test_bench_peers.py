"""``bench peers`` (the race) and ``bench env --vs-vmas``: tiny budgets, skipped peers, missing extras."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from capcli.bench import peers
from capcli.cli import app
from capcli.errors import UserError
from capcli.interop import require


def test_missing_extra_is_one_user_error_line():
    with pytest.raises(UserError) as err:
        require("capcli_no_such_module", "torchrl")
    assert str(err.value) == "capcli_no_such_module is not installed: pip install 'capcli[torchrl]'"
    assert "\n" not in str(err.value)


def test_unknown_system_and_bad_budget():
    with pytest.raises(UserError, match="unknown system"):
        peers.race(["capcli-resnet"])
    with pytest.raises(UserError, match="--seconds"):
        peers.race(["capcli-ca_mlp"], seconds=0)
    with pytest.raises(UserError, match="--peer-budget must be >= 0 and --jobs >= 1"):
        peers.race(["capcli-ca_mlp"], jobs=0)


def test_missing_peer_is_skipped_with_the_install_line(monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "benchmarl" else real(name, *a))
    rows = peers.run_peers_bench(json_lines=True, systems=["benchmarl-mappo-mlp"], seconds=1)
    assert rows[0].status == "skipped" and rows[0].reason == "benchmarl is not installed: pip install 'capcli[torchrl]'"
    header, line = (json.loads(x) for x in capsys.readouterr().out.splitlines()[:2])
    assert header["target"] == -150.0 and "best constant action" in header["race"]
    assert line["system"] == "benchmarl-mappo-mlp" and line["status"] == "skipped"


def _row(system, curve, target=-200.0):
    row = peers.PeerRow(system, "ok", target=target)
    row.curve = curve
    row.env_steps, row.train_wall_s = curve[-1][0], curve[-1][1]
    row.env_steps_per_s = row.env_steps / row.train_wall_s
    row.final_return = curve[-1][2]
    for s, w, r in curve:
        if r >= target and not row.reached:
            row.reached, row.steps_to_target, row.wall_to_target_s = True, s, w
    return row


def test_ratios_and_return_at_equal_steps():
    mine = _row("capcli-ca_mlp", [(1000, 0.1, -300.0), (2000, 0.2, -100.0), (3000, 0.3, -90.0)])
    peer = _row("sb3-ppo", [(1500, 3.0, -250.0), (3000, 6.0, -150.0)])
    assert peers.return_at(mine, 1500) == pytest.approx(-200.0)
    assert peers.return_at(mine, 4000) is None
    assert peers.return_at(mine, 500) is None  # before the first evaluation, no start return
    mine.start_return = -400.0
    assert peers.return_at(mine, 500) == pytest.approx(-350.0)
    (r,) = peers.ratios([mine, peer])
    assert r["peer"] == "sb3-ppo" and r["env_steps_per_s"] == pytest.approx(20.0)
    assert r["wall_to_target"] == pytest.approx(30.0) and r["env_steps_to_target"] == pytest.approx(1.5)
    assert r["capcli_return_at_peer_steps"] == pytest.approx(-90.0)
    # at capcli's time (0.2 s) and steps (2000) to the target: the peer had not evaluated yet / was at -217
    assert r["equal_wall_s"] == 0.2 and r["peer_return_at_equal_wall"] is None
    assert r["equal_env_steps"] == 2000 and r["peer_return_at_equal_steps"] == pytest.approx(-250 + 100 / 3, abs=0.1)
    assert peers.return_at(peer, 4.5, by="wall") == pytest.approx(-200.0)
    # a peer that never gets there: the ratio is a lower bound, its budget over capcli's time
    slow = _row("sb3-ppo", [(1500, 3.0, -250.0), (3000, 6.0, -210.0)])
    (r,) = peers.ratios([mine, slow])
    assert r["wall_to_target"] is None and r["wall_to_target_at_least"] == pytest.approx(30.0)


def test_each_peer_gets_its_partners_time_to_the_target_times_the_budget():
    """Real children: capcli reaches a trivial target at its first update, so the peer's budget is 20x that
    time, and both stop at the target; an unreachable target gives the peer its budget x capcli's whole time."""
    pytest.importorskip("stable_baselines3", reason="optional extra: pip install 'capcli[peers]'")
    mine, peer = peers.race(["capcli-ca_mlp", "sb3-ppo"], seconds=30, target=-10_000.0, quick=True, eval_episodes=1)
    assert mine.status == peer.status == "ok", (mine.reason, peer.reason)
    assert mine.reached and mine.evals == 1 and peer.reached and peer.evals == 1
    assert peer.budget_s == pytest.approx(20 * mine.wall_to_target_s, abs=0.1)
    mine, peer = peers.race(["capcli-ca_mlp", "sb3-ppo"], seconds=1.0, target=10_000.0, quick=True, eval_episodes=1,
                            peer_budget=2)
    assert not mine.reached and not peer.reached
    assert peer.budget_s == pytest.approx(2 * mine.train_wall_s, abs=0.1) and peer.train_wall_s >= peer.budget_s
    (r,) = [x for x in peers.ratios([mine, peer]) if x["peer"] == "sb3-ppo"]
    assert r["wall_to_target"] is None and r["wall_to_target_at_least"] is None and not r["capcli_reached"]


def test_bench_peers_json_tiny_budget(capsys):
    """One tiny budget for every system whose extra is installed here; the others say why they are skipped."""
    systems = ["capcli-ca_mlp", "benchmarl-mappo-mlp", "sb3-ppo"]
    rows = peers.run_peers_bench(json_lines=True, systems=systems, seconds=0.2, quick=True, eval_episodes=1,
                                 peer_budget=0)
    out = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    got = [o for o in out if "system" in o]
    assert [o["system"] for o in got] == systems
    assert len(rows) == len(got)
    for o in got:
        if o["status"] == "skipped":
            assert "pip install 'capcli[" in o["reason"]
            continue
        assert o["status"] == "ok", o["reason"]
        assert o["env_steps"] > 0 and o["env_steps_per_s"] > 0 and o["peak_rss_mb"] > 0 and o["evals"] >= 1
        assert o["start_return"] is not None and o["final_return"] is not None
    ok = {o["system"] for o in got if o["status"] == "ok"}
    assert {r["ratio"]["peer"] for r in out if "ratio" in r} == {p for p in ("benchmarl-mappo-mlp", "sb3-ppo")
                                                                  if p in ok and "capcli-ca_mlp" in ok}


def test_capcli_overrides_reach_capcli_and_the_sb3_row_at_capcli_settings(capsys):
    """``capcli bench peers algo.learning_rate=0.001``: capcli's row trains at that rate and says so, and so does
    ``sb3-ppo-tuned`` (capcli's settings, whatever they are); a bad override is one message before any child."""
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("supersuit")
    rows = peers.run_peers_bench(json_lines=True, systems=["capcli-ca_mlp", "sb3-ppo-tuned"], seconds=0.2, quick=True,
                                 eval_episodes=1, peer_budget=0, capcli_overrides=["algo.learning_rate=0.001"])
    assert [r.status for r in rows] == ["ok", "ok"], [r.reason for r in rows]
    assert all("lr 0.001" in r.settings for r in rows), [r.settings for r in rows]
    result = CliRunner().invoke(app, ["bench", "peers", "--systems", "capcli-ca_mlp", "algo.learning_rat=1"])
    assert result.exit_code == 2 and "learning_rat" in result.output and "Traceback" not in result.output


def test_sb3_tuned_is_capcli_default_ppo_settings_in_sb3_terms():
    from capcli.bench.peer_systems import sb3_tuned_settings

    # conf/algo/mappo.yaml: 81 steps, 4 epochs x 4 minibatches, Adam 5e-4, entropy 0.01; 16 copies x 4 robots
    assert sb3_tuned_settings() == dict(n_steps=81, n_epochs=4, learning_rate=5e-4, ent_coef=0.01, gae_lambda=0.95,
                                        gamma=0.99, batch_size=81 * 16 * 4 // 4)
    faster = sb3_tuned_settings(["algo.learning_rate=0.001", "algo.num_minibatches=8"], copies=2)
    assert faster["learning_rate"] == 0.001 and faster["batch_size"] == 81 * 2 * 4 // 8


def test_vs_vmas_tiny(capsys):
    pytest.importorskip("vmas", reason="optional extra: pip install 'capcli[vmas]'")
    from capcli.bench.vmas import run_vmas_bench

    rows = run_vmas_bench(json_lines=True, seconds=0.05, batch_sizes=(1, 4))
    assert [r["env"] for r in rows] == ["hsn", "hmt", "vmas-navigation"] * 2
    ratios = [json.loads(line)["ratio"] for line in capsys.readouterr().out.splitlines() if '"ratio"' in line]
    assert len(ratios) == 4 and all(r["vs_vmas"] > 0 for r in ratios)


def test_vs_vmas_bad_seconds():
    from capcli.bench.vmas import run_vmas_bench

    with pytest.raises(UserError, match="--seconds"):
        run_vmas_bench(json_lines=True, seconds=0)


@pytest.mark.parametrize("module,extra", [("capcli.interop.torchrl", "torchrl"),
                                          ("capcli.interop.pettingzoo", "pettingzoo")])
def test_adapter_without_its_extra_says_what_to_install(monkeypatch, module, extra):
    import importlib
    import sys

    monkeypatch.setitem(sys.modules, extra, None)  # as if the package were not installed
    monkeypatch.delitem(sys.modules, module, raising=False)
    with pytest.raises(UserError) as err:
        importlib.import_module(module)
    assert str(err.value) == f"{extra} is not installed: pip install 'capcli[{extra}]'"
