"""The one atomic writer: outputs appear whole or not at all, and nothing else is clobbered.

Every file treeloc writes goes through this module:

- :func:`check_output` / :func:`resolve_output` check an output path before any work starts
  (an existing file without ``--overwrite``, a folder, a parent that is a file or missing, a
  folder where no file can be created, a dangling symbolic link, a device) and say what the
  file actually written is: symbolic links are resolved, so writing through a link replaces
  the file it points to and leaves the link alone. A device, pipe or socket is never replaced.
- :func:`atomic_path` (one file) and :func:`atomic_paths` (several files, all or none) yield
  hidden temporary names beside the targets and rename them onto the targets only when every
  one is complete, so a failure, Ctrl-C or a kill never leaves half a file.
- :func:`open_output` is the text writer of CSV outputs; it also accepts ``-`` (stdout) and a
  character device or named pipe (``/dev/null``, a FIFO), written through, never replaced.
- :func:`atomic_dir` builds a whole output folder (a simulated survey) in a hidden sibling
  folder and renames it into place.

Temporary names are ``.NAME.part-PID-XXXX.SUFFIX`` (files; SQLite adds ``-journal``/``-wal``)
and ``.NAME.part-PID-XXXX`` (folders). A killed run leaves them behind; the next run writing
the same target removes those whose process is gone (:func:`remove_stale_parts`).

Fault tests use named kill points (:func:`kill_point`): with ``TREELOC_KILL_AT=NAME`` (or
``NAME:N`` for its N-th pass, or several separated by commas) in the environment, the process
SIGKILLs itself when it reaches that point (``NAME=INT``: sends itself SIGINT there instead, a
Ctrl-C at a known point). Other modules add their own points by calling
:func:`kill_point` with a new name.
"""

from __future__ import annotations

import io
import os
import re
import shutil
import signal
import stat
import sys
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from treeloc.errors import InputError, OutputExistsError

#: marker in every temporary name (see :func:`remove_stale_parts`)
PART_MARKER = ".part-"
#: marker of a folder moved aside while a new one is renamed into its place
OLD_MARKER = ".old-"
#: the output name that means standard output (CSV outputs only)
STDOUT = "-"
#: environment variable naming the kill points of a fault test (see :func:`kill_point`)
KILL_ENV = "TREELOC_KILL_AT"

#: kill points this module defines, in the order a write passes them
KILL_POINTS = (
    "before_temp_write",  # the temporary name is reserved, nothing written yet
    "after_temp_write",  # a temporary file is complete, not yet renamed
    "before_rename",  # every temporary file of the write is complete and synced
    "between_renames",  # one output of several renamed into place, the next not yet
    "after_rename",  # the output is in place; leftovers not yet cleaned
    "dir_before_swap",  # a folder built completely beside its target
    "dir_between_renames",  # the old folder moved aside, the new one not yet in place
    "dir_after_swap",  # the new folder in place, the old one not yet removed
)

_kill_counts: dict[str, int] = {}
#: outputs this process has put in place (the CLI's "interrupted" message uses it)
committed: list[Path] = []


def kill_point(name: str) -> None:
    """SIGKILL this process here if ``TREELOC_KILL_AT`` names this point (fault tests only).

    ``TREELOC_KILL_AT`` holds ``NAME`` or ``NAME:N`` (die at the N-th pass of the point,
    counting from 1), or several such entries separated by commas; ``=INT`` after an entry
    sends SIGINT (an interrupt the process unwinds from) instead of SIGKILL. Without the
    variable this is a dictionary look-up and nothing else.
    """
    spec = os.environ.get(KILL_ENV)
    if not spec:
        return
    count = _kill_counts[name] = _kill_counts.get(name, 0) + 1
    for entry in spec.split(","):
        where, _, how = entry.strip().partition("=")
        point, _, nth = where.partition(":")
        if point == name and (not nth or int(nth) == count):
            sys.stdout.flush()
            sys.stderr.flush()
            os.kill(os.getpid(), signal.SIGINT if how == "INT" else signal.SIGKILL)


def is_stdout(target: str | Path) -> bool:
    """Whether an output argument means standard output (``-``)."""
    return str(target) == STDOUT


@dataclass(frozen=True)
class Output:
    """A checked output.

    Attributes
    ----------
    given : the path as the user gave it (``-`` for stdout).
    path : the regular file to create or replace (symbolic links resolved), or the device or
        pipe written through; None for stdout.
    stream : True when the output is written through (stdout, a character device, a named
        pipe) rather than replaced atomically; such outputs get no ``FILE.run.json``.
    """

    given: Path
    path: Path | None
    stream: bool


