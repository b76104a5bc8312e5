"""The ``treeloc`` console command's first module: for ``treeloc map`` it starts decoding the
survey's LAZ before anything heavy is imported (typer and the command line build ~0.15 s of
modules), then runs :func:`treeloc.cli.main`.

The survey is guessed from the arguments with no parser: the command line's own parsing
decides. A guess that is wrong costs only a child stopped at the end (a child the reader does
not adopt is stopped, see :func:`treeloc.io._laz_child.prelaunched`); where nothing can be
guessed (another command, an option this module does not know) nothing is started early and
``treeloc map`` starts its child itself, as it does when called as a function.

When the command is done the process ends at once (:func:`exit_at_once`): the interpreter's
own finalization frees every module and object one by one, ~0.05 s after the last output of a
``treeloc map``, for nothing.
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import os
import sys
import threading

#: the options of ``treeloc map`` that take a value (a test keeps these in step with the CLI)
MAP_VALUE_OPTIONS = frozenset(
    {
        "-o",
        "--output",
        "-t",
        "--trajectory",
        "--config",
        "--set",
        "--crs",
        "--sensor-side",
        "--scan-topic",
        "--odom-topic",
        "--extrinsic",
    }
)
#: the options before the command (flags; ``-v`` may repeat, as ``-vv``)
ROOT_FLAGS = frozenset({"-v", "--verbose", "--debug", "-q", "--quiet"})


def map_survey(args: list[str]) -> tuple[str, str | None] | None:
    """``(survey, trajectory)`` of a ``treeloc map`` command line, or None if it is not one (or
    asks for help, or its survey cannot be told apart)."""
    i = 0
    while i < len(args) and (args[i] in ROOT_FLAGS or _short_flags(args[i])):
        i += 1
    if i >= len(args) or args[i] != "map":
        return None
    positional: list[str] = []
    trajectory: str | None = None
    rest = args[i + 1 :]
    j = 0
    while j < len(rest):
        a = rest[j]
        if a == "--":
            positional.extend(rest[j + 1 :])
            break
        if a in ("--help", "-h", "--version"):
            return None
        name, eq, value = a.partition("=")
        if a.startswith("--") and eq:
            if name == "--trajectory":
                trajectory = value
            j += 1
        elif a in MAP_VALUE_OPTIONS:
            if j + 1 >= len(rest):
                return None
            if a in ("-t", "--trajectory"):
                trajectory = rest[j + 1]
            j += 2
        elif a.startswith("-t") and not a.startswith("--"):
            trajectory = a[2:]  # -tFILE
            j += 1
        elif a.startswith("-") and a != "-":
            j += 1  # a flag, or a short option with its value attached (-oFILE)
        else:
            positional.append(a)
            j += 1
    return (positional[0], trajectory) if len(positional) == 1 else None


def _short_flags(arg: str) -> bool:
    """``-vv``, ``-qv``: short root flags run together."""
    return len(arg) > 2 and arg[0] == "-" and arg[1] != "-" and set(arg[1:]) <= {"v", "q"}


#: glibc ``mallopt`` settings of a command: freed memory is kept for the next allocation (a
#: page the kernel hands out anew costs a fault, 1-5 us on a virtual machine, and a map's
#: passes allocate ~10^5 of them), in one arena (the pass threads' own arenas fault in 4 KiB
#: pages), arrays up to 32 MiB (glibc's limit) from the heap, not mapped afresh each time
MALLOC_OPTIONS = {
    "M_TRIM_THRESHOLD": (-1, 1 << 30),
    "M_MMAP_THRESHOLD": (-3, 32 << 20),
    "M_ARENA_MAX": (-8, 1),
}


def tune_malloc() -> bool:
    """Apply :data:`MALLOC_OPTIONS` where the C library is glibc (elsewhere nothing); whether
    all were taken. Memory a command frees stays in the process: its peak, not more."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl)
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in MALLOC_OPTIONS.values())


def exit_at_once(code: int) -> int:
    """End the process with ``code`` now, as a finished command: the exit handlers run (files
    flushed, temporary folders removed, children stopped) and the standard streams are
    flushed, but the interpreter does not tear its modules down. Where a thread that the
    interpreter would wait for is still running, nothing is cut short: ``code`` is returned
    for the ordinary exit."""
    main_thread = threading.main_thread()
    if any(t is not main_thread and not t.daemon and t.is_alive() for t in threading.enumerate()):
        return code
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can be said
            pass
    os._exit(code)


def main() -> int:
    """The console command (``treeloc``): its exit status (the process ends at once)."""
    tune_malloc()
    guess = map_survey(sys.argv[1:])
    if guess is None:
        from treeloc.cli import main as cli_main

        return exit_at_once(cli_main())
    from treeloc.io._laz_child import points_file, prelaunched

    # A map makes little cyclic garbage (~1,800 objects on the full map survey): the automatic
    # collections only traverse the ~10^5 objects its imports make, again and again (~0.05 s,
    # in the import phase). Off for the command (the process ends after it).
    gc.disable()
    with prelaunched(*guess):
        points = points_file(*guess)
        if points.suffix.lower() in (".las", ".laz") and points.is_file():  # laspy reads it
            # after the decoding started: laspy imports numpy
            from treeloc._imports import import_without_pyproj

            with contextlib.suppress(ImportError):  # the reader says what is missing
                import_without_pyproj("laspy")
        from treeloc.cli import main as cli_main

        code = cli_main()
    return exit_at_once(code)
