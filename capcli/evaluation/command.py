"""The store-level command, ``capcli evaluate --split S``: every finished run, zero-shot, on the
split's teams -> ``eval/S.mcap``.

The teams come from ``teams.sample_split(env, split, size, n_teams, split_seed)`` and the envs'
start states and quotas from a seed derived from (split seed, split, size) alone, so every
architecture and seed meets the same teams in the same starts. All teams x episodes of one
team size run as one batch (B = teams x episodes), greedy unless ``stochastic``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from capcli import registry, stopping, study
from capcli.console import stderr_console
from capcli.errors import UserError
from capcli.evaluation.options import SCENES, EvalOptions, Outcome
from capcli.evaluation.table import Bar as _Bar
from capcli.evaluation.table import print_outcomes as _print_table
from capcli.store.identity import config_digest


def env_seed(split_seed: int, split: str, size: int) -> int:
    """The eval envs' seed: a function of the split only, never of the run."""
    words = [split_seed & 0xFFFFFFFF, (split_seed >> 32) & 0xFFFFFFFF, study.SPLITS.index(split), size, 0xE7A1]
    return int(np.random.SeedSequence(words).generate_state(1, np.uint64)[0] >> 1)


def _check(options: EvalOptions) -> list[int]:
    if options.split not in study.SPLITS:
        raise UserError(f"unknown split {options.split!r}; expected one of {', '.join(study.SPLITS)}")
    if any(name is not None and find(name) is None for name, find in (
            (options.env, registry.find_env), (options.arch, registry.find_arch), (options.on_env, registry.find_env))):
        _register_store_plugins(options)  # a file plugin's arch or env, found where its runs recorded it
    if options.env is not None and registry.find_env(options.env) is None:
        raise UserError(f"unknown env {options.env!r}; expected one of {', '.join(registry.envs())}")
    if options.arch is not None and registry.find_arch(options.arch) is None:
        raise UserError(f"unknown architecture {options.arch!r}; expected one of {', '.join(registry.archs())}")
    if options.on_env is not None and registry.find_env(options.on_env) is None:
        raise UserError(f"unknown --on-env {options.on_env!r}; expected one of {', '.join(registry.envs())}")
    if options.on_env is not None and options.comm_radius is not None:
        raise UserError("--on-env and --comm-radius each write an episode file of their own; give one of them")
    if options.scene not in SCENES:
        raise UserError(f"unknown --scene {options.scene!r}; expected one of {', '.join(SCENES)}")
    if options.steps not in SCENES:
        raise UserError(f"unknown --steps {options.steps!r}; expected one of {', '.join(SCENES)}")
    if options.comm_radius is not None and options.comm_radius != "full":
        try:
            radius = float(options.comm_radius)
        except ValueError:
            radius = math.nan
        if not (math.isfinite(radius) and radius > 0):
            raise UserError(f"--comm-radius {options.comm_radius}: give a distance in metres > 0 (e.g. 0.6), or "
                            "'full' for all pairs")
    from capcli.envs.device import resolve_device

    try:
        resolve_device(options.device)
    except ValueError as err:
        raise UserError(f"--device: {err}") from None
    if options.teams < 1 or options.episodes < 1:
        raise UserError(f"--teams and --episodes must be >= 1, got {options.teams} and {options.episodes}")
    sizes = list(options.sizes) if options.sizes else list(study.TEAM_SIZES[options.split])
    twice = sorted({s for s in sizes if sizes.count(s) > 1})
    if twice:  # each would be evaluated, written and counted in the means twice
        once = ",".join(map(str, dict.fromkeys(sizes)))
        raise UserError(f"--sizes {','.join(map(str, sizes))} names team size {', '.join(map(str, twice))} more than "
                        f"once; give each size once (--sizes {once})")
    if options.split == "train" and sizes != [4]:
        raise UserError(f"split 'train' holds the paper's 5 training teams of 4 robots; drop --sizes (got {sizes})")
    return sizes


