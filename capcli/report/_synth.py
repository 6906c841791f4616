"""Synthetic episode data with known effects, for tests and the report benchmark.

``python -m capcli.report._synth STORE [--teams 100 --episodes 10 --seeds 3]`` writes a full
sweep's episode files (2 envs x 5 archs x seeds x 4 splits) plus training curves, and each run's
config.yaml, a ``done`` run.json and a (stand-in) final checkpoint, so ``capcli report --store STORE``
can be timed without training anything.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import numpy as np
import pandas as pd

from capcli.report.spec import ARCH_ORDER
from capcli.study import CAP_DIMS, EPISODE_STEPS, TEAM_SIZES, applies

HSN_STEPS = EPISODE_STEPS["hsn"]
SIZE_CORRELATION = 0.8
HMT_STEPS = EPISODE_STEPS["hmt"]

# Mean return and steps (HMT) per env x split x arch, shaped so that every claim C1..C7 holds.
PAPER_LIKE: dict[str, dict[str, dict[str, dict[str, float]]]] = {
    "hmt": {
        "train": {a: {"return": 3.0, "steps": s} for a, s in
                  zip(ARCH_ORDER, (45.0, 45.0, 40.0, 40.0, 41.0))},
        "new-teams": {a: {"return": r, "steps": s} for a, r, s in
                      zip(ARCH_ORDER, (1.5, 1.6, 2.8, 2.5, 2.4), (70.0, 68.0, 40.0, 50.0, 55.0))},
        "new-robots": {a: {"return": r, "steps": s} for a, r, s in
                       zip(ARCH_ORDER, (1.0, 1.0, 2.6, 2.5, 2.0), (80.0, 80.0, 45.0, 48.0, 60.0))},
        # quota_met: the share of episodes that meet the quota (the others run to the step limit)
        "large-teams": {a: {"return": r, "steps": s, "quota_met": q} for a, r, s, q in
                        zip(ARCH_ORDER, (1.0, 1.2, 3.0, 2.8, 2.5), (60.0, 58.0, 30.0, 33.0, 36.0),
                            (0.6, 0.6, 0.9, 0.85, 0.8))},
    },
    "hsn": {
        "train": {a: {"return": r} for a, r in zip(ARCH_ORDER, (-5.0, -4.75, -8.0, -5.0, -4.75))},
        "new-teams": {a: {"return": r} for a, r in zip(ARCH_ORDER, (-9.0, -9.5, -7.0, -6.0, -5.0))},
        "new-robots": {a: {"return": r} for a, r in zip(ARCH_ORDER, (-9.0, -9.0, -8.0, -6.0, -5.0))},
        "large-teams": {a: {"return": r} for a, r in zip(ARCH_ORDER, (-30.0, -31.0, -25.0, -22.0, -20.0))},
    },
}


def paper_like() -> dict:
    return copy.deepcopy(PAPER_LIKE)


def synth_episodes(
    env: str, arch: str, seed: int, split: str, means: dict | None = None, teams: int = 5,
    episodes: int = 2, sizes: tuple[int, ...] | None = None, seed_sd: float = 0.02,
    episode_sd: float = 0.3, experiment: str = "default",
) -> pd.DataFrame:
    """One run's episodes of one split as the rows ``read_episodes`` returns (metrics known).

    Each seed's metric is its target mean plus a seed offset ~ N(0, seed_sd * |mean|); the
    episode noise is symmetric around that, so seed means sit near target + offset.
    """
    means = (means or PAPER_LIKE)[env][split][arch]
    sizes = sizes or TEAM_SIZES[split]
    rng = np.random.default_rng([seed, ARCH_ORDER.index(arch) if arch in ARCH_ORDER else 9, len(split), len(env)])
    n = teams * episodes
    frames = []
    # A run scores every size: its offset is mostly shared across sizes (correlation SIZE_CORRELATION), as in
    # the converged runs (0.76-0.99), so that the tests see the dependence that the claims engine must handle.
    shared = rng.normal(0.0, seed_sd, 2)
    for size in sizes:
        team_index = np.repeat(np.arange(teams), episodes)
        offset = np.sqrt(SIZE_CORRELATION) * shared + np.sqrt(1 - SIZE_CORRELATION) * rng.normal(0.0, seed_sd, 2)
        ret = means["return"] * (1 + np.sign(means["return"]) * offset[0]) + rng.normal(0, episode_sd, n)
        row = {
            "split": split, "team_index": team_index, "team_size": size,
            "episode": np.tile(np.arange(episodes), teams), "episode_index": np.arange(n),
            # (N, C) per team as the writer stores them: C = 2 for HMT (lumber, concrete), 1 for HSN.
            "capabilities": [[[0.5] * CAP_DIMS[env]] * size] * n, "ids": [list(range(size))] * n, "return": ret,
        }
        if env == "hmt":
            steps = np.clip(np.round(means["steps"] * (1 + offset[1]) + rng.normal(0, 5.0, n)), 5, HMT_STEPS)
            met = steps < HMT_STEPS
            if "quota_met" in means:  # episodes that miss the quota run to the step limit
                met &= rng.random(n) < np.clip(means["quota_met"] * (1 + offset[0]), 0.0, 1.0)
                steps = np.where(met, steps, HMT_STEPS)
            t = np.arange(HMT_STEPS)[None, :]
            # linear delivery until done; 6 decimals, as evaluate stores them
            frac_left = np.round(np.clip(1 - (t + 1) / steps[:, None], 0, 1), 6)
            row.update(
                steps=steps.astype(int), steps_to_quota=steps.astype(int), quota_met=met,
                surplus=np.abs(rng.normal(0, 0.2, n)), quota_lumber=np.full(n, 4), quota_concrete=np.full(n, 3),
                quota_met_by_step=list((t + 1 >= steps[:, None]) & met[:, None]),
                lumber_remaining_by_step=list(frac_left), concrete_remaining_by_step=list(np.round(frac_left * 0.9, 6)),
            )
        else:
            connect_at = rng.integers(5, 120, n)  # beyond 80: never connected
            t = np.arange(HSN_STEPS)[None, :]
            by_step = t >= connect_at[:, None]
            coll = rng.poisson(0.2, n).astype(float)  # evaluate sums float series: counts arrive as floats
            bound = rng.poisson(0.1, n).astype(float)
            row.update(
                steps=np.full(n, HSN_STEPS), overlap=np.abs(rng.normal(0.2, 0.05, n)),
                connected_final=by_step[:, -1], connected_frac=by_step.mean(axis=1),
                violations=coll + bound, collisions=coll, boundary_violations=bound,
                connected_by_step=list(by_step),
            )
        frames.append(pd.DataFrame(row))
    df = pd.concat(frames, ignore_index=True)
    df.insert(0, "experiment", experiment)
    df.insert(1, "env", env)
    df.insert(2, "arch", arch)
    df.insert(3, "seed", seed)
    return df


def synth_frame(seeds: int = 3, means: dict | None = None, envs=("hmt", "hsn"), archs=ARCH_ORDER,
                splits=tuple(TEAM_SIZES), **kwargs) -> pd.DataFrame:
    """All runs' episodes in one frame (ID archs skip new-robots, as evaluate does)."""
    parts = [
        synth_episodes(env, arch, seed, split, means=means, **kwargs)
        for env in envs for arch in archs for seed in range(seeds) for split in splits
        if applies(env, split, arch)
    ]
    return pd.concat(parts, ignore_index=True)


