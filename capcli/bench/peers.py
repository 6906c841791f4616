"""``capcli bench peers``: capcli's PPO against BenchMARL MAPPO and SB3 PPO on capcli's own HSN.

Every system trains on the same env (HSN, 4 robots, the 5 training teams redrawn every 10
episodes per env, as capcli trains), on the same machine, in one command: each system in a
fresh child interpreter of its own (one after another, one torch thread each), so peak memory is
its own and no system warms the caches of the next. Peers reach the env through the adapters
(``capcli.interop.torchrl`` for BenchMARL, ``capcli.interop.pettingzoo`` + SuperSuit for SB3).

Each system trains for ``seconds`` of training wall time (or ``max_steps`` env steps, whichever
comes first). After each of its own updates, the clock stops and the greedy policy plays the
same evaluation episodes (every training team, ``eval_episodes`` each, fixed seed) in
``capcli.envs``; the mean team return is the curve. Reported per system: env steps/s end to end
(training wall time, evaluation excluded), wall time and env steps to the first evaluation at
or above ``target``, best and final return, and the child's peak RSS. An env step is one joint
action of one team (SB3 counts one per robot: its count is divided by the team size).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import resource
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import torch

from capcli.errors import UserError

ENV = "hsn"
TEAM_SIZE = 4
DEFAULT_TARGET = -200.0
"""Greedy training-teams return (HSN ``paper`` reward summed over the 81 steps, mean over the 5
teams x 4 episodes) that the race times. On these episodes uniform random actions score -338,
all-stop -348 and the best constant action (-x) -211, so -200 needs a policy that reacts to its
observation. For scale: capcli's stochastic training-rollout return is -117 (CA(MLP)) / -139
(CA+CC(GNN)) after 337k env steps and -98 / -66 after 2M."""

SYSTEMS = ("capcli-ca_cc_gnn", "capcli-ca_mlp", "benchmarl-mappo-mlp", "benchmarl-mappo-gnn", "sb3-ppo")
PEER_OF = {"benchmarl-mappo-mlp": "capcli-ca_mlp", "benchmarl-mappo-gnn": "capcli-ca_cc_gnn",
           "sb3-ppo": "capcli-ca_mlp"}
"""Which capcli system each peer is compared with (same observation, MLP with MLP, GNN with GNN)."""

_NEEDS = {
    "benchmarl-mappo-mlp": (("benchmarl", "torchrl"), ("torchrl", "torchrl"), ("tensordict", "torchrl")),
    "benchmarl-mappo-gnn": (("benchmarl", "torchrl"), ("torchrl", "torchrl"), ("torch_geometric", "torchrl")),
    "sb3-ppo": (("stable_baselines3", "peers"), ("supersuit", "pettingzoo"), ("pettingzoo", "pettingzoo")),
}


@dataclass
class PeerRow:
    system: str
    status: str
    """'ok', 'skipped' (an extra is missing: see ``reason``) or 'failed'."""
    reason: str = ""
    env_steps: int = 0
    train_wall_s: float = 0.0
    env_steps_per_s: float = 0.0
    target: float = DEFAULT_TARGET
    reached: bool = False
    steps_to_target: int | None = None
    wall_to_target_s: float | None = None
    best_return: float = -math.inf
    final_return: float = -math.inf
    peak_rss_mb: float = 0.0
    evals: int = 0
    curve: list[tuple[int, float, float]] = field(default_factory=list)
    """(env steps, training wall s, greedy return) after each update."""
    start_return: float | None = None
    """Greedy return of the untrained policy (evaluated before the first step)."""
    setup_s: float = 0.0
    """Building the system (config, env, networks) before its first step; not in train_wall_s."""
    settings: str = ""


# --- the one place that reaches into capcli's trainer (it may move) -------------------------------


def _capcli_trainer():
    """capcli's PPO pieces (the ones ``capcli bench train`` uses): compose, parts, rollout, update."""
    from capcli.orchestration.config import compose
    from capcli.ppo import build_parts, update
    from capcli.ppo.rollout import EpisodeStats, Rollout, collect

    return compose, build_parts, update, EpisodeStats, Rollout, collect


# --- the shared greedy evaluation --------------------------------------------------------------


