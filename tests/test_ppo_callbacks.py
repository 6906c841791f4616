"""``ppo.train``'s callbacks on real tiny runs: what they see, the order they are called in, and a stop that
leaves a run a resume finishes exactly as an uninterrupted one; the run's thread count applied by the trainer."""

from __future__ import annotations

import csv
import math

import pytest
import torch

from capcli.orchestration.config import compose
from capcli.ppo import Callback, TrainInfo, TrainResult, train
from capcli.store.runs import RunDir

PER_UPDATE = 8 * 16


def tiny(updates: int = 5, *extra: str):
    return compose(["env=hsn", "arch=ca_mlp", "seed=3", f"algo.total_steps={updates * PER_UPDATE}",
                    "algo.num_envs=8", "algo.num_steps=16", "algo.num_minibatches=2", "algo.update_epochs=1",
                    f"algo.checkpoint_every={2 * PER_UPDATE}", *extra])


class Recorder(Callback):
    """Every call, in order; stops after the update that reaches ``stop_at`` env steps (if given)."""

    def __init__(self, stop_at: int | None = None, stop_in: str = "update") -> None:
        self.calls: list[tuple[str, TrainInfo]] = []
        self.stop_at, self.stop_in = stop_at, stop_in
        self.result: TrainResult | None = None

    def on_train_start(self, info: TrainInfo) -> None:
        self.calls.append(("start", info))

    def on_rollout_end(self, info: TrainInfo) -> bool:
        self.calls.append(("rollout", info))
        # at a rollout the steps do not count it yet: it stops after the update that makes them stop_at
        return not (self.stop_in == "rollout" and self.stop_at is not None
                    and info.steps + PER_UPDATE >= self.stop_at)

    def on_update_end(self, info: TrainInfo) -> bool:
        self.calls.append(("update", info))
        return not (self.stop_in == "update" and self.stop_at is not None and info.steps >= self.stop_at)

    def on_checkpoint(self, info: TrainInfo) -> None:
        self.calls.append(("checkpoint", info))

    def on_train_end(self, info: TrainInfo, result: TrainResult) -> None:
        self.calls.append(("end", info))
        self.result = result


def _steps(run: RunDir) -> list[int]:
    return [int(r["time/total_timesteps"]) for r in csv.DictReader((run.train_dir / "progress.csv").open())]


def _weights(run: RunDir, name: str = "final.pt") -> dict:
    return torch.load(run.checkpoints_dir / name, weights_only=True)


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_callbacks_see_every_rollout_update_and_checkpoint_in_order(tmp_path):
    rec = Recorder()
    result = train(tiny(3), RunDir(tmp_path), callbacks=[rec])
    kinds = [k for k, _ in rec.calls]
    # checkpoint_every = 2 updates: latest.pt at update 2 (before its on_update_end) and at the end (3)
    assert kinds == ["start", "rollout", "update", "rollout", "checkpoint", "update", "rollout", "update",
                     "checkpoint", "end"]
    assert rec.result is result and not result.stopped and result.steps == 3 * PER_UPDATE
    updates = [info for k, info in rec.calls if k == "update"]
    assert [i.steps for i in updates] == [PER_UPDATE * k for k in (1, 2, 3)]
    assert [i.updates for i in updates] == [1, 2, 3] and all(i.total_steps == 3 * PER_UPDATE for i in updates)
    for info in updates:
        assert info.phase == "update" and info.rollout_s > 0 and info.update_s > 0 and info.sps > 0
        assert info.rollout_cpu_s >= 0 and info.update_cpu_s >= 0 and info.elapsed_s > 0
        assert {"policy_loss", "value_loss", "entropy", "approx_kl", "learning_rate"} <= set(info.metrics)
        assert {"return", "length", "overlap", "episodes"} <= set(info.episodes)
        assert info.parts is not None and info.rollout is not None
    rollouts = [info for k, info in rec.calls if k == "rollout"]
    assert [i.steps for i in rollouts] == [0, PER_UPDATE, 2 * PER_UPDATE]  # the rollout counts once updated on
    assert all(math.isnan(i.update_s) and not i.metrics or i.steps > 0 for i in rollouts)
    assert [i.steps for k, i in rec.calls if k == "checkpoint"] == [2 * PER_UPDATE, 3 * PER_UPDATE]
    assert all(i.checkpoint == RunDir(tmp_path).latest_checkpoint for k, i in rec.calls if k == "checkpoint")
    # the log's timings are the ones the callbacks saw
    rows = list(csv.DictReader((tmp_path / "train" / "progress.csv").open()))
    assert [float(r["time/rollout_s"]) for r in rows] == pytest.approx([i.rollout_s for i in updates])
    assert [float(r["time/update_s"]) for r in rows] == pytest.approx([i.update_s for i in updates])