def write_progress(path: Path, env: str, arch: str, seed: int, updates: int = 50) -> None:
    """An SB3-style progress.csv whose return rises towards the arch's training-team mean."""
    target = PAPER_LIKE[env]["train"].get(arch, {"return": 0.0})["return"]
    rng = np.random.default_rng([seed, len(arch)])
    steps = np.linspace(0, 2_000_000, updates).astype(int) + 4096
    start = target - 3 * abs(target) - 1
    curve = target + (start - target) * np.exp(-steps / 4e5) + rng.normal(0, 0.05 * abs(target) + 0.01, updates)
    path.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame({"time/total_timesteps": steps, "rollout/ep_return_mean": curve, "train/loss": 0.0}).to_csv(
        path, index=False
    )


SYNTH_STEPS = 2_000_000
"""The budget the synthetic runs claim (their config's algo.total_steps and run.json's steps)."""


def write_run_record(root: Path, experiment: str, env: str, arch: str, seed: int, status: str = "done",
                     steps: int = SYNTH_STEPS, revision: str | None = None) -> Path:
    """A run folder's config.yaml (the schema's defaults for env/arch/seed), run.json and final checkpoint
    (bytes with their checksum sidecar, which is all the store checks), as ``capcli train`` leaves them."""
    from capcli import __version__
    from capcli.provenance import git_revision
    from capcli.schema import AlgoConfig, ArchConfig, EnvConfig, ExperimentConfig, TrainConfig
    from capcli.store.checksum import write_checked
    from capcli.store.runs import RunDir, write_config

    run = RunDir.of(root, experiment, env, arch, seed)
    run.path.mkdir(parents=True, exist_ok=True)
    write_config(run.path, TrainConfig(env=EnvConfig(name=env), arch=ArchConfig(name=arch),
                                       algo=AlgoConfig(total_steps=SYNTH_STEPS),
                                       experiment=ExperimentConfig(name=experiment), seed=seed))
    write_checked(run.final_checkpoint, f"synthetic {run.name}".encode())
    run.write_status(status, steps=steps, updates=steps // 4096, capcli=__version__,
                     git_rev=git_revision() if revision is None else revision)
    return run.path


