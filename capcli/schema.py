"""Typed configuration: one dataclass per Hydra config group, mirroring ``conf/<group>/*.yaml``.

Hydra validates every composed config against these (structured configs), so a typo or a wrong
type fails at composition and names the key. ``TrainConfig`` is what ``ppo.train`` receives.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional


@dataclass
class EnvConfig:
    """Which world, and how it is set up."""

    name: str = "hsn"
    """Environment: 'hsn' (sensor network) or 'hmt' (material transport)."""
    variant: str = "paper"
    """Reward rules: 'paper' (the paper's text) or 'reference' (the authors' code)."""
    team_size: int = 4
    """Robots per team during training."""
    comm_radius: Optional[float] = None
    """Communication radius for the GNN graph; None = fully connected."""
    safety: bool = True
    """HSN only: barrier-certificate collision filter (ignored by HMT)."""
    paper_total_steps: int = 20_000_000
    """The paper's training budget for this env (used by experiment=paper)."""


@dataclass
class ArchConfig:
    """Which actor architecture (see ``capcli.policies.ARCHS``)."""

    name: str = "ca_cc_gnn"
    """One of id_mlp, id_gnn, ca_mlp, ca_gnn, ca_cc_gnn."""
    hidden: int = 64
    """Width of every hidden layer."""
    aggregation: str = "paper"
    """GNN message aggregation: 'paper' (phi per node, self term, outer ReLU) or 'reference' (the authors' code)."""


@dataclass
class AlgoConfig:
    """Shared-parameter PPO with a centralised critic (``capcli.ppo``)."""

    name: str = "mappo"
    """Preset name, for the record."""
    total_steps: int = 2_000_000
    """Training budget in env steps (one joint action of one team); whole updates, so it may overshoot."""
    num_envs: int = 64
    """Parallel envs per rollout (64 learned most per env step of 64/128/256 on HSN; 256 is ~1.3x faster)."""
    num_steps: int = 81
    """Rollout length T per env before each update (81 = one HSN episode)."""
    learning_rate: float = 5e-4
    """Adam learning rate (actor and critic)."""
    adam_eps: float = 1e-5
    """Adam epsilon (CleanRL's PPO value; torch's default is 1e-8)."""
    anneal_lr: bool = False
    """Linearly anneal the learning rate to 0 over the budget."""
    gamma: float = 0.99
    """Discount factor."""
    advantage: str = "gae"
    """'gae' (GAE(lambda) with the current critic) or 'nstep' (the paper's n-step returns, target critic)."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    nstep: int = 5
    """n for 'nstep' returns."""
    target_update_every: int = 200
    """PPO updates between hard copies of the critic into the target critic ('nstep' only)."""
    update_epochs: int = 4
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per epoch, split over (step, env) so a team's robots stay together."""
    clip_coef: float = 0.2
    """PPO surrogate clip range."""
    clip_vloss: bool = False
    """Clip the value loss like the policy ratio."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip, applied to the actor and to the critic separately."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    bootstrap_truncation: bool = True
    """Bootstrap V(final obs) where an episode hits its time limit (False: treat it as terminal, as the authors did)."""
    advantages_per_epoch: bool = False
    """Recompute advantages and returns with the current critic before every epoch (the authors' code), not once."""
    resample_every: int = 10
    """Episodes between training-team resamples, per env."""
    checkpoint_every: int = 200_000
    """Env steps between checkpoints of latest.pt (taken at the first update past each multiple, plus one at the end)."""
    log_every: int = 1
    """Updates between log lines."""
    log_stdout: bool = False
    """Also print SB3's log table to stdout (off: the CLI draws a progress bar)."""


@dataclass
class ExperimentConfig:
    """A named preset; the YAML of an experiment only holds what it changes elsewhere."""

    name: str = "default"
    """Folder under the store root that holds this experiment's runs."""
    description: str = ""
    """One line for humans."""


@dataclass
class StoreConfig:
    root: str = "runs"
    """Root folder of the result store."""


@dataclass
class TrainConfig:
    """One training run, fully resolved."""

    env: EnvConfig = field(default_factory=EnvConfig)
    arch: ArchConfig = field(default_factory=ArchConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    store: StoreConfig = field(default_factory=StoreConfig)
    seed: int = 0
    """Seed of every random stream of the run."""
    device: str = "cpu"
    """'cpu', 'cuda', 'cuda:1', or 'auto' (CUDA when present)."""
    torch_threads: int = 1
    """Torch intra-op threads for this run (0 = torch's default). 1 is fastest here: the batched
    env and the small networks stall on intra-op parallelism; scale out with parallel jobs instead."""
    force: bool = False
    """Retrain from scratch even if the run is done (set by ``capcli train --force``)."""
