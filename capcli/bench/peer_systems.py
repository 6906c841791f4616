"""The systems of ``capcli bench peers``, each trained in the race's child process against a ``Budget``:
capcli's own PPO (the real ``ppo.train``, driven through its callbacks), BenchMARL MAPPO (through
``capcli.interop.torchrl``) and SB3 PPO (through ``capcli.interop.pettingzoo`` + SuperSuit). Each returns a
line that says how it was set up."""

from __future__ import annotations

import contextlib
import io
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from capcli.bench.budget import ENV, TEAM_SIZE, Budget


def train_capcli(arch: str, budget: Budget, seed: int, overrides: Sequence[str] = ()) -> str:
    """capcli's PPO as ``capcli train`` runs it: ``ppo.train`` on the composed config (its log and checkpoints
    in a temporary run folder, their cost in the training wall time), the budget asked after every update."""
    from capcli.orchestration.config import compose
    from capcli.ppo import Callback, Parts, TrainInfo, train
    from capcli.store.runs import RunDir

    # total_steps: the budget's steps (the race stops on the budget; annealing, when on, spans the budget)
    cfg = compose([f"env={ENV}", *overrides, f"arch={arch}", f"seed={seed}", f"algo.total_steps={budget.max_steps}",
                   "device=cpu", "torch_threads=1"])
    algo = cfg.algo
    live: list[Parts] = []

    def act(o: torch.Tensor, team: Any, adjacency: torch.Tensor) -> torch.Tensor:
        return live[0].actor(o, team, adjacency).argmax(-1)

    class Race(Callback):
        def on_train_start(self, info: TrainInfo) -> None:
            assert info.parts is not None  # always set by the trainer
            live.append(info.parts)
            budget.start(act)

        def on_update_end(self, info: TrainInfo) -> bool:
            return budget.checkpoint(info.steps, act)

    with tempfile.TemporaryDirectory(prefix="capcli-race-") as tmp:
        train(cfg, RunDir(Path(tmp)), callbacks=[Race()])
    return (f"capcli PPO, {arch}, {algo.num_envs} envs x {algo.num_steps} steps per update, {algo.update_epochs} "
            f"epochs x {algo.num_minibatches} minibatches, lr {algo.learning_rate}, GAE {algo.gae_lambda}")


class _Stop(Exception):
    pass


def train_benchmarl(gnn: bool, budget: Budget, seed: int, tmp: str, quick: bool = False) -> str:
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.experiment.callback import Callback
    from benchmarl.models import MlpConfig
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from capcli.interop.torchrl import capcli_task

    config = ExperimentConfig.get_from_yaml()
    config.max_n_iters, config.max_n_frames = 10**6, None
    config.on_policy_n_envs_per_worker = 60  # BenchMARL's VMAS setting
    if quick:  # tests: tiny iterations
        config.on_policy_n_envs_per_worker, config.on_policy_collected_frames_per_batch = 4, 324
        config.on_policy_n_minibatch_iters, config.on_policy_minibatch_size = 1, 162
    config.loggers, config.create_json, config.evaluation, config.render = [], False, False, False
    config.checkpoint_interval, config.checkpoint_at_end = 0, False
    config.save_folder = tmp
    mlp = MlpConfig.get_from_yaml()
    if gnn:
        import torch_geometric
        from benchmarl.models import GnnConfig, SequenceModelConfig

        model = SequenceModelConfig(
            model_configs=[
                GnnConfig(topology="full", self_loops=False, gnn_class=torch_geometric.nn.conv.GraphConv,
                          gnn_kwargs={"aggr": "add"}),
                MlpConfig(num_cells=[256, 256], activation_class=torch.nn.Tanh, layer_class=torch.nn.Linear),
            ],
            intermediate_sizes=[64],
        )
    else:
        model = mlp
    task = capcli_task(ENV, team_size=TEAM_SIZE)
    holder: dict = {}

    def act(o, team, adjacency):
        from capcli.policies.features import Extra, actor_inputs

        x = actor_inputs(Extra.CAPABILITY, o, team, team.capabilities.shape[-1])
        td = TensorDict({"agents": TensorDict({"observation": x}, batch_size=x.shape[:2]),
                         "state": x.reshape(x.shape[0], -1)}, batch_size=x.shape[:1])
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            return holder["exp"].policy(td).get(("agents", "action"))

    class Race(Callback):
        def on_train_end(self, training_td, group):
            if not budget.checkpoint(self.experiment.total_frames, act):
                raise _Stop

    exp = Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(), model_config=model,
                     critic_model_config=mlp, seed=seed, config=config)
    holder["exp"] = exp
    race_cb = Race()  # added after construction: BenchMARL pickles the callbacks it is given
    race_cb.experiment = exp
    exp.callbacks.append(race_cb)
    budget.start(act)
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # its "Experiment failed" line on our stop
            exp.run()
    except _Stop:
        pass
    return (f"BenchMARL {_version('benchmarl')} MAPPO defaults ({'GNN(GraphConv, full)+MLP' if gnn else 'MLP'} "
            f"actor, MLP critic on state), {config.on_policy_n_envs_per_worker} envs, "
            f"{config.on_policy_collected_frames_per_batch} frames per iteration")