def write_store(
    root: Path,
    seeds: int = 3,
    teams: int = 100,
    episodes: int = 10,
    means: dict | None = None,
    experiment: str = "default",
    envs=("hmt", "hsn"),
    archs=ARCH_ORDER,
    splits=tuple(TEAM_SIZES),
    records: bool = True,
) -> list[Path]:
    """A synthetic result store: eval/<split>.mcap per run and split, train/progress.csv per run, and
    (``records``) each run's config.yaml, run.json and final checkpoint (``write_run_record``)."""
    from capcli.store.episodes import write_episode_file
    from capcli.store.identity import file_sha256
    from capcli.store.runs import RunDir

    written = []
    for env in envs:
        for arch in archs:
            for seed in range(seeds):
                run = RunDir.of(root, experiment, env, arch, seed)
                if records:
                    write_run_record(root, experiment, env, arch, seed)
                write_progress(run.progress_csv, env, arch, seed)
                for split in splits:
                    if not applies(env, split, arch):
                        continue
                    df = synth_episodes(env, arch, seed, split, means=means, teams=teams, episodes=episodes,
                                        experiment=experiment)
                    metadata = {"experiment": experiment, "env": env, "arch": arch, "seed": seed, "split": split}
                    if records:  # made from the run's final checkpoint, as `capcli evaluate` records it
                        metadata["checkpoint_sha256"] = file_sha256(run.final_checkpoint)
                    rows = df.drop(columns=["experiment", "env", "arch", "seed"]).to_dict("records")
                    path = run.eval_path(split)
                    write_episode_file(path, metadata, _plain(rows))
                    written.append(path)
    return written


def _plain(rows: list[dict]) -> list[dict]:
    """numpy scalars/arrays -> Python values (JSON-encodable summaries)."""
    out = []
    for row in rows:
        out.append({k: (v.tolist() if isinstance(v, np.ndarray) else v.item() if isinstance(v, np.generic) else v)
                    for k, v in row.items()})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("store", type=Path)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--teams", type=int, default=100)
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    paths = write_store(args.store, seeds=args.seeds, teams=args.teams, episodes=args.episodes)
    print(f"wrote {len(paths)} episode files under {args.store}")


if __name__ == "__main__":
    main()


def run_scores(seeds: int, correlation: float, sd: float = 1.0, means: dict | None = None,
               archs=ARCH_ORDER, rng_seed: int = 0) -> pd.DataFrame:
    """A run-scores table (``report``'s run_scores.csv) with a known dependence: each run's scores at every
    split and team size of an env share a normal offset with ``correlation`` between any two of them, of
    spread ``sd``, around ``means`` (PAPER_LIKE's shape; every arch at 0 when None: no effect)."""
    rng = np.random.default_rng(rng_seed)
    rows = []
    for env, splits in PAPER_LIKE.items():
        for arch in archs:
            coords = [(split, size, metric) for split in splits if applies(env, split, arch)
                      for size in TEAM_SIZES[split] for metric in (("return", "steps", "quota_met")
                                                                   if env == "hmt" else ("return",))]
            for seed in range(seeds):
                shared = rng.standard_normal()
                for split, size, metric in coords:
                    mu = means[env][split][arch].get(metric, 0.0) if means else 0.0
                    z = np.sqrt(correlation) * shared + np.sqrt(1 - correlation) * rng.standard_normal()
                    rows.append({"env": env, "split": split, "team_size": size, "arch": arch, "seed": seed,
                                 "metric": metric, "value": mu + sd * z})
    return pd.DataFrame(rows)