@pytest.mark.parametrize("stop_in", ["update", "rollout"])
def test_a_callback_stops_at_a_given_step_and_the_resume_finishes_as_if_never_stopped(tmp_path, stop_in):
    cfg = tiny(5)
    straight = RunDir(tmp_path / "straight")
    train(cfg, straight)
    run = RunDir(tmp_path / "stopped")
    rec = Recorder(stop_at=3 * PER_UPDATE, stop_in=stop_in)
    result = train(cfg, run, callbacks=[rec])
    assert result.stopped and (result.steps, result.updates) == (3 * PER_UPDATE, 3)
    assert rec.result is result and [k for k, _ in rec.calls][-3:] == ["update", "checkpoint", "end"]
    assert not run.final_checkpoint.exists()  # stopped, not finished
    latest = _weights(run, "latest.pt")
    assert latest["counters"]["steps"] == 3 * PER_UPDATE and latest["counters"]["updates"] == 3
    assert _steps(run) == [PER_UPDATE * k for k in (1, 2, 3)]
    resumed = train(cfg, run)
    assert resumed.resumed and not resumed.stopped and resumed.steps == 5 * PER_UPDATE
    want, got = _weights(straight), _weights(run)
    for key in ("actor", "critic", "target_critic", "env", "resampler", "obs"):
        a, b = want[key], got[key]
        assert _same(a, b) if isinstance(a, dict) else torch.equal(a, b), key
    assert _steps(run) == _steps(straight)


def test_a_stop_at_the_budget_finishes_the_run(tmp_path):
    run = RunDir(tmp_path)
    result = train(tiny(2), run, callbacks=[Recorder(stop_at=2 * PER_UPDATE)])
    assert not result.stopped and run.final_checkpoint.exists()


def test_the_trainer_applies_the_runs_thread_count_and_restores_the_callers(tmp_path):
    class Threads(Callback):
        seen: list[int] = []

        def on_update_end(self, info: TrainInfo) -> bool:
            self.seen.append(torch.get_num_threads())
            return True

    before = torch.get_num_threads()
    want = 2 if before != 2 else 3
    cb = Threads()
    train(tiny(1, f"torch_threads={want}"), RunDir(tmp_path), callbacks=[cb])
    assert cb.seen == [want] and torch.get_num_threads() == before


def test_tensorboard_holds_the_runs_config_in_the_hparams_tab_after_a_stop_and_resume(tmp_path):
    """The run's config.yaml, as orchestration writes it, read back from the event files by TensorBoard's own
    reader: the HParams plugin's experiment and session summaries beside the training scalars."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import metadata, plugin_data_pb2

    from capcli.store.runs import write_config

    run = RunDir(tmp_path)
    cfg = tiny(3, "algo.ent_coef=0.03", "env.comm_radius=0.8")
    write_config(run.path, cfg)
    assert train(cfg, run, callbacks=[Recorder(stop_at=2 * PER_UPDATE)]).stopped
    assert not train(cfg, run).stopped  # a resume opens a second event file: each must say the same
    files = sorted(run.train_dir.glob("events.out.tfevents*"))
    assert len(files) == 2
    for path in files:
        events = EventAccumulator(str(path))
        events.Reload()
        content = events.PluginTagToContent(metadata.PLUGIN_NAME)
        start = plugin_data_pb2.HParamsPluginData.FromString(content[metadata.SESSION_START_INFO_TAG])
        hparams = start.session_start_info.hparams
        assert hparams["algo.ent_coef"].number_value == pytest.approx(0.03)
        assert hparams["env.comm_radius"].number_value == pytest.approx(0.8)
        assert hparams["env.name"].string_value == "hsn" and hparams["arch.name"].string_value == "ca_mlp"
        assert hparams["algo.total_steps"].number_value == 3 * PER_UPDATE and hparams["seed"].number_value == 3
        assert hparams["algo.anneal_lr"].bool_value is False
        experiment = plugin_data_pb2.HParamsPluginData.FromString(content[metadata.EXPERIMENT_TAG]).experiment
        assert {m.name.tag for m in experiment.metric_infos} == {"rollout/ep_return_mean", "rollout/ep_len_mean"}
        assert {h.name for h in experiment.hparam_infos} >= {"algo.ent_coef", "algo.learning_rate", "env.variant"}
    steps = [s.step for path in files for s in _scalars(path, "rollout/ep_return_mean")]
    assert sorted(steps) == [PER_UPDATE * k for k in (1, 2, 3)]  # the scalars the tab's metric column reads


def test_a_bare_run_folder_trains_without_hparams(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = RunDir(tmp_path)
    train(tiny(1), run)  # ppo.train on a folder without config.yaml (bench, a test): no HParams, no failure
    (path,) = run.train_dir.glob("events.out.tfevents*")
    events = EventAccumulator(str(path))
    events.Reload()
    with pytest.raises(KeyError):
        events.PluginTagToContent("hparams")
    assert "rollout/ep_return_mean" in events.Tags()["scalars"]


def _scalars(path, tag: str) -> list:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(path))
    events.Reload()
    return events.Scalars(tag) if tag in events.Tags()["scalars"] else []
