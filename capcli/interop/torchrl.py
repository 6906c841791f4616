"""capcli's HSN and HMT as a batched TorchRL ``EnvBase`` in BenchMARL's multi-agent layout
(extra ``capcli[torchrl]``).

``CapcliEnv(env_name, num_envs, team_size=4, variant="paper", device="cpu", seed=0)`` drives one
``capcli.envs`` batch of ``num_envs`` envs; batch size ``(num_envs,)``. Keys:

- ``("agents", "observation")`` ``(B, N, D)``: each robot's actor input for option ``arch``
  (default ``ca_mlp``: own obs + capability; ``id_*``: own obs + one-hot pool id);
- ``("agents", "action")`` ``(B, N)`` long in 0..4 (one-hot with ``categorical_actions=False``);
- ``("agents", "reward")`` ``(B, N, 1)``: the team's shared reward, per robot;
- ``("agents", "done" | "terminated" | "truncated")`` ``(B, N, 1)`` and the same at the root ``(B, 1)``;
- ``"state"`` ``(B, N * D)``: every robot's input (what a centralised critic sees).

Finished envs are reset by TorchRL's ``"_reset"`` mask (capcli's masked reset); training teams are
redrawn every ``resample_every`` episodes per env exactly as capcli's PPO does (``team=None``), or
``team`` fixes one (see ``capcli.interop.TeamSource``). ``capcli_task(...)`` gives a BenchMARL task.
"""

from __future__ import annotations

from typing import Any

import torch

from capcli.interop import Observer, TeamSource, _capcli, check_env_name, require

require("torchrl")
require("tensordict", "torchrl")

from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.data import Categorical, Composite, OneHot, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

GROUP = "agents"


