"""Checkpoint files: written atomically with one rotated backup, read back only when whole.

A week-long protocol writes thousands of checkpoints; a kill, a full disk or a damaged file must
cost at most one checkpoint interval and never be taken for a good state:

* :func:`save_checkpoint` writes to a temporary file beside the target, fsyncs it, moves the
  current file to ``<name>.prev`` (:func:`backup_path`) and then renames the new one into place, so
  that a kill at any point leaves the newest complete file, or its predecessor, or both.
* every file carries the SHA-256 of its content, checked before anything is unpickled;
* :func:`load_checkpoint` reads the newest file (``weights_only=True``) and, if it is unreadable or
  its ``validate`` hook rejects it, falls back to the backup with a warning that names both files.
  When neither can be used it raises :class:`CheckpointError`, naming every file, why it was
  refused and what to do.
"""

from __future__ import annotations

import hashlib
import io
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

__all__ = ["CheckpointError", "backup_path", "load_checkpoint", "read_checkpoint", "save_checkpoint"]


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (unreadable, or of another run or version); the
    message names the file and what to do."""


def backup_path(path: str | os.PathLike) -> Path:
    """Where :func:`save_checkpoint` keeps the previous file: ``<name>.prev`` beside ``path``."""
    path = Path(path)
    return path.with_name(path.name + ".prev")


#: The envelope's format tag: ``{"format": FORMAT, "sha256": hex digest, "payload": uint8 tensor}``.
FORMAT = "c3f-checkpoint/1"


def save_checkpoint(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save(obj)`` to ``path`` atomically, keeping the file it replaces as the backup.

    The file is an envelope around ``obj``'s torch serialisation with its SHA-256, because
    ``torch.load`` reads damaged tensor bytes without complaint (the zip's CRCs are not checked):
    :func:`read_checkpoint` verifies the digest before it unpickles anything.
    """
    path = Path(path)
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    payload = buffer.getbuffer()  # a view, not a copy: checkpoints with a replay run to 100s of MB
    envelope = {
        "format": FORMAT,
        "sha256": hashlib.sha256(payload).hexdigest(),
        "payload": torch.frombuffer(payload, dtype=torch.uint8),
    }
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(envelope, f)
        f.flush()
        os.fsync(f.fileno())
    if path.exists():
        os.replace(path, backup_path(path))
    os.replace(tmp, path)
    # The renames are durable only once the folder's entry is on disk.
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def read_checkpoint(path: str | os.PathLike) -> Any:
    """One file written by :func:`save_checkpoint`, loaded with ``weights_only=True`` after its
    digest is checked; :class:`CheckpointError` (naming the file) if it is truncated, damaged or
    no c3f checkpoint; ``FileNotFoundError`` if it is missing."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        envelope = torch.load(path, weights_only=True)
    except Exception as error:  # torch raises RuntimeError, EOFError, UnpicklingError, ... by damage
        reason = str(error).strip().splitlines()[0] if str(error).strip() else ""
        raise CheckpointError(
            f"{path} is unreadable ({type(error).__name__}: {reason}): truncated or damaged"
        ) from error
    if not (isinstance(envelope, dict) and envelope.get("format") == FORMAT):
        found = envelope.get("format") if isinstance(envelope, dict) else type(envelope).__name__
        raise CheckpointError(
            f"{path} is no {FORMAT} file (format {found!r}): written by another c3f version or another program"
        )
    payload = memoryview(envelope["payload"].numpy())
    if hashlib.sha256(payload).hexdigest() != envelope["sha256"]:
        raise CheckpointError(f"{path} is damaged: its content does not match its SHA-256")
    return torch.load(io.BytesIO(payload), weights_only=True)


def load_checkpoint(
    path: str | os.PathLike, validate: Callable[[Any, Path], None] | None = None
) -> Any | None:
    """The state in ``path``, or in its backup when ``path`` cannot be used; None when neither file
    exists.

    Args:
        path: the checkpoint :func:`save_checkpoint` writes.
        validate: called as ``validate(state, file)``; raises :class:`CheckpointError` for a
            readable state that does not belong here (another run, another format version).

    Raises:
        CheckpointError: neither the file nor its backup can be used. The message lists each file
            with its reason and says how to start afresh.
    """
    path = Path(path)
    refused: list[str] = []
    for candidate in (path, backup_path(path)):
        if not candidate.exists():
            continue
        try:
            state = read_checkpoint(candidate)
            if validate is not None:
                validate(state, candidate)
        except CheckpointError as error:
            refused.append(str(error))
            continue
        if refused:
            warnings.warn(
                f"{refused[0]}; resuming from the previous checkpoint {candidate} instead "
                "(at most one checkpoint interval is retrained)",
                RuntimeWarning,
                stacklevel=2,
            )
        return state
    if refused:
        raise CheckpointError(
            "; ".join(refused)
            + f". Nothing to resume from: delete {path} (and {backup_path(path)}) to start this run afresh,"
            " or point the run at its own checkpoint folder"
        )
    return None
