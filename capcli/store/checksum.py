"""Checksums of checkpoints: a ``<file>.sha256`` sidecar written with every checkpoint, verified on load.

The sidecar holds the sha256 of the new file and of the one it replaces (the first line is the
new one). It is published just before the checkpoint itself, so a crash between the two renames
leaves a file whose digest is still listed. A checkpoint without a sidecar is refused: a deleted
sidecar, or a file copied in without one, cannot be told from an altered file (a zip CRC check
passes any valid checkpoint, another run's included). Only hashlib and zipfile: no torch.
"""

from __future__ import annotations

import hashlib
import pickletools
import zipfile
from pathlib import Path

from capcli.errors import UserError
from capcli.store.atomic import atomic_open, atomic_write_text
from capcli.store.folder_names import is_setting_name

SUFFIX = ".sha256"


class CorruptCheckpointError(UserError):
    """A checkpoint that is missing, cut short or altered since it was written."""


def sidecar(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + SUFFIX)


def _digest_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _listed(path: Path) -> list[str]:
    return [line.split()[0] for line in sidecar(path).read_text().splitlines() if line.strip()]


def write_checked(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically with its sha256 sidecar."""
    path = Path(path)
    digest = hashlib.sha256(data).hexdigest()
    previous: list[str] = []
    try:
        previous = _listed(path)[:1]
    except (OSError, IndexError):
        pass
    with atomic_open(path, "wb") as f:
        f.write(data)
        lines = [f"{digest}  {path.name}"] + [f"{d}  {path.name} (previous)" for d in previous if d != digest]
        atomic_write_text(sidecar(path), "\n".join(lines) + "\n")


def checkpoint_problem(path: str | Path) -> str:
    """'' when ``path`` is intact, else what is wrong with it (naming the file and what to do)."""
    path = Path(path)
    fix = "retrain the run with `capcli train --force` (or delete the file to resume from scratch)"
    if not path.is_file():
        return f"checkpoint {path} does not exist; {fix}"
    try:
        return _digest_problem(path, _digest_file(path), fix)
    except OSError as err:
        return f"checkpoint {path} cannot be read ({err.strerror or err}); {fix}"


def records_identity(path: str | Path) -> bool | None:
    """Whether checkpoint ``path`` records a run identity (every checkpoint since checksums did; the ones from
    before do not), read from its pickle's opcodes without running it and without torch; None when it is not a
    readable torch checkpoint at all."""
    try:
        with zipfile.ZipFile(path) as z:
            name = next((n for n in z.namelist() if n.endswith("/data.pkl") or n == "data.pkl"), None)
            if name is None or z.getinfo(name).file_size > 64 << 20:  # tensors are stored beside it, not in it
                return None
            data = z.read(name)
        return any(arg == "identity" for _, arg, _ in pickletools.genops(data))
    except (OSError, zipfile.BadZipFile, ValueError, EOFError, KeyError):
        return None


def predates_checksums(path: str | Path) -> bool:
    """Whether checkpoint ``path`` was written by a capcli from before checksums: no sidecar beside it and no run
    identity in it. A checkpoint of today's capcli whose sidecar was deleted holds its identity, and stays refused
    as unverifiable; one from before is what ``capcli store upgrade`` checks against its run folder and signs."""
    path = Path(path)
    return path.is_file() and not sidecar(path).is_file() and records_identity(path) is False


def upgrade_hint(path: str | Path) -> str:
    """The one message for a checkpoint from before checksums: what it is and the command that upgrades it."""
    path = Path(path)
    run = path.parent.parent  # STORE/<experiment>/<env>/<arch>/[<setting>/]seed_<k>/checkpoints/<name>
    try:
        root = str(run.parents[3 + is_setting_name(run.parent.name)])
    except IndexError:
        root = "STORE"
    return (f"checkpoint {path} was written by a capcli from before checkpoints carried checksums (no "
            f"{sidecar(path).name} beside it, no run identity in it); upgrade the store once with "
            f"`capcli store upgrade --store {root}`, which checks each such checkpoint against its run folder and "
            "adds its checksum")


def _digest_problem(path: Path, actual: str, fix: str) -> str:
    if not sidecar(path).is_file() and predates_checksums(path):
        return upgrade_hint(path)
    if not sidecar(path).is_file():
        return (f"checkpoint {path} has no checksum file {sidecar(path).name} beside it (deleted, or the checkpoint "
                f"was copied in without it), so it cannot be verified as this run's; {fix}")
    listed = _listed(path)
    if actual not in listed:
        try:
            with zipfile.ZipFile(path) as z:
                z.testzip()
        except zipfile.BadZipFile as err:
            return f"checkpoint {path} is truncated or corrupt ({err}); {fix}"
        except OSError:
            pass
        return (f"checkpoint {path} does not match its checksum in {sidecar(path).name} "
                f"(sha256 {actual[:12]}..., expected {listed[0][:12] if listed else '?'}...): it is "
                f"corrupt; {fix}")
    return ""


def read_verified(path: str | Path) -> tuple[bytes, str]:
    """The bytes of checkpoint ``path`` and their sha256, read once, after checking them against the sidecar
    (``CorruptCheckpointError`` otherwise): what is loaded is exactly what was verified."""
    path = Path(path)
    fix = "retrain the run with `capcli train --force` (or delete the file to resume from scratch)"
    if not path.is_file():
        raise CorruptCheckpointError(f"checkpoint {path} does not exist; {fix}")
    try:
        data = path.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        problem = _digest_problem(path, digest, fix)
    except OSError as err:
        problem = f"checkpoint {path} cannot be read ({err.strerror or err}); {fix}"
    if problem:
        raise CorruptCheckpointError(problem)
    return data, digest


def verify_checkpoint(path: str | Path) -> None:
    """Raise ``CorruptCheckpointError`` unless ``path`` is intact."""
    problem = checkpoint_problem(path)
    if problem:
        raise CorruptCheckpointError(problem)