class CapcliEnv(EnvBase):
    """See the module docstring."""

    batch_locked = True

    def __init__(self, env_name: str = "hsn", num_envs: int = 1, team_size: int = 4, variant: str = "paper",
                 device: str | torch.device = "cpu", seed: int = 0, *, team: Any = None, arch: str = "ca_mlp",
                 resample_every: int = 10, categorical_actions: bool = True, **options) -> None:
        check_env_name(env_name)
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.env_name, self.num_envs, self.team_size = env_name, num_envs, team_size
        self._make = dict(name=env_name, num_envs=num_envs, team_size=team_size, variant=variant,
                          device=str(self.device), **options)
        self._team_arg, self._resample_every = team, resample_every
        self.categorical_actions = bool(categorical_actions)
        self._build(seed)
        self.observer = Observer(arch, self.env.obs_dim, self.env.cap_dim, team_size)
        self.observer.check_team(self.teams.team)
        self.max_steps = self.env.max_steps
        self.agent_names = [f"robot_{i}" for i in range(team_size)]
        self.group_map = {GROUP: list(self.agent_names)}
        self._make_specs()

    def _build(self, seed: int) -> None:
        self.env = _capcli()["make_env"](seed=int(seed), **self._make)  # ValueError for bad input
        self.teams = TeamSource(self.env_name, self.num_envs, self.team_size, self.env.cap_dim, self._team_arg,
                                resample_every=self._resample_every, seed=int(seed), device=self.device)
        self.env.check_team(self.teams.team)  # capcli's own check: shape, range, ids
        self._seed_value = int(seed)
        self._started = False
        self._ended = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)

    def _make_specs(self) -> None:
        B, N, D = self.num_envs, self.team_size, self.observer.dim
        n_actions = _capcli()["NUM_ACTIONS"]
        dev = self.device
        self.observation_spec = Composite(
            {GROUP: Composite({"observation": Unbounded((B, N, D), device=dev)}, shape=(B, N), device=dev),
             "state": Unbounded((B, N * D), device=dev)},
            shape=(B,), device=dev)
        action = (Categorical(n_actions, shape=(B, N), device=dev) if self.categorical_actions
                  else OneHot(n_actions, shape=(B, N, n_actions), device=dev))
        self.action_spec = Composite({GROUP: Composite({"action": action}, shape=(B, N), device=dev)},
                                     shape=(B,), device=dev)
        self.reward_spec = Composite({GROUP: Composite({"reward": Unbounded((B, N, 1), device=dev)},
                                                       shape=(B, N), device=dev)}, shape=(B,), device=dev)
        flags = {k: Categorical(2, shape=(B, N, 1), dtype=torch.bool, device=dev)
                 for k in ("done", "terminated", "truncated")}
        root = {k: Categorical(2, shape=(B, 1), dtype=torch.bool, device=dev)
                for k in ("done", "terminated", "truncated")}
        self.done_spec = Composite({**root, GROUP: Composite(flags, shape=(B, N), device=dev)},
                                   shape=(B,), device=dev)

    # --- EnvBase ------------------------------------------------------------------------------

    def _set_seed(self, seed: int | None) -> None:
        self._build(0 if seed is None else seed)

    def _observation(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.observer.inputs(obs, self.teams.team)
        return {"observation": x, "state": x.reshape(self.num_envs, -1)}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B, dev = self.num_envs, self.device
        mask = None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                mask = tensordict.get("_reset").reshape(B).to(torch.bool)
            elif (GROUP, "_reset") in tensordict.keys(True):
                mask = tensordict.get((GROUP, "_reset")).reshape(B, -1).any(-1)
        if mask is None:
            mask = torch.ones(B, dtype=torch.bool, device=dev)
        if self._started:
            # an episode cut short by a reset also counts (one that ended in _step is counted there)
            cut = mask & ~self._ended
            if bool(cut.any()):
                self.teams.episode_done(cut)
        if not self._started or bool(mask.all()):
            obs = self.env.reset(self.teams.team)
        elif bool(mask.any()):
            obs = self.env.reset(self.teams.team, mask=mask)
        else:
            obs = self.env.observe()
        self._started = True
        self._ended = self._ended & ~mask
        zeros = torch.zeros(B, dtype=torch.bool, device=dev)
        return self._output(obs, zeros, zeros, None)

    def _output(self, obs: torch.Tensor, terminated: torch.Tensor, truncated: torch.Tensor,
                reward: torch.Tensor | None) -> TensorDictBase:
        B, N = self.num_envs, self.team_size
        o = self._observation(obs)
        term, trunc = terminated.view(B, 1), truncated.view(B, 1)
        done = term | trunc
        group = {"observation": o["observation"], "done": done.unsqueeze(1).expand(B, N, 1).clone(),
                 "terminated": term.unsqueeze(1).expand(B, N, 1).clone(),
                 "truncated": trunc.unsqueeze(1).expand(B, N, 1).clone()}
        if reward is not None:
            group["reward"] = reward.view(B, 1, 1).expand(B, N, 1).to(torch.float32).clone()
        return TensorDict({GROUP: TensorDict(group, batch_size=(B, N), device=self.device), "state": o["state"],
                           "done": done, "terminated": term, "truncated": trunc},
                          batch_size=(B,), device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action"))
        if not self.categorical_actions:
            action = action.to(torch.uint8).argmax(-1)
        result = self.env.step(action.to(torch.long).reshape(self.num_envs, self.team_size).contiguous())
        # the final observation carries the team the episode was played with ...
        out = self._output(result.obs, result.terminated, result.truncated, result.reward)
        done = result.done
        if bool(done.any()):
            # ... then capcli's PPO's team redraw at the end of each episode; the reset comes via "_reset"
            self.teams.episode_done(done)
            self._ended = self._ended | done
        return out


try:  # BenchMARL is optional within the extra: CapcliEnv works without it
    from benchmarl.environments.common import TaskClass as _TaskClass
except ImportError:  # pragma: no cover - depends on the install
    _TaskClass = object


class CapcliTask(_TaskClass):
    """A BenchMARL task over ``CapcliEnv`` (module level, so BenchMARL can pickle it with the experiment)."""

    def get_env_fun(self, num_envs, continuous_actions, seed, device):
        cfg = dict(self.config)
        return lambda: CapcliEnv(cfg.pop("env_name"), num_envs, device=device, seed=seed or 0, **cfg)

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env) -> bool:
        return False

    def max_steps(self, env) -> int:
        return env.max_steps

    def group_map(self, env):
        return env.group_map

    def observation_spec(self, env):
        spec = env.full_observation_spec_unbatched.clone()
        del spec["state"]
        return spec

    def info_spec(self, env):
        return None

    def state_spec(self, env):
        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env):
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env):
        return None

    @staticmethod
    def env_name() -> str:
        return "capcli"


def capcli_task(env_name: str = "hsn", team_size: int = 4, variant: str = "paper", **options) -> CapcliTask:
    """A BenchMARL task over ``CapcliEnv(env_name, ...)``; pass it to ``benchmarl.experiment.Experiment``.

    ``options`` go to ``CapcliEnv`` (``team``, ``arch``, ``resample_every``, ``make_env`` options).
    """
    check_env_name(env_name)
    require("benchmarl", "torchrl")
    return CapcliTask(env_name, dict(env_name=env_name, team_size=team_size, variant=variant, **options))


__all__ = ["GROUP", "CapcliEnv", "CapcliTask", "capcli_task"]
