"""What a job checks of a run's checkpoints before it trains: that one is this run's (its identity names the
folder and the config), and, when config.yaml is gone, that the checkpoint was made with this command's config."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from capcli.store.runs import RunDir


def _identity(path: Path) -> tuple[dict[str, Any] | None, str]:
    """(the identity a checkpoint records, '') or (None, why it cannot be read)."""
    import io

    import torch

    from capcli.store.checksum import CorruptCheckpointError, read_verified
    from capcli.store.identity import checkpoint_identity

    try:
        data, _ = read_verified(path)
    except CorruptCheckpointError as err:
        return None, str(err)
    try:
        return checkpoint_identity(torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")), ""
    except Exception as err:
        return None, (f"checkpoint {path} cannot be read ({type(err).__name__}: {str(err)[:120]}); delete it to "
                      "restart the run from scratch, or retrain with --force")


def unreadable_checkpoint(path: Path, run: RunDir, config: dict[str, Any]) -> str:
    """'' if ``path`` matches its checksum, loads as a state dict and is this run's (its identity names the run
    folder and ``config``), else why not (the run is failed, never silently retrained or resumed from another
    run's weights)."""
    from capcli.store.identity import checkpoint_mismatch, folder_identity

    identity, problem = _identity(path)
    if identity is None:
        return problem
    return checkpoint_mismatch(path, identity, folder_identity(run, config)) or ""


def missing_config_problem(run: RunDir, config: dict[str, Any]) -> str:
    """'' unless ``run`` has lost its config.yaml and its checkpoint was trained with another config than
    ``config`` (by the digest the checkpoint records): a done run would otherwise be skipped as done with this
    one, and a partial one resumed under it (issue 29 §11)."""
    from capcli.store.identity import checkpoint_mismatch, config_digest, folder_identity

    path = run.final_checkpoint if run.final_checkpoint.is_file() else run.latest_checkpoint
    if not path.is_file():
        return ""
    identity, problem = _identity(path)
    if identity is None:
        return problem
    here = config_digest(config)
    if str(identity.get("config_sha256")) != here:
        return (f"{run.config_path} is missing, and this command's config (digest {here[:12]}) is not the one "
                f"{path} was trained with ({str(identity.get('config_sha256'))[:12]}); run the command it was "
                "trained with (which also restores config.yaml), or retrain it with --force")
    return checkpoint_mismatch(path, identity, folder_identity(run, config)) or ""
