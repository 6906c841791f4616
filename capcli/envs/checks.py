"""An env against its spec, checked where it is built (``make_env``), so at composition (``capcli train``'s probe
builds every env of a sweep first): a pool, a new-robot sampler, an env class or its first team whose capability
width is not the spec's is one ``UserError`` naming the env and the field, before any architecture meets it."""

from __future__ import annotations

from typing import Any

import torch

from capcli.envs.api import POOL_SIZE
from capcli.errors import UserError
from capcli.specs import EnvSpec, resolve

_CHECKED: dict[str, EnvSpec] = {}
"""Specs whose pool and sampler passed (by name; a spec registered again under the name is checked again)."""


def _who(spec: EnvSpec) -> str:
    return f"env {spec.name!r}" + ("" if spec.source == "capcli" else f" (plugin {spec.source})")


def check_spec_fields(spec: EnvSpec) -> None:
    """``UserError`` unless the spec's pool is ``(20, cap_dim)`` and its ``new_robots(u)`` is ``(*u.shape, cap_dim)``,
    and the env class reads only capabilities the spec names."""
    if _CHECKED.get(spec.name) is spec:
        return
    from capcli.envs.base import BaseEnv

    who, width = _who(spec), spec.cap_dim
    try:
        value = resolve(spec.pool)
        caps = torch.as_tensor(value() if callable(value) else value, dtype=torch.float32)
    except Exception as err:
        raise UserError(f"{who}: its field pool does not load ({type(err).__name__}: {err})") from None
    _check_width(who, "pool", tuple(caps.shape), (POOL_SIZE, width), spec)
    u = torch.rand(2, 3, generator=torch.Generator().manual_seed(0))
    try:
        new = torch.as_tensor(resolve(spec.new_robots)(u))
    except Exception as err:
        raise UserError(f"{who}: its field new_robots fails on uniforms of shape (2, 3) "
                        f"({type(err).__name__}: {err})") from None
    _check_width(who, "new_robots", tuple(new.shape), (2, 3, width), spec)
    cls = _env_class(spec)
    if isinstance(cls, type) and issubclass(cls, BaseEnv):
        missing = [c for c in cls.reads if c not in spec.capabilities]
        if missing:
            raise UserError(f"{who}: its env_class {cls.__name__} reads capabilities {missing}, which its field "
                            f"capabilities {spec.capabilities} does not name")
    _CHECKED[spec.name] = spec


def _check_width(who: str, field: str, got: tuple[int, ...], want: tuple[int, ...], spec: EnvSpec) -> None:
    if got != want:
        raise UserError(f"{who}: its field {field} gives shape {got}, but its {spec.cap_dim} capabilities "
                        f"{spec.capabilities} need {want}")


def _env_class(spec: EnvSpec) -> Any:
    try:
        return resolve(spec.env_class)
    except Exception as err:
        raise UserError(f"{_who(spec)}: its field env_class {spec.env_class!r} does not import "
                        f"({type(err).__name__}: {err})") from None


def built_env(spec: EnvSpec, num_envs: int, team_size: int, **kwargs: Any) -> Any:
    """``spec``'s env class built for ``spec`` (a ``BaseEnv`` takes it as ``spec=``), then checked: its name,
    capability width, time limit and first team are the spec's (``UserError`` naming the field otherwise)."""
    from capcli.envs.base import BaseEnv

    cls = _env_class(spec)
    is_base = isinstance(cls, type) and issubclass(cls, BaseEnv)
    env = cls(num_envs, team_size, spec=spec, **kwargs) if is_base else cls(num_envs, team_size, **kwargs)
    who = _who(spec)
    if getattr(env, "name", None) != spec.name:
        raise UserError(f"{who}: its env_class {type(env).__name__} calls itself {getattr(env, 'name', None)!r}, not "
                        f"the spec's name {spec.name!r} (subclass capcli.envs.BaseEnv: it takes the spec's name)")
    if getattr(env, "cap_dim", None) != spec.cap_dim:
        raise UserError(f"{who}: its env_class {type(env).__name__} has cap_dim {getattr(env, 'cap_dim', None)}, "
                        f"but its field capabilities names {spec.cap_dim}: {spec.capabilities}")
    if getattr(env, "max_steps", None) != spec.episode_steps:
        raise UserError(f"{who}: its env_class {type(env).__name__} has max_steps {getattr(env, 'max_steps', None)}, "
                        f"but its field episode_steps is {spec.episode_steps}")
    team_width = env.team.capabilities.shape[-1]
    if team_width != spec.cap_dim:
        raise UserError(f"{who}: its first team has {team_width} capability dims, but its field capabilities names "
                        f"{spec.cap_dim}: {spec.capabilities}")
    return env
