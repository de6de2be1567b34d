"""Errors the user can act on: each names the file or setting that is wrong."""

from __future__ import annotations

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