def sb3_tuned_settings(capcli_overrides: Sequence[str] = (), copies: int = 16) -> dict[str, Any]:
    """``sb3-ppo-tuned``: SB3's PPO at the settings capcli's systems race with (at capcli's defaults 81-step
    rollouts, 4 epochs x 4 minibatches, lr 5e-4, entropy 0.01; ``capcli_overrides`` apply to both), so the race
    then differs in the implementation alone. ``sb3-ppo`` is SB3's published defaults (2048-step rollouts,
    10 epochs of minibatches of 64, lr 3e-4, no entropy bonus)."""
    from capcli.orchestration.config import compose

    algo = compose([f"env={ENV}", *capcli_overrides]).algo
    return dict(n_steps=algo.num_steps, n_epochs=algo.update_epochs, learning_rate=algo.learning_rate,
                ent_coef=algo.ent_coef, gae_lambda=algo.gae_lambda, gamma=algo.gamma,
                batch_size=algo.num_steps * copies * TEAM_SIZE // algo.num_minibatches)


def train_sb3(budget: Budget, seed: int, copies: int = 16, tuned: dict[str, Any] | None = None) -> str:
    """SB3 PPO at its defaults, or at ``tuned`` (``sb3_tuned_settings``)."""
    import supersuit as ss
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecMonitor

    from capcli.interop.pettingzoo import parallel_env
    from capcli.policies.features import Extra, actor_inputs

    env = parallel_env(ENV, team_size=TEAM_SIZE, seed=seed, flatten=True, arch="ca_mlp")
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    venv = ss.concat_vec_envs_v1(venv, copies, num_cpus=0, base_class="stable_baselines3")
    # SuperSuit 3.11's ConcatVecEnv has no seed() for SB3 to call: seed copy i with seed + i here
    # (each copy then continues its own episode stream), and SB3's own RNGs below.
    venv.venv.reset(seed=seed)
    set_random_seed(seed)
    venv = VecMonitor(venv)
    settings: dict[str, Any]
    if tuned is not None:
        settings = dict(tuned)
    else:
        settings = {"n_steps": 64} if copies < 16 else {}  # the tests' tiny budget: a first update in seconds
    model = PPO("MlpPolicy", venv, verbose=0, device="cpu", **settings)

    def act(o, team, adjacency):
        x = actor_inputs(Extra.CAPABILITY, o, team, team.capabilities.shape[-1])
        actions, _ = model.predict(x.reshape(-1, x.shape[-1]).numpy(), deterministic=True)
        return torch.as_tensor(actions)

    class Checkpoint(BaseCallback):
        """Evaluate after each update (SB3 has no after-train hook: at the start of the next rollout)."""

        def __init__(self):
            super().__init__()
            self.updates = 0
            self.go = True

        def _on_rollout_start(self) -> None:
            if self.num_timesteps > 0:
                self.go = budget.checkpoint(self.num_timesteps // TEAM_SIZE, act)

        def _on_step(self) -> bool:
            return self.go

    cb = Checkpoint()
    budget.start(act)
    model.learn(total_timesteps=10**12, callback=cb)
    if cb.go:  # stopped by SB3 itself, not by the budget: record the last update
        budget.checkpoint(model.num_timesteps // TEAM_SIZE, act)
    venv.close()
    rollout = model.n_steps * copies * TEAM_SIZE
    kind = "tuned (capcli-s settings)" if tuned is not None else "defaults"
    return (f"SB3 {_version('stable_baselines3')} PPO MlpPolicy, {kind}"
            f", parameter sharing via SuperSuit {_version('supersuit')} agents-as-envs ({copies} envs x {TEAM_SIZE} "
            f"robots), n_steps {model.n_steps}, {model.n_epochs} epochs x {rollout // model.batch_size} minibatches "
            f"of {model.batch_size}, lr {model.learning_rate}, entropy {model.ent_coef}; decentralised critic "
            "(own observation)")


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"
