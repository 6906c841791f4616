"""A dry run of an architecture on an env before anything is trained: the actor's input and output shapes.

``capcli train`` probes every (env, arch) of a sweep once, at composition, so a plugin whose actor returns the
wrong shape is one message that names it, before a run folder exists; the test of every registry entry probes
the same way.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from capcli import registry
from capcli.errors import UserError
from capcli.policies.features import extra_dim
from capcli.policies.registry import build_actor
from capcli.specs import NUM_ACTIONS


def _who(kind: str, spec: Any) -> str:
    return f"{kind} {spec.name!r}" + ("" if spec.source == "capcli" else f" (plugin {spec.source})")


def probe(env_config: Any, arch_config: Any, num_envs: int = 2) -> None:
    """``UserError`` naming the env or the architecture when either cannot run a batch of ``num_envs`` teams:
    the env does not build or its sizes are not its spec's, the actor does not build, is not an ``nn.Module``,
    or its inputs or logits have the wrong shape."""
    from capcli.envs import make_env

    env_spec, arch_spec = registry.get_env(env_config.name), registry.get_arch(arch_config.name)
    env_who, arch_who = _who("env", env_spec), _who("architecture", arch_spec)
    n = env_config.team_size
    try:
        env = make_env(env_config.name, num_envs, n, variant=env_config.variant, comm_radius=env_config.comm_radius,
                       safety=env_config.safety)
        obs = env.reset()
    except UserError:
        raise
    except Exception as err:
        raise UserError(f"{env_who}: it does not build a batch of {num_envs} teams of {n} "
                        f"({type(err).__name__}: {err})") from None
    if env.cap_dim != env_spec.cap_dim or env.max_steps != env_spec.episode_steps:
        raise UserError(f"{env_who}: the env has cap_dim {env.cap_dim} and max_steps {env.max_steps}, but its spec "
                        f"says {env_spec.cap_dim} capabilities and {env_spec.episode_steps} steps")
    if tuple(obs.shape) != (num_envs, n, env.obs_dim):
        raise UserError(f"{env_who}: reset returns observations of shape {tuple(obs.shape)}, expected "
                        f"(num_envs, team_size, obs_dim) = {(num_envs, n, env.obs_dim)}")
    try:
        actor = build_actor(arch_config, env.obs_dim, env.cap_dim)
    except Exception as err:
        raise UserError(f"{arch_who}: its builder fails for obs_dim {env.obs_dim}, cap_dim {env.cap_dim} "
                        f"({type(err).__name__}: {err})") from None
    if not isinstance(actor, nn.Module):
        raise UserError(f"{arch_who}: its builder returns a {type(actor).__name__}, not a torch.nn.Module")
    team = env.team
    want = (num_envs, n, NUM_ACTIONS)
    try:
        with torch.no_grad():
            inputs = actor.inputs(obs, team)
            logits = actor(obs, team, env.adjacency)
            again = actor.forward_inputs(inputs, env.adjacency)
    except Exception as err:
        raise UserError(f"{arch_who}: its actor fails on {env_config.name} ({type(err).__name__}: {err})") from None
    width = env.obs_dim + extra_dim(arch_spec.extra, env.cap_dim)
    if tuple(inputs.shape) != (num_envs, n, width):
        raise UserError(f"{arch_who}: actor.inputs returns shape {tuple(inputs.shape)}, expected {(num_envs, n, width)}"
                        " (own observation then id or capability: the centralised critic reads it)")
    for what, out in (("forward", logits), ("forward_inputs", again)):
        if not isinstance(out, torch.Tensor) or tuple(out.shape) != want:
            shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise UserError(f"{arch_who}: its actor's {what} returns logits of shape {shape} for {num_envs} envs x "
                            f"{n} robots on {env_config.name}; expected (num_envs, team_size, {NUM_ACTIONS}) = {want}")