def _kind(mode: int) -> str:
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISFIFO(mode):
        return "a named pipe"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _check_parent(given: Path, parent: Path) -> None:
    """The folder an output goes into exists, is a folder, and accepts new files."""
    if not parent.is_dir():
        ancestor = parent
        while not ancestor.exists() and ancestor != ancestor.parent:
            ancestor = ancestor.parent
        if ancestor.exists() and not ancestor.is_dir():
            raise InputError(given, f"cannot be created: {ancestor} is a file, not a folder")
        raise InputError(parent, "output folder does not exist")
    # Try it: permissions, read-only file systems and ACLs all show up here, before the work.
    prefix, suffix = _temp_affixes(given.name)
    with _deferred_interrupts():  # a Ctrl-C here must not leave the probe behind
        try:
            fd, probe = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=parent)
        except OSError as exc:
            raise InputError(
                parent, f"cannot create files in this folder ({exc.strerror})"
            ) from None
        os.close(fd)
        os.unlink(probe)


def resolve_output(target: str | Path, overwrite: bool = False, stream: bool = False) -> Output:
    """Check an output path before any work; return what will actually be written.

    Parameters
    ----------
    target : the output path as given (``-`` means stdout).
    overwrite : whether an existing regular file may be replaced.
    stream : whether the output may be written through to stdout, a character device or a
        named pipe (CSV outputs); otherwise those are refused.

    Raises
    ------
    InputError
        ``-`` or a device for an output that cannot be streamed; a folder; a dangling
        symbolic link; a missing or unwritable output folder; a parent that is a file.
    OutputExistsError
        The target (or the file a link points to) exists and ``overwrite`` is False.
    """
    if is_stdout(target):
        if not stream:
            raise InputError(STDOUT, "this output cannot be written to stdout; give a file name")
        return Output(Path(STDOUT), None, True)
    given = Path(target)
    if given.is_symlink() and not given.exists():
        raise InputError(given, f"is a symbolic link to {os.readlink(given)}, which does not exist")
    if _names_descriptor(given):
        # /dev/stdout, /dev/fd/N, /proc/self/fd/N: the user means the open descriptor, never
        # the file (or pipe) behind it, which must not be replaced.
        if not stream:
            raise InputError(
                given, "names an open file descriptor (like stdout); this output needs a file name"
            )
        return Output(given, given, True)
    real = Path(os.path.realpath(given))
    try:
        st = real.stat()
    except (FileNotFoundError, NotADirectoryError):  # a parent that is a file: said below
        st = None
    except OSError as exc:
        raise InputError(given, f"cannot be checked ({exc.strerror})") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise InputError(given, "is a folder, not a file")
        if not stat.S_ISREG(st.st_mode):
            kind = _kind(st.st_mode)
            if stream and (stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode)):
                return Output(given, real, True)
            raise InputError(given, f"is {kind}, not a regular file; treeloc never replaces one")
        if not overwrite:
            raise OutputExistsError(given)
    _check_parent(given, real.parent)
    return Output(given, real, False)


_DESCRIPTOR = re.compile(r"^/(proc/[^/]+/fd/\d+|dev/fd/\d+|dev/std(in|out|err))$")


def _names_descriptor(path: Path) -> bool:
    """Whether ``path`` or a link on its way is a file-descriptor name (``/dev/stdout``...)."""
    p = Path(os.path.abspath(path))
    for _ in range(40):  # the kernel's own limit on link chains
        if _DESCRIPTOR.match(str(p)):
            return True
        if not p.is_symlink():
            return False
        p = Path(os.path.abspath(p.parent / os.readlink(p)))
    return False


def check_output(target: str | Path, overwrite: bool, stream: bool = False) -> None:
    """:func:`resolve_output` for its checks only: call it before any long work."""
    resolve_output(target, overwrite, stream)


def check_not_input(outputs: Sequence[str | Path], inputs: Sequence[str | Path]) -> None:
    """No output is one of the files the command reads (``--overwrite`` would replace a survey
    or a map with the command's result): an :class:`InputError` naming it, before any work."""
    real = {os.path.realpath(p) for p in inputs if Path(p).is_file()}
    for o in outputs:
        if not is_stdout(o) and os.path.realpath(o) in real:
            raise InputError(o, "is an input of this command; choose another output")