class GreedyEval:
    """Greedy play of every training team, ``episodes`` episodes each, on ``capcli.envs`` (fixed seed).

    ``act(obs (B, N, obs_dim), team, adjacency (B, N, N)) -> actions (B, N) long``.
    """

    def __init__(self, env_name: str = ENV, episodes: int = 4, seed: int = 2023) -> None:
        from capcli.envs import make_env, training_teams

        teams = training_teams(env_name)
        self.team = teams.repeat_interleave(episodes)
        self.env = make_env(env_name, self.team.num_envs, teams.size, seed=seed)
        self.seed = seed
        self._make = (env_name, self.team.num_envs, teams.size)

    @torch.inference_mode()
    def __call__(self, act: Callable) -> float:
        from capcli.envs import make_env

        env = make_env(*self._make, seed=self.seed)  # the same starts every time
        obs = env.reset(self.team)
        total = torch.zeros(env.num_envs)
        alive = torch.ones(env.num_envs, dtype=torch.bool)
        for _ in range(env.max_steps):
            actions = act(obs, self.team, env.adjacency).to(torch.long).reshape(env.num_envs, env.team_size)
            result = env.step(actions)
            total += torch.where(alive, result.reward, 0.0)
            alive &= ~result.done
            obs = result.obs
            if not bool(alive.any()):
                break
        return float(total.mean())


class Budget:
    """Training wall clock (paused during evaluation), the budget, and the curve."""

    def __init__(self, row: PeerRow, seconds: float, max_steps: int, evaluate: GreedyEval) -> None:
        self.row, self.seconds, self.max_steps, self.evaluate = row, seconds, max_steps, evaluate
        self.train_s = 0.0
        self._created = self._since = time.perf_counter()

    def start(self, act: Callable) -> None:
        """Training begins: what came before (imports, config, building) is the setup time; the
        untrained greedy policy's return is recorded (untimed) as ``start_return``."""
        self.row.setup_s = round(time.perf_counter() - self._created, 3)
        self.row.start_return = round(self.evaluate(act), 2)
        self._since = time.perf_counter()

    def checkpoint(self, env_steps: int, act: Callable) -> bool:
        """Record an update; True while the budget lasts."""
        now = time.perf_counter()
        self.train_s += now - self._since
        ret = self.evaluate(act)
        row = self.row
        row.curve.append((int(env_steps), round(self.train_s, 3), round(ret, 2)))
        row.evals += 1
        row.env_steps, row.train_wall_s = int(env_steps), round(self.train_s, 3)
        row.best_return, row.final_return = max(row.best_return, ret), ret
        if not row.reached and ret >= row.target:
            row.reached, row.steps_to_target, row.wall_to_target_s = True, int(env_steps), round(self.train_s, 3)
        self._since = time.perf_counter()
        return self.train_s < self.seconds and env_steps < self.max_steps


# --- the systems -------------------------------------------------------------------------------


def _train_capcli(arch: str, budget: Budget, seed: int) -> str:
    compose, build_parts, update, EpisodeStats, Rollout, collect = _capcli_trainer()
    cfg = compose([f"env={ENV}", f"arch={arch}", f"seed={seed}"])
    algo = cfg.algo
    parts = build_parts(cfg, torch.device("cpu"))
    env = parts.env
    buf = Rollout.allocate(algo.num_steps, algo.num_envs, cfg.env.team_size, env.obs_dim, env.cap_dim, parts.device)
    stats = EpisodeStats(algo.num_envs, env.metric_names, parts.device)
    obs = env.reset(parts.resampler.team)

    def act(o, team, adjacency):
        return parts.actor(o, team, adjacency).argmax(-1)

    steps = 0
    budget.start(act)
    while True:
        obs = collect(parts, buf, obs, stats)
        update(parts, buf, algo)
        steps += algo.num_envs * algo.num_steps
        if not budget.checkpoint(steps, act):
            break
    return (f"capcli PPO, {arch}, {algo.num_envs} envs x {algo.num_steps} steps per update, {algo.update_epochs} "
            f"epochs x {algo.num_minibatches} minibatches, lr {algo.learning_rate}, GAE {algo.gae_lambda}")


class _Stop(Exception):
    pass


def _train_benchmarl(gnn: bool, budget: Budget, seed: int, tmp: str, quick: bool = False) -> str:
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


def _train_sb3(budget: Budget, seed: int, copies: int = 16) -> str:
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
    n_steps = 81
    model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=n_steps * copies * TEAM_SIZE // 4, n_epochs=4,
                learning_rate=5e-4, ent_coef=0.01, gae_lambda=0.95, gamma=0.99, verbose=0,
                device="cpu")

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
    return (f"SB3 {_version('stable_baselines3')} PPO MlpPolicy, parameter sharing via SuperSuit "
            f"{_version('supersuit')} agents-as-envs ({copies} envs x {TEAM_SIZE} robots), n_steps {n_steps}, "
            f"4 epochs x 4 minibatches, lr 5e-4; decentralised critic (own observation)")


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