def _register_store_plugins(options: EvalOptions) -> None:
    """Register the plugins the store's runs record (``registry.load_recorded``): a file plugin beside a config
    folder is known to the store's runs, not to an installed package."""
    from capcli.store.runs import find_runs

    for run in find_runs(options.store, options.experiment):
        try:
            registry.load_recorded(run.read_run_json())
        except UserError:
            continue


def _check_meaningful(sizes: list[int], runs: list[Any]) -> None:
    """Refuse team sizes at which an env's return means nothing (``study.MIN_EVAL_TEAM_SIZE``): a table would
    show them as the best results."""
    least = {env: study.MIN_EVAL_TEAM_SIZE.get(env, (1, "")) for env in sorted({run.env for run in runs})}
    for env, (smallest, why) in least.items():
        small = [s for s in sizes if s < smallest]
        if small:
            fine = [e for e, (n, _) in least.items() if n <= min(small)]
            big = ",".join(str(s) for s in sizes if s >= smallest) or str(smallest)
            raise UserError(f"--sizes {','.join(map(str, small))}: {why}; give {env} sizes of at least {smallest} "
                            f"(e.g. --sizes {big})" + (f", or evaluate only --env {fine[0]}" if fine else ""))


def _check_buildable(sizes: list[int], envs: list[str]) -> None:
    """Each env at each size, built once with one env before any run starts: a size an env cannot hold (HSN's
    start lattice) is one message here, not a failure of every run after its checkpoint is loaded."""
    from capcli.envs import make_env

    for env in envs:
        for size in sizes:
            try:
                make_env(env, 1, size)
            except ValueError as err:
                raise UserError(f"--sizes {size}: {err}; give {env} team sizes it can hold") from None


def sample_teams(env_name: str, split: str, sizes: list[int], n_teams: int, split_seed: int) -> dict[int, Any]:
    from capcli.envs.teams import sample_split

    try:
        return {size: sample_split(env_name, split, size, n_teams, split_seed) for size in sizes}
    except ValueError as err:
        raise UserError(f"cannot sample split {split!r}: {err}") from None


