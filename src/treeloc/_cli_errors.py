"""How the command line fails: one line on stderr and an exit status, never a traceback.

- usage errors (unknown command or option, a bad value): ``treeloc: error: --mode: 'bogus' is
  not one of online, offline``, exit 2;
- bad input (:class:`treeloc.errors.TreelocError`): ``treeloc: error: FILE: problem``, exit 2;
- Ctrl-C: ``treeloc: interrupted, nothing written``, exit 130 (SIGTERM: 143);
- anything else: ``treeloc: error: internal error: ...``, exit 1, unless ``--debug`` or
  ``TREELOC_DEBUG=1`` asks for the traceback.

Light on purpose (``treeloc --help`` imports it): typer, the standard library, treeloc.errors.
"""

from __future__ import annotations

import errno
import os
import re
import signal
import sys
import threading
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import typer

try:  # typer >= 0.22 vendors click
    from typer import _click as click
except ImportError:  # pragma: no cover
    import click  # type: ignore[no-redef]

from treeloc import _cli_log
from treeloc.errors import TreelocError

#: environment variables that ask for tracebacks of internal errors
DEBUG_ENV = ("TREELOC_DEBUG", "TRELOC_DEBUG")
#: longest error line printed for an internal error's message
MAX_MESSAGE_CHARS = 300


class Interrupted(BaseException):
    """Raised by the SIGINT/SIGTERM handler (a BaseException, so no ``except Exception``
    swallows it); the atomic writers' clean-up runs as it unwinds."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


@dataclass
class Status:
    """The exit status a command run ends with."""

    code: int = 0


def _raise_interrupted(signum: int, _frame: object) -> None:
    raise Interrupted(signum)


def _line(text: str) -> None:
    one = " ".join(part.strip() for part in str(text).splitlines() if part.strip())
    sys.stderr.write(f"treeloc: {one}\n")
    sys.stderr.flush()


def debug_requested(args: Sequence[str]) -> bool:
    """``--debug`` among the root options, or a debug environment variable set."""
    if any(os.environ.get(v, "") not in ("", "0") for v in DEBUG_ENV):
        return True
    for a in args:
        if a == "--debug":
            return True
        if not a.startswith("-"):  # the command: its options are its own
            return False
    return False


def _value_given(args: Sequence[str], opts: Sequence[str]) -> str | None:
    """The value the user gave an option, from the command line."""
    for k, a in enumerate(args):
        for o in opts:
            if a == o and k + 1 < len(args):
                return args[k + 1]
            if a.startswith(o + "="):
                return a[len(o) + 1 :]
    return None


def _hint(param: Any) -> str:
    if param is None:
        return "value"
    opts = [o for o in getattr(param, "opts", []) if o.startswith("--")] or list(
        getattr(param, "opts", [])
    )
    if getattr(param, "param_type_name", "") == "argument" or not opts:
        return str(getattr(param, "metavar", None) or param.name).upper()
    return opts[0]


def usage_message(exc: Any, args: Sequence[str]) -> str:
    """One line for a click usage error, without click's boxes and capitals."""
    where = exc.ctx.command_path if getattr(exc, "ctx", None) is not None else "treeloc"
    see = f" (see `{where} --help`)"
    if isinstance(exc, click.exceptions.NoSuchOption):
        msg = f"no such option: {exc.option_name}"
        if exc.possibilities:
            msg += f"; did you mean {' or '.join(sorted(exc.possibilities))}?"
        return msg + see
    if isinstance(exc, click.exceptions.MissingParameter):
        kind = exc.param_type or getattr(exc.param, "param_type_name", "parameter")
        return f"missing {kind} {_hint(exc.param)}{see}"
    if isinstance(exc, click.exceptions.BadParameter):
        hint = _hint(exc.param)
        text = re.sub(r"^Value error, ", "", str(exc.message)).rstrip(".")
        value = _value_given(args, getattr(exc.param, "opts", []) or [])
        choices = re.search(r"is not one of (.*)$", text)
        if choices:
            names = [c.strip().strip("'\"") for c in choices.group(1).split(",")]
            shown = repr(value) if value is not None else text.split(" is not")[0]
            return f"{hint}: {shown} is not one of {', '.join(names)}"
        shown = repr(value) if value is not None else "the value"
        if "valid integer" in text:
            return f"{hint}: {shown} is not an integer"
        if "valid number" in text:
            return f"{hint}: {shown} is not a number"
        bound = re.match(r"Input should be (greater|less) than( or equal to)? (\S+)", text)
        if bound:
            op = (">" if bound.group(1) == "greater" else "<") + ("=" if bound.group(2) else "")
            got = f", not {value}" if value is not None else ""
            return f"{hint}: must be {op} {bound.group(3)}{got}"
        text = text[:1].lower() + text[1:]
        return f"{hint}: {shown}: {text}" if value is not None else f"{hint}: {text}"
    text = str(exc.format_message()).rstrip(".")
    m = re.match(r"No such command '([^']*)'", text)
    if m:
        suggestion = re.search(r"Did you mean '([^']*)'\?", text)
        msg = f"no such command: {m.group(1)}"
        if suggestion:
            msg += f"; did you mean {suggestion.group(1)}?"
        return msg + see
    return text[:1].lower() + text[1:] + see


