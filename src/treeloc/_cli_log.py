"""Logging of the command line: the ``treeloc.*`` logger hierarchy, configured at the edge.

The package only calls ``logging.getLogger(__name__)``; this module (used by the CLI alone)
gives those loggers one stderr handler and a level from the command line:

- ``-q``: errors only (and errors are one line each, written by :mod:`treeloc._cli_errors`);
- default: warnings, among them GDAL's (pyogrio's) and Python's ``warnings``, one line each;
- ``-v``: the stages of a command (INFO); ``-vv`` or ``--debug``: their details (DEBUG),
  ``--debug`` with the time since start and the logger's name on each line.

Light on purpose (``treeloc --help`` imports it): the standard library and typer.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from typing import Annotated, Any

import typer

#: the package's logger: every module logs under it (``treeloc.app``, ``treeloc.pipeline``, ...)
ROOT = "treeloc"
#: where GDAL's warnings (as pyogrio raises them, Python ``RuntimeWarning``) are logged
GDAL_LOGGER = "treeloc.gdal"
#: where other Python warnings are logged
WARNINGS_LOGGER = "treeloc.warnings"
#: third-party loggers that GDAL messages arrive on; they get the same handler
FOREIGN_LOGGERS = ("pyogrio",)
#: modules whose Python warnings are GDAL's
_GDAL_MODULES = ("pyogrio", "osgeo")


@dataclass
class LogState:
    """What the command line asked for; the level follows from it."""

    verbose: int = 0
    quiet: bool = False
    debug: bool = False

    @property
    def level(self) -> int:
        if self.quiet:
            return logging.ERROR
        if self.debug or self.verbose >= 2:
            return logging.DEBUG
        return logging.INFO if self.verbose == 1 else logging.WARNING


state = LogState()


class _StderrHandler(logging.Handler):
    """Writes to the ``sys.stderr`` of the moment (a progress bar's redirect, a test's capture)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
            sys.stderr.flush()
        except Exception:  # pragma: no cover - logging must never fail a command
            self.handleError(record)


class _Formatter(logging.Formatter):
    """``treeloc: message`` (INFO), ``treeloc: warning: message``, ``treeloc: debug: ...``;
    one line each unless ``--debug``."""

    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        if record.exc_info and state.debug:
            text += "\n" + self.formatException(record.exc_info)
        elif record.exc_info:
            text += f" ({record.exc_info[1]!r})"
        if not state.debug:
            text = " ".join(part.strip() for part in text.splitlines() if part.strip())
        kind = "" if record.levelno == logging.INFO else f"{record.levelname.lower()}: "
        where = ""
        if state.debug:
            where = f"[{record.created - _wall_start:7.2f} s {record.name}] "
        return f"treeloc: {kind}{where}{text}"


_wall_start = time.time()
_handler: logging.Handler | None = None


def install() -> None:
    """Give the treeloc (and GDAL's) loggers the stderr handler, once per process."""
    global _handler
    if _handler is None:
        _handler = _StderrHandler()
        _handler.setFormatter(_Formatter())
    for name in (ROOT, *FOREIGN_LOGGERS):
        logger = logging.getLogger(name)
        if _handler not in logger.handlers:
            logger.addHandler(_handler)
        logger.propagate = False  # the CLI's handler only: no double lines via the root logger
    apply()


def apply() -> None:
    """Set the loggers' levels from :data:`state`."""
    level = state.level
    logging.getLogger(ROOT).setLevel(level)
    # pyogrio logs routine notes ("Created 12 records") at INFO: those are details here
    foreign = level if level <= logging.DEBUG else max(level, logging.WARNING)
    for name in FOREIGN_LOGGERS:
        logging.getLogger(name).setLevel(foreign)


def configure(verbose: int = 0, debug: bool = False, quiet: bool = False) -> None:
    """Start a command's logging afresh (the root options); command options refine it."""
    global _wall_start
    state.verbose, state.debug, state.quiet = verbose, debug, quiet
    _wall_start = time.time()
    install()


def more_verbose(count: int) -> int:
    """``-v`` of a command (adds to the root's)."""
    if count:
        state.verbose += count
        apply()
    return count


def set_quiet(quiet: bool) -> bool:
    """``-q`` of a command."""
    if quiet:
        state.quiet = True
        apply()
    return quiet


def set_debug(debug: bool) -> bool:
    """``--debug`` of a command."""
    if debug:
        state.debug = True
        apply()
    return debug


def show_warning(
    message: Any, category: type[Warning], filename: str, lineno: int, *_a: Any, **_k: Any
) -> None:
    """``warnings.showwarning`` of the CLI: a warning is a log record (GDAL's on
    ``treeloc.gdal``), so ``-q`` silences it and ``--debug`` says where it came from."""
    gdal = any(m in filename for m in _GDAL_MODULES)
    logger = logging.getLogger(GDAL_LOGGER if gdal else WARNINGS_LOGGER)
    if state.debug:
        logger.warning("%s: %s (%s:%d)", category.__name__, message, filename, lineno)
    else:
        logger.warning("%s: %s", category.__name__, message)


VERBOSE_HELP = "Say what each stage does (-vv: and its details), on stderr."
DEBUG_HELP = (
    "Log every detail with times, and show the full traceback of an internal error "
    "(also: TREELOC_DEBUG=1)."
)
QUIET_HELP = "Errors only: no progress bars, summaries or warnings."

# Every command's logging options (its function ignores them: their callbacks set the level).
VerboseOpt = Annotated[
    int, typer.Option("--verbose", "-v", count=True, callback=more_verbose, help=VERBOSE_HELP)
]
DebugOpt = Annotated[bool, typer.Option("--debug", callback=set_debug, help=DEBUG_HELP)]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", callback=set_quiet, help=QUIET_HELP)]