def evaluate_run(run: Any, options: EvalOptions, sizes: list[int], teams: dict[int, Any],
                 on_size: Callable[[int, float], None] = lambda size, ret: None) -> Outcome:
    """Evaluate one finished run on every size of the split and write its episode file."""
    from capcli.envs import make_env
    from capcli.envs.device import resolve_device
    from capcli.envs.world import world_geometry
    from capcli.evaluation.rollout import rollout, summarise
    from capcli.policies.acting import actor_from_checkpoint
    from capcli.store.episodes import EpisodeWriter

    start = time.perf_counter()
    device = resolve_device(options.device)
    cfg = run.config()
    env_cfg = cfg["env"]
    ckpt, digest, identity = _checked_checkpoint(run, cfg, device)
    actor: Any = actor_from_checkpoint(ckpt, device)  # (FilledActor on another env: its forward only)
    target = options.on_env or run.env  # the env it is evaluated on (evaluation.other_env)
    if options.on_env is not None:
        from capcli.evaluation.other_env import FilledActor, check_compatible

        fill = check_compatible([run.env], target)[run.env]
        actor = FilledActor(actor, fill)
    world = world_geometry(target)
    n_episodes = len(sizes) * options.teams * options.episodes
    metadata = {  # capcli/store/identity.py lists these keys for the readers
        "experiment": run.experiment, "env": run.env, "arch": run.arch, "seed": str(run.seed),
        "checkpoint_sha256": digest, "checkpoint_steps": str(identity["steps"]),
        "config_sha256": config_digest(cfg),
        "split": options.split, "split_seed": str(options.split_seed), "sizes": sizes,
        "episodes_per_team": str(options.episodes), "num_episodes": str(n_episodes),
        "stochastic": options.stochastic, "per_step": options.steps, "config": cfg, "world": world,
        "env_seeds": {str(s): env_seed(options.split_seed, options.split, s) for s in sizes},
        "teams": {str(s): {"capabilities": t.capabilities.tolist(), "ids": t.ids.tolist()} for s, t in teams.items()},
        "new_robots": registry.get_env(target).new_robots_text,
    }
    variant = env_cfg.get("variant", "paper")
    if options.on_env is not None:  # the run's reward rule where the target knows it, else the target's default
        known = registry.get_env(target).variants
        variant = variant if variant in known else known[0]
        metadata.update(evaluated_env=target, eval_overrides={"env": target, "env.variant": variant},
                        eval_fill=fill.note)
    comm_radius = env_cfg.get("comm_radius")
    if options.radius != "as-trained":
        comm_radius = options.radius
        metadata["eval_overrides"] = {"env.comm_radius": comm_radius}
    path = run.eval_path(options.file_split)
    returns: list[float] = []
    with EpisodeWriter(path, metadata, step_seconds=world["step_seconds"]) as writer:
        for size in sizes:
            team = teams[size].repeat_interleave(options.episodes).to(device)
            seed = env_seed(options.split_seed, options.split, size)
            env = make_env(target, team.num_envs, size, variant=variant, seed=seed,
                           device=device, comm_radius=comm_radius, safety=env_cfg.get("safety", True),
                           eval_penalty=True)
            generator = None
            if options.stochastic:
                generator = torch.Generator(device=device).manual_seed(seed ^ (run.seed * 0x9E3779B1))
            result = rollout(env, actor, team, greedy=not options.stochastic, generator=generator)
            summaries = summarise(target, result, team.to("cpu"), env.max_steps, options.split, options.episodes)
            index = torch.arange(team.num_envs) % options.episodes
            chosen = {"first": index == 0, "all": index >= 0, "none": index < 0}
            scenes, kept = chosen[options.scene].tolist(), chosen[options.steps].tolist()
            steps = [s if keep else None for s, keep in zip(result.episode_steps(), kept)]
            writer.write_batch(summaries, steps, scenes)
            size_returns = [s["return"] for s in summaries]
            returns += size_returns
            on_size(size, float(np.mean(size_returns)))
    return Outcome(run.name, "written", len(returns), float(np.mean(returns)), str(path),
                   seconds=time.perf_counter() - start, sizes=sizes)


def _checked_checkpoint(run: Any, cfg: Any, device: torch.device) -> tuple[dict, str, dict]:
    """The run's final checkpoint (loaded from the very bytes that matched its sidecar), its sha256 and its
    identity; ``UserError`` when it is corrupt, has no sidecar, or is another run's."""
    import io

    from capcli.store.checksum import read_verified
    from capcli.store.identity import checkpoint_identity, checkpoint_mismatch, folder_identity

    data, digest = read_verified(run.final_checkpoint)  # a flipped bit or a missing sidecar must not become a result
    ckpt = torch.load(io.BytesIO(data), map_location=device, weights_only=True)
    try:
        identity = checkpoint_identity(ckpt)
    except ValueError as err:
        raise UserError(f"checkpoint {run.final_checkpoint}: {err}; retrain the run with `capcli train --force`"
                        ) from None
    steps = run.read_run_json().get("steps")
    expected = folder_identity(run, cfg, steps if isinstance(steps, int) and not isinstance(steps, bool) else None)
    if problem := checkpoint_mismatch(run.final_checkpoint, identity, expected):
        raise UserError(problem)
    return ckpt, digest, identity