def _temp_affixes(name: str, marker: str = PART_MARKER) -> tuple[str, str]:
    """(prefix, suffix) of this process's temporary names for an output called ``name``."""
    p = Path(name)
    stem, suffix = (p.stem, p.suffix) if p.stem else (name, "")
    return f".{stem}{marker}{os.getpid()}-", suffix


def _stale_pattern(name: str, marker: str = PART_MARKER) -> re.Pattern[str]:
    p = Path(name)
    stem, suffix = (p.stem, p.suffix) if p.stem else (name, "")
    return re.compile(
        rf"^\.{re.escape(stem)}{re.escape(marker)}(\d+)-[A-Za-z0-9_]+{re.escape(suffix)}"
        r"(-journal|-wal|-shm)?$"
    )


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def remove_stale_parts(target: str | Path) -> list[Path]:
    """Remove temporary files and folders that killed runs left beside ``target``.

    Only leftovers of processes that no longer exist are removed (a concurrent run writing the
    same target keeps its own). A folder moved aside by an interrupted folder swap
    (``.NAME.old-PID-XXXX``) is put back if ``target`` is missing, else removed.

    Returns
    -------
    The paths removed or restored.
    """
    target = Path(os.path.realpath(target))
    parent = target.parent
    part, old = _stale_pattern(target.name), _stale_pattern(target.name, OLD_MARKER)
    try:
        entries = list(parent.iterdir())
    except OSError:
        return []
    done = []
    for e in sorted(entries):
        m = part.match(e.name)
        if m and not _alive(int(m.group(1))):
            _remove(e)
            done.append(e)
    for e in sorted(entries):
        m = old.match(e.name)
        if m and not _alive(int(m.group(1))):
            if not target.exists() and e.is_dir():
                os.rename(e, target)
            else:
                _remove(e)
            done.append(e)
    return done


def _new_file_mode(target: Path) -> int:
    """Mode for a new output: that of the file it replaces, else 0o666 minus the umask."""
    try:
        return stat.S_IMODE(target.stat().st_mode)
    except OSError:
        return 0o666 & ~_umask()


def _fsync(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def _deferred_interrupts() -> Iterator[None]:
    """Hold SIGINT/SIGTERM back while renames run, so several outputs land together.

    A signal arriving meanwhile is recorded and re-raised once the block ends (Python runs
    signal handlers in the main thread only; elsewhere this does nothing).
    """
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []

    def hold(signum: int, _frame: object) -> None:
        pending.append(signum)

    saved = {s: signal.signal(s, hold) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)
        for signum in pending:
            signal.raise_signal(signum)


def _leftovers(tmp: Path) -> tuple[Path, ...]:
    return (tmp, *(tmp.with_name(tmp.name + s) for s in ("-journal", "-wal", "-shm")))


def _reserve(out: Output) -> Path:
    """A fresh temporary name beside ``out.path`` (not created: writers like GDAL's refuse
    existing files), after removing stale leftovers of killed runs."""
    assert out.path is not None
    remove_stale_parts(out.path)
    prefix, suffix = _temp_affixes(out.path.name)
    try:
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=out.path.parent)
    except OSError as exc:
        raise InputError(
            out.path.parent, f"cannot create files in this folder ({exc.strerror})"
        ) from None
    os.close(fd)
    os.unlink(name)
    return Path(name)


@contextmanager
def atomic_paths(targets: list[Path], overwrite: bool = False) -> Iterator[list[Path]]:
    """Temporary paths for several outputs written together: all appear, or none.

    Every target is checked before anything is written (:func:`resolve_output`; streams are
    refused here: write those with :func:`open_output`); the renames happen only after every
    temporary file is complete, with Ctrl-C held back until the last one is done. Leftovers are
    removed on failure.
    """
    outs = [resolve_output(t, overwrite) for t in targets]
    real = [o.path for o in outs]
    if len(set(real)) != len(real):
        raise InputError(targets[0], "the same file is named for two outputs")
    tmps: list[Path] = []
    try:
        with _deferred_interrupts():  # every reserved name is in ``tmps`` before a Ctrl-C lands
            for o in outs:
                tmps.append(_reserve(o))
        kill_point("before_temp_write")
        try:
            yield tmps
            missing = [t for t in tmps if not t.exists()]
            if missing:
                raise FileNotFoundError(f"output not written: {missing[0]}")
            for o, t in zip(outs, tmps, strict=True):
                kill_point("after_temp_write")
                os.chmod(t, _new_file_mode(o.path))  # type: ignore[arg-type]
                _fsync(t)
        except OSError as exc:  # a full disk, say: name the output, not our temporary name
            named = {str(t): o.given for o, t in zip(outs, tmps, strict=False)}
            if exc.filename is not None and str(exc.filename) in named:
                raise OSError(exc.errno, exc.strerror, str(named[str(exc.filename)])) from None
            raise
        kill_point("before_rename")
        with _deferred_interrupts():
            for k, (o, t) in enumerate(zip(outs, tmps, strict=True)):
                if k:
                    kill_point("between_renames")
                os.replace(t, o.path)  # type: ignore[arg-type]
                committed.append(o.given)
            for parent in {o.path.parent for o in outs}:  # type: ignore[union-attr]
                _fsync(parent)
        kill_point("after_rename")
    finally:
        with _deferred_interrupts():
            for t in tmps:
                for leftover in _leftovers(t):
                    leftover.unlink(missing_ok=True)


