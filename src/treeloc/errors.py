"""A small exception hierarchy; the CLI turns these into one-line errors."""

from __future__ import annotations

from pathlib import Path


class TreelocError(Exception):
    """Base class of every error treeloc raises on purpose."""


class InputError(TreelocError):
    """Bad input: names the file and the problem.

    Parameters
    ----------
    path : the offending file (or folder).
    problem : what is wrong, one line.
    """

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class OutputExistsError(TreelocError):
    """Refusing to overwrite an existing output without ``--overwrite``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path}: already exists (use --overwrite to replace it)")


class MissingExtraError(TreelocError):
    """An optional part is not installed: names the extra that brings it."""

    def __init__(self, what: str, extra: str) -> None:
        self.extra = extra
        super().__init__(f"{what} needs the '{extra}' extra: pip install 'treeloc[{extra}]'")
