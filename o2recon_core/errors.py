"""Errors the user can act on: each names the file or setting that is wrong."""

from __future__ import annotations

import errno
import os
from pathlib import Path


class O2ReconError(Exception):
    """Base class: the CLI prints these as one readable line, never a traceback."""


class ScanError(O2ReconError):
    """A scan file is missing, unreadable or inconsistent."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ModelError(O2ReconError):
    """A model folder given by the user is missing, incomplete or broken."""


class CheckpointError(O2ReconError):
    """A checkpoint is not one o2recon wrote, or belongs to other views than the ones beside it."""


class WorkFolderError(O2ReconError):
    """A work folder cannot be written: another process holds it, or a sub-folder leads out of it."""


class ConfigError(O2ReconError):
    """A setting or a combination of arguments makes no sense."""


class StorageError(O2ReconError):
    """The file system refused a read or a write (read-only, full, no permission): one line naming
    the file, which the CLI makes of any `OSError` that reaches it. Files already written stay as
    they were: every write goes to a temporary file first (`fileio.atomic_path`)."""

    #: What to do about the commonest refusals, by errno.
    ADVICE = {
        errno.EROFS: "the file system is read-only; give a folder on a writable disk",
        errno.EACCES: "permission denied; give a folder you may write to, or change its permissions",
        errno.EPERM: "operation not permitted; give a folder you may write to",
        errno.ENOSPC: "no space left on the device; free some space and run the command again "
                      "(with --resume where it has one: the files written so far are intact)",
        errno.EDQUOT: "disk quota exceeded; free some space and run the command again",
    }

    @classmethod
    def from_os_error(cls, exc: OSError) -> "StorageError":
        """The error for `exc`, naming its file (the destination, for an atomic write's temporary)."""
        from o2recon_core.fileio import destination_of

        problem = cls.ADVICE.get(exc.errno) or exc.strerror or str(exc) or type(exc).__name__
        if exc.filename is None:
            return cls(f"{problem} ({type(exc).__name__})")
        path = destination_of(os.fsdecode(exc.filename))
        if exc.filename2 is not None:
            return cls(f"{path} -> {destination_of(os.fsdecode(exc.filename2))}: {problem}")
        return cls(f"{path}: {problem}")