@contextmanager
def atomic_path(target: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` on success only.

    ``target`` is checked first (:func:`resolve_output`): a symbolic link is written through
    (the file it points to is replaced), a device or folder is refused. The temporary path
    does not exist when yielded (writers that refuse existing files, such as GDAL's, can create
    it). Leftovers (the file, SQLite ``-journal``/``-wal``) are removed on failure.
    """
    with atomic_paths([Path(target)], overwrite) as (tmp,):
        yield tmp


@contextmanager
def open_output(
    target: str | Path, overwrite: bool = False, newline: str = ""
) -> Iterator[IO[str]]:
    """A text handle for one output, written whole or not at all.

    ``-`` is stdout; a character device or named pipe is written through (never replaced);
    anything else goes through :func:`atomic_path`. Streamed text is collected first and
    written in one go at the end, so a failure mid-way sends nothing.
    """
    out = resolve_output(target, overwrite, stream=True)
    if not out.stream:
        with (
            atomic_path(target, overwrite) as tmp,
            tmp.open("w", newline=newline, encoding="utf-8") as fh,
        ):
            yield fh
        return
    buf = io.StringIO(newline=newline)
    yield buf
    text = buf.getvalue()
    if out.path is None:
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        with out.path.open("w", newline="", encoding="utf-8") as fh:
            fh.write(text)
    committed.append(out.given)


def write_all(outputs: Sequence[tuple[str | Path, str | bytes]], overwrite: bool = False) -> None:
    """Several outputs of one command, each ``(target, content)``: all or none.

    Every target is checked before anything is written; the files are renamed into place
    together (:func:`atomic_paths`); an output to stdout (at most one) or through a device is
    written after them, so a failure sends nothing there either.
    """
    checked = [resolve_output(t, overwrite, stream=True) for t, _ in outputs]
    if sum(o.path is None for o in checked) > 1:
        raise InputError(STDOUT, "only one output can be written to stdout")
    files = [(o, data) for o, (_, data) in zip(checked, outputs, strict=True) if not o.stream]
    streams = [(o, data) for o, (_, data) in zip(checked, outputs, strict=True) if o.stream]
    if files:
        with atomic_paths([o.given for o, _ in files], overwrite) as tmps:
            for tmp, (_, data) in zip(tmps, files, strict=True):
                tmp.write_bytes(data.encode("utf-8") if isinstance(data, str) else data)
    for o, data in streams:
        text = data.decode("utf-8") if isinstance(data, bytes) else data
        if o.path is None:
            sys.stdout.write(text)
            sys.stdout.flush()
        else:
            with o.path.open("w", newline="", encoding="utf-8") as fh:
                fh.write(text)
        committed.append(o.given)


def write_bytes(target: str | Path, data: bytes, overwrite: bool = True) -> None:
    """Write ``data`` to ``target`` atomically."""
    with atomic_path(target, overwrite) as tmp:
        tmp.write_bytes(data)


def write_text(target: str | Path, text: str, overwrite: bool = True) -> None:
    """Write UTF-8 ``text`` to ``target`` atomically."""
    write_bytes(target, text.encode("utf-8"), overwrite)


def run_json_path(target: str | Path) -> Path:
    """Where the provenance of output ``FILE`` goes: ``FILE.run.json``."""
    target = Path(target)
    return target.with_name(target.name + ".run.json")


def with_run_json(target: str | Path, overwrite: bool = False) -> list[Path]:
    """An output and its ``FILE.run.json``, checked; just the output if it is streamed.

    Outputs written through (``-``, a device, a pipe) get no provenance file (there is no
    folder to put it in that the user chose).
    """
    if resolve_output(target, overwrite, stream=True).stream:
        return [Path(target)]
    outputs = [Path(target), run_json_path(target)]
    check_output(outputs[1], overwrite)
    return outputs


def check_output_dir(target: str | Path, overwrite: bool = False) -> Path:
    """Check a folder output (a simulated survey) before any work; return the real path.

    An existing non-empty folder needs ``overwrite`` (:func:`atomic_dir` then replaces the
    files it writes and keeps the others). A file, ``-`` or a dangling link is refused; so is a
    missing or unwritable parent folder.
    """
    if is_stdout(target):
        raise InputError(STDOUT, "a folder cannot be written to stdout; give a folder name")
    given = Path(target)
    if given.is_symlink() and not given.exists():
        raise InputError(given, f"is a symbolic link to {os.readlink(given)}, which does not exist")
    real = Path(os.path.realpath(given))
    remove_stale_parts(real)  # first: a folder a killed swap moved aside is put back
    if real.exists():
        if not real.is_dir():
            raise InputError(given, "exists and is not a folder")
        if any(real.iterdir()) and not overwrite:
            raise OutputExistsError(given)
    _check_parent(given, real.parent)
    return real


def _rename_exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); False if unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return rc == 0


def _link_missing(old: Path, new: Path, replaces: Sequence[str] = ()) -> None:
    """Give ``new`` every entry of ``old`` it lacks (recursively), as hard links, except the
    top-level entries matching a glob pattern of ``replaces``.

    Linking (not moving) means a kill at any moment leaves every file of ``old`` where it was;
    where links are impossible (another file system) the file is copied.
    """
    from fnmatch import fnmatch

    for e in old.iterdir():
        if any(fnmatch(e.name, pattern) for pattern in replaces):
            continue
        dst = new / e.name
        if e.is_dir() and not e.is_symlink():
            if not dst.exists():
                dst.mkdir()
                shutil.copystat(e, dst)
            if dst.is_dir() and not dst.is_symlink():
                _link_missing(e, dst)
        elif not dst.exists() and not dst.is_symlink():
            if e.is_symlink():
                os.symlink(os.readlink(e), dst)
                continue
            try:
                os.link(e, dst)
            except OSError:
                shutil.copy2(e, dst)


@contextmanager
def atomic_dir(
    target: str | Path, overwrite: bool = False, replaces: Sequence[str] = ()
) -> Iterator[Path]:
    """Build an output folder in a hidden sibling and rename it into place when complete.

    A kill leaves either the previous folder (untouched) or the new one, plus at most a hidden
    ``.NAME.part-PID-XXXX`` (or ``.NAME.old-PID-XXXX``) sibling that the next run writing
    ``target`` removes (or puts back, if the target is missing). An existing non-empty folder
    needs ``overwrite``: the files the new folder holds replace theirs, and every other entry of
    the old folder is kept (hard-linked into the new one before the swap), except top-level
    entries matching a glob pattern in ``replaces`` (what the writer owns in any variant). The swap
    itself is
    one atomic exchange on Linux, two renames elsewhere.
    """
    real = check_output_dir(target, overwrite)  # also clears what killed runs left
    prefix, suffix = _temp_affixes(real.name)
    mode = stat.S_IMODE(real.stat().st_mode) if real.is_dir() else 0o777 & ~_umask()
    with _deferred_interrupts():  # the folder is made and named before a Ctrl-C can land
        tmp = Path(tempfile.mkdtemp(prefix=prefix, suffix=suffix, dir=real.parent))
    try:
        yield tmp
        kill_point("dir_before_swap")
        os.chmod(tmp, mode)
        replacing = real.is_dir() and any(real.iterdir())
        if replacing:
            _link_missing(real, tmp, replaces)
        with _deferred_interrupts():
            if not replacing:
                if real.is_dir():
                    os.rmdir(real)
                os.rename(tmp, real)
            elif not _rename_exchange(tmp, real):  # then tmp holds the old folder
                aside_prefix, aside_suffix = _temp_affixes(real.name, OLD_MARKER)
                aside = Path(
                    tempfile.mkdtemp(prefix=aside_prefix, suffix=aside_suffix, dir=real.parent)
                )
                os.rename(real, aside)  # onto the empty folder just made
                kill_point("dir_between_renames")
                os.rename(tmp, real)
                tmp = aside
            committed.append(Path(target))
        kill_point("dir_after_swap")
    finally:
        with _deferred_interrupts():
            if tmp.exists():  # a failed build, or the replaced folder
                _remove(tmp)
            # files written inside a folder that never went into place were not outputs
            committed[:] = [p for p in committed if not Path(p).is_relative_to(tmp)]


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask
