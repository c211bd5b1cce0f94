"""Errors gsffs raises on bad input. Imports nothing from gsffs, so every layer can use it."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad user input: a file, a line or an image that cannot be used as given.

    The message always names where the problem is (file, line, image) and what it is.
    """

    def __init__(self, problem: str, path: str | Path | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = str(path)
            if line is not None:
                where += f", line {line}"
            where += ": "
        super().__init__(where + problem)
        self.path = None if path is None else Path(path)
        self.line = line
        self.problem = problem
