"""What the report refuses to pool, and what it pools with a label: ``refuse_unvouched`` reads a loaded
store (``load.StoreData``) and raises one UserError naming the runs or files and the fix, or adds to
``data.caveats`` what a flag let in (REPORT.md's at-a-glance list)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from capcli.errors import UserError
from capcli.report.load import StoreData
from capcli.report.setup import check_evaluations, check_setups, revision
from capcli.store.runs import RunDir


def refuse_unvouched(data: StoreData, allow_unfinished: bool = False, allow_partial: bool = False,
                     compare: Sequence[str] = ()) -> None:
    """UserError for the first kind of run or file the report cannot vouch for, in this order: runs without
    a readable config, runs not done, mixed setups (``check_setups``), mixed evaluation settings
    (``check_evaluations``: a file evaluated with fewer teams says so, rather than reading as short),
    repaired or short files. What a flag lets in, and runs from several revisions, become
    ``data.caveats`` (REPORT.md's at-a-glance list)."""
    by_name = {run.name: run for run in data.runs}
    where = f"the store {data.store}"
    if data.runs and len(data.bad_configs) == len(data.runs):
        example = data.runs[0]
        raise UserError(
            f"no run of experiment {data.experiment!r} in {where} has a readable config.yaml "
            f"({len(data.runs)} run(s), e.g. {example.path}: {data.bad_configs[example.name]}), so no verdict "
            "can say what it rests on. Train the runs with `capcli train` (it writes config.yaml and run.json "
            "into each run folder), or point --store at a store that `capcli train` wrote."
        )
    if data.bad_configs:
        lines = [f"{by_name[name].path}: {why}" for name, why in data.bad_configs.items()]
        raise UserError(
            f"{_count(len(lines), 'run')} of experiment {data.experiment!r} in {where} cannot be vouched for: "
            "without a readable config.yaml a run's setup is unknown, and a report never pools it:\n  "
            + "\n  ".join(lines)
            + "\nRe-train each with the overrides the rest were trained with and --force (e.g. "
            + _train_command(by_name[next(iter(data.bad_configs))], data.store, force=True)
            + "), or remove its folder to report without it (rm -r FOLDER)."
        )
    outdated = [(run, old) for run in data.runs if data.status.get(run.name) in ("corrupt", "interrupted", "failed")
                and (old := run.outdated_checkpoint())]
    if outdated:  # not damaged: written before checksums, and one command signs them
        raise UserError(
            f"{_count(len(outdated), 'run')} of experiment {data.experiment!r} in {where} "
            f"{'was' if len(outdated) == 1 else 'were'} written by a capcli from before checkpoints carried "
            "checksums, so their checkpoints cannot be verified yet:\n  "
            + "\n  ".join(f"{run.path}: {old.name} has no {old.name}.sha256" for run, old in outdated)
            + f"\nUpgrade the store once with `capcli store upgrade --store {data.store}` (it checks each such "
            "checkpoint against its run folder and adds its checksum), then run the report again."
        )
    unfinished = [run for run in data.runs if data.status.get(run.name) != "done"]
    if unfinished:
        described = [f"{run.path}: {_unfinished(run, data)}" for run in unfinished]
        if not allow_unfinished:
            raise UserError(
                f"{_count(len(unfinished), 'run')} of experiment {data.experiment!r} in {where} "
                f"{'is' if len(unfinished) == 1 else 'are'} not done, and a report pools only finished runs:\n  "
                + "\n  ".join(described)
                + "\nFinish each (resume with `" + _train_command(unfinished[0], data.store) + "`, or add --force "
                "for a failed or corrupt one), or remove its folder (rm -r FOLDER); or pass --allow-unfinished "
                "to pool them anyway, listed at the top of REPORT.md."
            )
        data.caveats.append(
            f"**{_count(len(unfinished), 'run')} not done, pooled anyway** (`--allow-unfinished`): "
            + "; ".join(f"{run.name} ({_unfinished(run, data)})" for run in unfinished))
    foreign = [(row["file"], row["identity_problem"]) for _, row in data.evals.iterrows()
               if isinstance(row.get("identity_problem"), str)] if "identity_problem" in data.evals else []
    if foreign:
        raise UserError(
            f"{_count(len(foreign), 'episode file')} of experiment {data.experiment!r} in {where} cannot be "
            "credited to the run it sits in, and a report never pools such a file:\n  "
            + "\n  ".join(f"{path}: {why}" for path, why in foreign)
        )
    check_setups(data.setups, data.experiment, compare)
    check_evaluations(data.evals, data.experiment)
    partial = _partial_files(data)
    if partial:
        if not allow_partial:
            raise UserError(
                f"{_count(len(partial), 'episode file')} of experiment {data.experiment!r} in {where} "
                f"{'is' if len(partial) == 1 else 'are'} partial, and a report never pools a partial file "
                "with complete ones:\n  " + "\n  ".join(f"{path}: {why}" for path, why in partial)
                + "\nRe-run the evaluation of each with `capcli evaluate --store STORE --split SPLIT --arch ARCH "
                "--force` and the options of the other files, or pass --allow-partial to pool them anyway, "
                "listed at the top of REPORT.md."
            )
        data.caveats.append(
            f"**{_count(len(partial), 'partial episode file')}, pooled anyway** (`--allow-partial`): "
            + "; ".join(f"{_in_store(path, data.store)} ({why})" for path, why in partial))
    revisions = _revisions(data)
    if len(revisions) > 1:
        data.caveats.append(
            f"**runs from {len(revisions)} revisions of capcli**: "
            + "; ".join(f"{rev} ({_count(n, 'run')})" for rev, n in revisions.items())
            + ". Results of different code are pooled; check that nothing between them changes what a run learns.")


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'s' * (n != 1)}"