def missing_extra(system: str) -> str:
    """'' if the system's packages import, else the install line."""
    import importlib.util

    for module, extra in _NEEDS.get(system, ()):
        if importlib.util.find_spec(module) is None:
            return f"{module} is not installed: pip install 'capcli[{extra}]'"
    return ""


def run_system(system: str, seconds: float, max_steps: int, target: float, seed: int = 0,
               eval_episodes: int = 4, quick: bool = False) -> PeerRow:
    """Train one system in this process (one torch thread) and return its row."""
    import tempfile

    torch.set_num_threads(1)
    os.environ.setdefault("TQDM_DISABLE", "1")  # BenchMARL's progress bar
    row = PeerRow(system, "ok", target=target)
    budget = Budget(row, seconds, max_steps, GreedyEval(ENV, eval_episodes))
    try:
        if system.startswith("capcli-"):
            row.settings = _train_capcli(system.removeprefix("capcli-"), budget, seed)
        elif system.startswith("benchmarl-"):
            with tempfile.TemporaryDirectory() as tmp:
                row.settings = _train_benchmarl(system.endswith("gnn"), budget, seed, tmp, quick)
        elif system == "sb3-ppo":
            row.settings = _train_sb3(budget, seed, copies=2 if quick else 16)
        else:
            raise ValueError(f"unknown system {system!r}; expected one of {list(SYSTEMS)}")
    except ValueError:
        raise
    except Exception as err:  # a peer that breaks must not take the race down
        row.status, row.reason = "failed", f"{type(err).__name__}: {err}"
        traceback.print_exc()
    row.env_steps_per_s = round(row.env_steps / row.train_wall_s, 1) if row.train_wall_s > 0 else 0.0
    row.peak_rss_mb = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return row


_ROW_MARK = "CAPCLI_PEER_ROW "


def _child_main() -> None:
    """Entry of a race child: arguments as JSON on stdin, the row as one marked JSON line on stdout."""
    os.environ["TQDM_DISABLE"] = "1"  # before anything imports tqdm (BenchMARL's progress bar)
    args = json.loads(sys.stdin.read())
    try:
        row = asdict(run_system(**args))
    except BaseException as err:
        row = {"system": args["system"], "status": "failed", "reason": f"{type(err).__name__}: {err}"}
    print(_ROW_MARK + json.dumps(row, default=float), flush=True)


def _run_child(args: dict, timeout: float) -> dict:
    """One system in a fresh interpreter (``python -c``: nothing of the caller's ``__main__`` is re-run)."""
    code = "from capcli.bench.peers import _child_main; _child_main()"
    try:
        done = subprocess.run([sys.executable, "-c", code], input=json.dumps(args), stdout=subprocess.PIPE,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"system": args["system"], "status": "failed", "reason": f"timed out after {timeout:.0f} s"}
    for line in reversed(done.stdout.splitlines()):
        if line.startswith(_ROW_MARK):
            return json.loads(line[len(_ROW_MARK):])
    return {"system": args["system"], "status": "failed",
            "reason": f"no result from the child process (exit code {done.returncode})"}


def race(systems: Sequence[str] = SYSTEMS, seconds: float = 60.0, max_steps: int = 10**9,
         target: float = DEFAULT_TARGET, seed: int = 0, eval_episodes: int = 4, quick: bool = False,
         on_row: Callable[[PeerRow], None] | None = None) -> list[PeerRow]:
    """Each system in a fresh child interpreter, one after another; skipped systems say why."""
    unknown = [s for s in systems if s not in SYSTEMS]
    if unknown:
        raise UserError(f"unknown system(s) {unknown}; expected some of {list(SYSTEMS)}")
    if seconds <= 0 or max_steps < 1:
        raise UserError(f"--seconds must be > 0 and --max-steps >= 1, got {seconds} and {max_steps}")
    rows = []
    for system in systems:
        reason = missing_extra(system)
        if reason:
            row = PeerRow(system, "skipped", reason=reason, target=target)
        else:
            args = dict(system=system, seconds=seconds, max_steps=max_steps, target=target, seed=seed,
                        eval_episodes=eval_episodes, quick=quick)
            got = _run_child(args, timeout=seconds * 20 + 600)
            got["curve"] = [tuple(c) for c in got.get("curve", [])]
            for k in ("best_return", "final_return"):
                if got.get(k) is None:
                    got.pop(k, None)
            row = PeerRow(**{k: v for k, v in got.items() if k in PeerRow.__dataclass_fields__})
        rows.append(row)
        if on_row is not None:
            on_row(row)
    return rows


