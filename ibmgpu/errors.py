"""Exceptions raised by ibmgpu. Every message names the offending input and, where there is one, the fix."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad input from the user (an argument, an option, a file's content): the message names it and the fix.

    The CLI reports these (and their subclasses) as one line with exit status 2; any other exception is an
    internal error, reported as such.
    """


class SceneFormatError(InputError):
    """A scene file or folder cannot be read: names the file and, for text formats, the 1-based line."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = None if path is None else Path(path)
        self.line = line


class BackendUnavailableError(RuntimeError):
    """The requested backend or device does not exist or cannot start on this machine."""


class MemoryBudgetError(MemoryError):
    """A large allocation was refused because its estimate exceeds the memory budget."""