def _stale(run: Any, name: str) -> str | None:
    """Why the episode file ``eval/<name>.mcap`` of ``run`` is not kept: not this run's current model's, or
    anything else the report would skip it for (the report's own check, ``report.load.read_episode_file``).
    None: it is kept, or it is cut or corrupt, which ``_kept`` reports (``capcli store repair`` may salvage it)."""
    from capcli.report.load import read_episode_file
    from capcli.store.episodes import EpisodeFileError

    if "@env=" in name:  # evaluated on another env: a file the report keeps apart; its identity is the run's
        from capcli.store.episodes import read_metadata
        from capcli.store.identity import episode_file_problem

        try:
            return episode_file_problem(run.path, read_metadata(run.eval_path(name)))
        except EpisodeFileError:
            return None
    try:
        _, facts = read_episode_file(run, name)
    except EpisodeFileError:
        return None
    except Exception as err:  # what the report would name and skip: rewritten, not kept
        return f"the report would skip it ({err})"
    return facts["identity_problem"]


def _skip_reason(run: Any, options: EvalOptions) -> str | None:
    status = run.status
    if status == "corrupt" and (problem := run.checkpoint_problem()):
        return problem
    if status != "done":
        return f"not finished (status {status}); finish it with `capcli train` first"
    if not run.final_checkpoint.is_file():
        return f"status done but no final checkpoint at {run.final_checkpoint}; retrain it with --force"
    try:
        registry.load_recorded(run.read_run_json())  # a plugin that is a file beside a config folder
    except UserError:
        pass
    if registry.find_arch(run.arch) is None:
        return f"unknown architecture {run.arch!r} in the store layout (a plugin that is not installed?)"
    env = registry.find_env(run.env)
    if env is None:
        return f"unknown env {run.env!r} in the store layout (a plugin that is not installed?)"
    if options.split not in env.splits:
        return f"split {options.split} does not apply to env {run.env} (its spec's splits: {', '.join(env.splits)})"
    if not study.applies(run.env, options.split, run.arch):
        return f"{run.arch} is an ID architecture and cannot act for robots outside the training pool"
    if options.on_env is not None:
        target = registry.get_env(options.on_env)
        if run.env == options.on_env:
            return f"it was trained on {run.env}; --on-env evaluates a run on another env"
        if options.split not in target.splits:
            return f"split {options.split} does not apply to env {options.on_env}"
    return None


def _kept(name: str, path: Path, say: Callable[[str], None]) -> Outcome:
    from capcli.store.episodes import EpisodeFileError, count_episodes

    try:
        count, note = count_episodes(path), ""
    except EpisodeFileError:
        count, note = 0, "truncated or corrupt: `capcli store repair` it or re-evaluate with --force"
    say(f"keep {path} ({note or f'{count} episodes already there'}; --force re-evaluates)")
    return Outcome(name, "kept", episodes=count, file=str(path), note=note)