def _in_store(path: str | Path, store: Path) -> str:
    try:
        return str(Path(path).relative_to(store))
    except ValueError:
        return str(path)


def _train_command(run: RunDir, store: Path, force: bool = False) -> str:
    return (f"capcli train env={run.env} arch={run.arch} seed={run.seed} experiment={run.experiment} "
            f"--store {store}" + (" --force" if force else ""))


def _unfinished(run: RunDir, data: StoreData) -> str:
    """'interrupted at 512 of 1024 env steps' / 'failed (ValueError: ...)' / 'missing (no run.json)'."""
    status = data.status.get(run.name, "?")
    record = data.records.get(run.name, {})
    if status == "missing":
        return "status missing (no run.json: not trained by `capcli train`, or its record was deleted)"
    if status == "corrupt":
        return "status corrupt (run.json or its final checkpoint is damaged)"
    text = f"status {status}"
    steps = record.get("steps")
    setup = data.setups[data.setups["run"] == run.name] if not data.setups.empty else data.setups
    budget = setup["algo.total_steps"].iloc[0] if len(setup) and "algo.total_steps" in setup else None
    if isinstance(steps, int):
        text += f" at {steps:,} of {int(budget):,} env steps" if budget is not None else f" at {steps:,} env steps"
    if status == "failed" and record.get("error"):
        text += f" ({str(record['error'])[:100]})"
    return text


def _partial_files(data: StoreData) -> list[tuple[str, str]]:
    """Episode files that ``capcli store repair`` rewrote, or that hold fewer episodes than their metadata
    says they were written to hold, or than the other files of their env, split and team size."""
    if data.evals.empty:
        return []
    out = []
    most: dict[tuple[str, str, int], int] = {}
    for row in data.evals.itertuples():
        for size, n in row.per_size.items():
            key = (row.env, row.split, size)
            most[key] = max(most.get(key, 0), n)
    for row in data.evals.itertuples():
        why = []
        if isinstance(row.repaired_from, str) and row.repaired_from:
            why.append(f"rewritten by `capcli store repair` from {row.repaired_from}")
        expected = int(row.expected) if pd.notna(row.expected) else None
        if expected is not None and row.episodes < expected:
            why.append(f"{row.episodes} of the {expected} episodes it was written to hold")
        else:
            why += [f"{row.per_size.get(size, 0)} episodes at team size {size} where others have {n}"
                    for (env, split, size), n in sorted(most.items())
                    if (env, split) == (row.env, row.split) and row.per_size.get(size, 0) < n]
        if why:
            out.append((row.file, "; ".join(why)))
    return out


def _revisions(data: StoreData) -> dict[str, int]:
    """Revision -> runs trained at it, most runs first; a run whose run.json records none counts as 'unknown'."""
    counts: dict[str, int] = {}
    for run in data.runs:
        rev = revision(data.records.get(run.name, {}))
        rev = "unknown" if rev in ("?", "unknown") else rev[:12] + ("+dirty" if rev.endswith("+dirty") else "")
        counts[rev] = counts.get(rev, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
