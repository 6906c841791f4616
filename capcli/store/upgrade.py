"""``capcli store upgrade``: a store written by an older capcli, brought to today's format in place (issue 29 §15).

What a store from before checksums (capcli before 8352c86) lacks, and what this adds:

- the ``.sha256`` sidecar of each checkpoint (``store.checksum``). It is added only after the checkpoint loads as
  a state dict (``torch.load(weights_only=True)``) and the identity its own config and counters imply is its run
  folder's and its config.yaml's (``store.identity``), from the very bytes the sidecar then lists. A checkpoint
  that records an identity but has no sidecar was written by a capcli that writes checksums, so its sidecar was
  deleted or the file was copied in: it is not signed, and stays refused as unverifiable.
- the config.yaml keys that later versions added, at the schema's defaults (``identity.with_defaults``): what
  the run was trained with, spelled as today's config.yaml is; the config digest stays what it was.

Every file is replaced atomically (a temporary file, then a rename), each run under its lock, and a run that is
already current is left alone, so an upgrade that is stopped is finished by running it again. A run that
cannot be upgraded is named with why; the others are upgraded all the same.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass, field
from pathlib import Path

from capcli.errors import UserError
from capcli.store.atomic import atomic_write_text
from capcli.store.checksum import checkpoint_problem, records_identity, sidecar
from capcli.store.identity import checkpoint_identity, checkpoint_mismatch, folder_identity, with_defaults
from capcli.store.runs import RunDir, RunLockedError, find_runs


@dataclass
class _Upgraded:
    signed: list[Path] = field(default_factory=list)
    configs: list[Path] = field(default_factory=list)
    runs: set[str] = field(default_factory=set)
    problems: list[str] = field(default_factory=list)


def upgrade_store(store: Path, experiment: str | None = None) -> str:
    """Upgrade every run of ``store`` (of ``experiment`` only, when given) in place; the summary, or
    ``UserError`` naming each run that could not be upgraded (after upgrading the rest)."""
    if not store.is_dir():
        raise UserError(f"no store at {store}" if not store.exists() else f"--store {store} is a file, not a store")
    runs = find_runs(store, experiment)
    if not runs:
        raise UserError(f"no runs in {store}" + (f" of experiment {experiment!r}" if experiment else ""))
    done = _Upgraded()
    for run in runs:
        if problem := run.link_problem():  # before the lock: not even .lock is written through a link
            done.problems.append(problem)
            continue
        try:
            with run.lock():
                _upgrade_run(run, done)
        except RunLockedError as err:
            done.problems.append(f"{err}; it was not upgraded")
        except UserError as err:  # a config.yaml that cannot be read
            done.problems.append(str(err))
        except OSError as err:
            done.problems.append(f"cannot write into run folder {run.path} ({err.strerror or err}); it was not "
                                 "upgraded")
    summary = (f"upgraded {len(done.runs)} of {len(runs)} run(s) in {store}: a checksum added to "
               f"{len(done.signed)} checkpoint(s), the keys added since filled in {len(done.configs)} "
               f"config.yaml file(s)" if done.runs else f"every run in {store} is already current ({len(runs)} run(s))")
    if done.problems:
        raise UserError(f"{summary}; {len(done.problems)} could not be:\n  " + "\n  ".join(done.problems))
    return summary


def _upgrade_run(run: RunDir, done: _Upgraded) -> None:
    config = run.config()  # StoredYamlError names the file: nothing to check a checkpoint against without it
    sidecars: dict[Path, str] = {}
    for path in (run.latest_checkpoint, run.final_checkpoint):
        if not path.is_file():
            continue
        if sidecar(path).is_file() or records_identity(path) is not False:
            if problem := checkpoint_problem(path):  # damaged, or signed once and the signature removed
                done.problems.append(problem)
                return
            continue
        digest, problem = _checked(path, run, config)
        if problem:
            done.problems.append(problem)
            return  # all or none: a run signed at one checkpoint only would resume or evaluate half-checked
        sidecars[path] = digest
    for path, digest in sidecars.items():
        atomic_write_text(sidecar(path), f"{digest}  {path.name}\n")
        done.signed.append(path)
        done.runs.add(run.name)
    filled = with_defaults(config)
    if filled != config:
        from omegaconf import OmegaConf

        # unresolved: a stored ${...} stays text, as ``RunDir.config`` reads it
        atomic_write_text(run.config_path, OmegaConf.to_yaml(OmegaConf.create(filled), resolve=False))
        done.configs.append(run.config_path)
        done.runs.add(run.name)


def _checked(path: Path, run: RunDir, config: dict) -> tuple[str, str]:
    """(sha256 of checkpoint ``path``, '') once its bytes load as a checkpoint of this run (its layout and
    ``config``), else ('', why not)."""
    import torch  # here: only an upgrade that has a checkpoint to check loads torch

    data = path.read_bytes()
    try:
        ckpt = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
        identity = checkpoint_identity(ckpt)
    except Exception as err:  # whatever a file that is not a checkpoint raises: named, never signed
        return "", (f"checkpoint {path} cannot be read as a checkpoint ({type(err).__name__}: {str(err)[:120]}), "
                    f"so it was not signed; retrain run {run.name} with `capcli train --force`")
    if problem := checkpoint_mismatch(path, identity, folder_identity(run, config)):
        return "", problem
    return hashlib.sha256(data).hexdigest(), ""
