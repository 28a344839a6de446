"""One domain error for everything a user can get wrong; the CLI turns it into a one-line message."""
from __future__ import annotations

from pathlib import Path

EXIT_USAGE = 2  # bad input, bad config, unreachable scheduler, disk full ...
EXIT_LOCKED = 3  # another live run holds the run directory


class PipelineError(Exception):
    """A failure the user can act on. `where` names the file, key or artifact at fault."""

    def __init__(self, message: str, where: str | Path | None = None, exit_code: int = EXIT_USAGE):
        self.where = _one_line(str(where)) if where is not None else None
        self.exit_code = exit_code
        message = _one_line(str(message))
        super().__init__(f"{self.where}: {message}" if self.where else message)


def _one_line(text: str) -> str:
    """User text (a --set value, a file name) may hold line breaks; the error stays one line."""
    return text.replace("\r", "\\r").replace("\n", "\\n")


class DatasetError(PipelineError):
    """Bad or unreadable dataset input (a frame file, poses.txt, dataset.toml ...)."""


class ConfigError(PipelineError):
    """Unknown or invalid configuration key or value."""