def _interrupted_line(signum: int) -> str:
    from treeloc.io.atomic import committed

    what = "interrupted" if signum == signal.SIGINT else "terminated"
    if committed:
        return f"{what} after writing {committed[-1]}"
    return f"{what}, nothing written"


@contextmanager
def _signals_raise() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {s: signal.signal(s, _raise_interrupted) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)


@contextmanager
def guard(args: Sequence[str]) -> Iterator[Status]:
    """Run the body (a command); turn every way it can fail into one line and a status."""
    from treeloc.io.atomic import committed

    committed.clear()  # what this run writes (the "interrupted" line names it)
    status = Status()
    _cli_log.configure(debug=debug_requested(args))  # the root options refine it as parsed
    showwarning = warnings.showwarning
    warnings.showwarning = _cli_log.show_warning  # warnings are log records: -q silences them
    try:
        with _signals_raise():
            yield status
    except Interrupted as exc:
        _line(_interrupted_line(exc.signum))
        status.code = 128 + exc.signum
    except typer.Abort:  # EOF at an interactive prompt
        _line(_interrupted_line(signal.SIGINT))
        status.code = 130
    except click.exceptions.NoArgsIsHelpError as exc:  # the help has been printed
        status.code = exc.exit_code
    except click.exceptions.UsageError as exc:
        _line(f"error: {usage_message(exc, args)}")
        status.code = 2
    except click.exceptions.ClickException as exc:
        _line(f"error: {exc.format_message()}")
        status.code = exc.exit_code
    except TreelocError as exc:
        _line(f"error: {exc}")
        status.code = 2
    except BrokenPipeError:  # the reader of stdout went away (e.g. `| head`)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        status.code = 128 + signal.SIGPIPE
    except MemoryError:
        if _cli_log.state.debug:
            raise
        _line("error: out of memory (is an input far larger than expected?)")
        status.code = 1
    except OSError as exc:
        if _cli_log.state.debug:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        _line(f"error: {where}{exc.strerror or exc}")
        user_fixable = {
            errno.ENOENT,
            errno.EACCES,
            errno.EPERM,
            errno.EISDIR,
            errno.ENOTDIR,
            errno.EROFS,
        }
        status.code = 2 if exc.filename and exc.errno in user_fixable else 1
    except Exception as exc:
        if _cli_log.state.debug:
            raise
        text = " ".join(str(exc).split())[:MAX_MESSAGE_CHARS]
        _line(
            f"error: internal error: {type(exc).__name__}: {text} (rerun with --debug for the "
            "traceback)"
        )
        status.code = 1
    finally:
        warnings.showwarning = showwarning