def return_at(row: PeerRow, steps: int) -> float | None:
    """The row's greedy return at ``steps`` env steps: linear between evaluations, from the untrained
    policy's return at 0 steps; None past its last evaluation (or before its first, with no start)."""
    curve = [(s, r) for s, _, r in row.curve]
    if not curve or steps > curve[-1][0]:
        return None
    if row.start_return is None:
        if steps < curve[0][0]:
            return None
        prev = curve[0]
    else:
        prev = (0, row.start_return)
    for s, r in curve:
        if s >= steps:
            if s == prev[0]:
                return r
            return prev[1] + (r - prev[1]) * (steps - prev[0]) / (s - prev[0])
        prev = (s, r)
    return None


def ratios(rows: Sequence[PeerRow]) -> list[dict]:
    """capcli against each peer: speed, time to target, return at the peer's env steps."""
    by = {r.system: r for r in rows}
    out = []
    for peer, mine in PEER_OF.items():
        p, c = by.get(peer), by.get(mine)
        if p is None or c is None or p.status != "ok" or c.status != "ok":
            continue
        at = return_at(c, p.env_steps)
        out.append({
            "capcli": mine, "peer": peer,
            "env_steps_per_s": round(c.env_steps_per_s / p.env_steps_per_s, 1) if p.env_steps_per_s else None,
            "wall_to_target": (round(p.wall_to_target_s / c.wall_to_target_s, 1)
                               if p.reached and c.reached and c.wall_to_target_s else None),
            "env_steps_to_target": (round(p.steps_to_target / c.steps_to_target, 2)
                                    if p.reached and c.reached and c.steps_to_target else None),
            "peer_env_steps": p.env_steps, "peer_final_return": p.final_return,
            "capcli_return_at_peer_steps": None if at is None else round(at, 1),
        })
    return out


def _fmt(x, spec: str, none: str = "-") -> str:
    return none if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def run_peers_bench(json_lines: bool = False, seconds: float = 60.0, max_steps: int = 10**9,
                    target: float = DEFAULT_TARGET, systems: Sequence[str] | None = None, seed: int = 0,
                    eval_episodes: int = 4, quick: bool = False) -> list[PeerRow]:
    """The race, printed as a table (or one JSON object per system with ``--json``), then the ratios."""
    systems = tuple(systems) if systems else SYSTEMS

    def show(row: PeerRow) -> None:
        if json_lines:
            d = asdict(row)
            d["best_return"] = None if not math.isfinite(row.best_return) else row.best_return
            d["final_return"] = None if not math.isfinite(row.final_return) else row.final_return
            print(json.dumps(d), flush=True)
        elif row.status != "ok":
            print(f"{row.system:<22} {row.status}: {row.reason}", flush=True)
        else:
            reach = (f"{_fmt(row.wall_to_target_s, '.1f')} s / {row.steps_to_target:,}" if row.reached
                     else "not reached")
            print(f"{row.system:<22} {row.env_steps_per_s:>9,.0f} {row.env_steps:>9,} {row.train_wall_s:>7.1f} "
                  f"{reach:>22} {row.best_return:>8.0f} {row.final_return:>8.0f} {row.peak_rss_mb:>7.0f}", flush=True)

    if not json_lines:
        print(f"HSN, {TEAM_SIZE} robots, training teams; {seconds:g} s of training per system (evaluation "
              f"excluded), 1 torch thread each; target greedy return {target:g}")
        print(f"{'system':<22} {'steps/s':>9} {'steps':>9} {'wall s':>7} {'to target (s / steps)':>22} "
              f"{'best':>8} {'final':>8} {'RSS MB':>7}")
    rows = race(systems, seconds, max_steps, target, seed, eval_episodes, quick, on_row=show)
    rs = ratios(rows)
    if json_lines:
        for r in rs:
            print(json.dumps({"ratio": r}), flush=True)
        return rows
    for r in rs:
        print(f"{r['capcli']} vs {r['peer']}: {_fmt(r['env_steps_per_s'], '.1f')}x env steps/s, "
              f"{_fmt(r['wall_to_target'], '.1f')}x faster to target, {_fmt(r['env_steps_to_target'], '.2f')}x "
              f"env steps to target (peer/capcli); at the peer's {r['peer_env_steps']:,} steps: capcli "
              f"{_fmt(r['capcli_return_at_peer_steps'], '.0f')} vs peer {_fmt(r['peer_final_return'], '.0f')}")
    return rows
