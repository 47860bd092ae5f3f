"""User-facing errors: one line naming the file and what is wrong (the CLI exits 2, no traceback)."""

from __future__ import annotations

from pathlib import Path


class SparkError(Exception):
    """An error caused by the user's input, printed as `path: message`."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else str(path)
        self.message = message
        super().__init__(f"{self.path}: {message}" if self.path else message)