def evaluate_store(options: EvalOptions) -> int:
    """Evaluate every finished run that matches; 0, or 1 if some run failed to evaluate."""
    from capcli.store.runs import find_runs

    sizes = _check(options)
    console = stderr_console()

    def say(text: str) -> None:
        console.print(f"[evaluate] {text}", highlight=False, markup=False)

    runs = find_runs(options.store, options.experiment, options.env, options.arch)
    filters = " ".join(
        f"--{k} {v}" for k, v in (("experiment", options.experiment), ("env", options.env), ("arch", options.arch)) if v
    )
    if not runs:
        raise UserError(f"no runs in {options.store} {filters}".rstrip() + "; train some first with `capcli train`")

    _check_meaningful(sizes, runs)
    outcomes: list[Outcome] = []
    todo = []
    for run in runs:
        reason = _skip_reason(run, options)
        if problem := run.link_problem():  # never write (eval/, locks) through a link out of the store
            say(f"FAILED {run.name}: {problem}")
            outcomes.append(Outcome(run.name, "failed", note=problem))
        elif reason is not None and reason.startswith("checkpoint "):  # a corrupt final checkpoint: an error
            say(f"FAILED {run.name}: {reason}")
            outcomes.append(Outcome(run.name, "failed", note=reason))
        elif reason is not None:
            say(f"skip {run.name}: {reason}")
            outcomes.append(Outcome(run.name, "skipped", note=reason))
        elif run.eval_path(options.file_split).exists() and not options.force:
            if stale := _stale(run, options.file_split):
                say(f"re-evaluate {run.name}: {run.eval_path(options.file_split)}: {stale}")
                todo.append(run)
            else:
                outcomes.append(_kept(run.name, run.eval_path(options.file_split), say))
        else:
            todo.append(run)
    if (
        all(o.status == "skipped" for o in outcomes)
        and not todo
        and not any("ID architecture" in o.note for o in outcomes)
    ):
        raise UserError(f"no finished runs in {options.store} {filters}".rstrip() + "; finish them with `capcli train`")

    _check_buildable(sizes, sorted({options.on_env or run.env for run in todo}))
    # the same teams for every run of an env: sampled once, here, and handed to each run (and worker)
    teams_by_env = {env: sample_teams(options.on_env or env, options.split, sizes, options.teams, options.split_seed)
                    for env in sorted({run.env for run in todo})}
    if options.on_env is not None and todo:  # one message naming both layouts, before any run starts
        from capcli.evaluation.other_env import check_compatible

        check_compatible(sorted({run.env for run in todo}), options.on_env)
    with _Bar(console, total=len(todo) * len(sizes)) as bar:
        if options.jobs > 1 and len(todo) > 1:
            from capcli.evaluation.parallel import evaluate_in_workers

            outcomes += evaluate_in_workers(evaluate_one, todo, options, sizes, teams_by_env, bar.advance)
        else:
            threads = torch.get_num_threads()
            torch.set_num_threads(options.threads if options.threads > 0 else threads)
            try:
                for run in todo:
                    def on_size(size: int, mean_return: float, run: Any = run) -> None:
                        bar.advance(f"{run.name} size {size}: mean return {mean_return:.3f}")

                    outcomes.append(evaluate_one(run, options, sizes, teams_by_env[run.env], on_size, say))
            finally:
                torch.set_num_threads(threads)
    _print_table(options.file_split, outcomes, options.store)
    return 1 if any(o.status == "failed" for o in outcomes) else 0


def evaluate_one(run: Any, options: EvalOptions, sizes: list[int], teams: dict[int, Any],
                 on_size: Callable[[int, float], None], say: Callable[[str], None]) -> Outcome:
    """One run's evaluation, its failure an ``Outcome`` (one broken run must not stop the others); an
    interrupt goes on up."""
    try:
        return _evaluate_locked(run, options, sizes, teams, on_size, say)
    except UserError as err:
        say(f"FAILED {run.name}: {err}")
        return Outcome(run.name, "failed", note=str(err))
    except OSError as err:
        note = f"cannot write {err.filename or run.eval_dir}: {err.strerror or err}"
        say(f"FAILED {run.name}: {note}")
        return Outcome(run.name, "failed", note=note)
    except Exception as err:
        if stopping.received():  # an interrupt that a library turned into its own error
            raise stopping.Terminated(stopping.how(), stopping.exit_code()) from None
        say(f"FAILED {run.name}: {type(err).__name__}: {err}")
        return Outcome(run.name, "failed", note=f"{type(err).__name__}: {err}")


def _evaluate_locked(run: Any, options: EvalOptions, sizes: list[int], teams: dict[int, Any],
                     on_size: Callable[[int, float], None], say: Callable[[str], None]) -> Outcome:
    """``evaluate_run`` holding the run (shared) and its split (exclusive): a second evaluate of the same
    split is skipped, and ``train --force`` cannot clear the run meanwhile."""
    from capcli.store.runs import RunLockedError

    try:
        run.check_no_links()  # again, now that it is about to be written
        with run.eval_lock(options.file_split):
            path = run.eval_path(options.file_split)
            if path.exists() and not options.force and not _stale(run, options.file_split):  # written while we waited
                return _kept(run.name, path, say)
            return evaluate_run(run, options, sizes, teams, on_size)
    except RunLockedError as err:
        say(f"skip {run.name}: {err}")
        return Outcome(run.name, "skipped", note=str(err))
