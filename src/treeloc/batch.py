"""``treeloc batch``: many surveys on a Dask cluster (``dask.distributed``).

Each survey is one task that reads its own files and writes its own output (no large arrays go
through the scheduler: a task gets paths and returns a small summary). A local cluster of
worker processes is started by default (bound to the loopback interface only); ``--scheduler
tcp://host:port`` uses an existing cluster, whose workers must see the same file system.

Outputs (``OUTDIR`` is created if its parent exists): ``OUTDIR/<name>.gpkg`` (map),
``OUTDIR/<name>.csv`` (localise) or ``OUTDIR/<name>.changes.csv`` (update), ``<name>`` the
survey's folder name or file stem (``-2``, ``-3``, ... added to repeats), and
``OUTDIR/summary.csv`` with ``survey,status,seconds,trees,error`` (``status`` ``ok`` or
``error``). One bad survey fails alone, with its one-line error in the summary. ``batch update``
localises in parallel but applies the surveys to the map one at a time, in command-line order.
Exit status: 0 if every survey is ok, 1 if any failed, 2 if nothing ran.
"""

from __future__ import annotations

import csv
import io
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any, ClassVar

from treeloc.errors import InputError, TreelocError

log = logging.getLogger(__name__)

__all__ = ["BatchCommand", "BatchResult", "SurveyOutcome", "output_names", "run_batch"]


class BatchCommand(StrEnum):
    MAP = "map"
    LOCALISE = "localise"
    UPDATE = "update"


#: output suffix per command
SUFFIX = {
    BatchCommand.MAP: ".gpkg",
    BatchCommand.LOCALISE: ".csv",
    BatchCommand.UPDATE: ".changes.csv",
}


@dataclass(frozen=True)
class SurveyOutcome:
    """One row of ``summary.csv``."""

    survey: str
    status: str
    seconds: float
    trees: int
    error: str = ""
    output: str = ""


@dataclass(frozen=True)
class BatchResult:
    outcomes: list[SurveyOutcome]
    summary: Path
    seconds: float

    #: properties in the ``--json`` summary besides the fields
    JSON_EXTRA: ClassVar[tuple[str, ...]] = ("n_ok", "n_failed", "exit_code")

    @property
    def n_ok(self) -> int:
        return sum(o.status == "ok" for o in self.outcomes)

    @property
    def n_failed(self) -> int:
        return len(self.outcomes) - self.n_ok

    @property
    def exit_code(self) -> int:
        if not self.outcomes:
            return 2
        return 0 if all(o.status == "ok" for o in self.outcomes) else 1

    def __str__(self) -> str:
        ok = sum(o.status == "ok" for o in self.outcomes)
        return (
            f"{self.summary}: {ok} of {len(self.outcomes)} surveys ok in {self.seconds:.1f} s"
            + "".join(f"\n  {o.error}" for o in self.outcomes if o.status != "ok")
        )


def output_names(surveys: Sequence[Path]) -> list[str]:
    """``<name>`` of each survey: folder name or file stem, ``-2``, ``-3``, ... on repeats."""
    seen: dict[str, int] = {}
    names = []
    for s in surveys:
        p = Path(s)
        base = p.name if p.is_dir() or not p.suffix else p.stem
        base = base or "survey"
        seen[base] = seen.get(base, 0) + 1
        names.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return names


def _task(command: str, survey: str, output: str, options: dict[str, Any]) -> SurveyOutcome:
    """Run one survey (in a worker process). Never raises for a treeloc error: it is reported."""
    import treeloc.app as app
    from treeloc.io.survey import SurveySource

    t0 = time.perf_counter()
    try:
        source = SurveySource(Path(survey), **options.get("source", {}))
        if command == BatchCommand.MAP:
            res: Any = app.run_map(
                source,
                Path(output),
                overwrite=options["overwrite"],
                config=options.get("config"),
                overrides=options.get("overrides"),
            )
            trees = res.n_trees
        elif command == BatchCommand.LOCALISE:
            res = app.run_localise(
                source,
                Path(options["map"]),
                Path(output),
                overwrite=options["overwrite"],
                mode=options["mode"],
                direction=options["direction"],
                config=options.get("config"),
                overrides=options.get("overrides"),
            )
            trees = res.n_trees
        else:  # update: applied by the caller, one at a time
            raise ValueError("update surveys are applied in order by run_batch")
        return SurveyOutcome(survey, "ok", time.perf_counter() - t0, int(trees), "", output)
    except TreelocError as exc:
        return SurveyOutcome(survey, "error", time.perf_counter() - t0, 0, str(exc), output)
    except Exception as exc:  # one bad survey fails alone, whatever broke
        msg = f"internal error: {type(exc).__name__}: {exc}".splitlines()[0]
        return SurveyOutcome(survey, "error", time.perf_counter() - t0, 0, msg, output)


def _client(scheduler: str | None, workers: int) -> Any:
    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except OSError as exc:
            raise InputError("--scheduler", f"cannot reach {scheduler} ({exc})") from None
    cluster = LocalCluster(
        n_workers=max(1, int(workers)),
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        worker_dashboard_address="127.0.0.1:0",
        silence_logs=50,
    )
    return Client(cluster), cluster


def _write_summary(
    path: Path, outcomes: list[SurveyOutcome], overwrite: bool, record: dict[str, Any]
) -> None:
    from treeloc.io.atomic import write_all
    from treeloc.io.provenance import with_provenance

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["survey", "status", "seconds", "trees", "error"])
    for o in outcomes:
        w.writerow([o.survey, o.status, f"{o.seconds:.3f}", o.trees, o.error])
    write_all(with_provenance([(path, buf.getvalue())], record, overwrite), overwrite)


def run_batch(
    command: BatchCommand,
    surveys: Sequence[Path],
    outdir: Path,
    map_path: Path | None = None,
    scheduler: str | None = None,
    workers: int = 2,
    overwrite: bool = False,
    options: dict[str, Any] | None = None,
    progress: Callable[..., Any] | None = None,
    apply_update: Callable[[Path, Path, Path], int] | None = None,
) -> BatchResult:
    """Run ``command`` on every survey as a Dask task (module docstring).

    ``apply_update(map_path, survey, changes_csv) -> n_trees`` applies one survey to the map for
    ``batch update`` (called in command-line order in this process).
    """
    from treeloc.io.atomic import check_output, run_json_path
    from treeloc.io.provenance import run_record

    command = BatchCommand(command)
    t0 = time.perf_counter()
    if not surveys:
        raise InputError("batch", "no surveys given")
    if command is not BatchCommand.MAP and map_path is None:
        raise InputError("batch", f"batch {command.value} needs -m MAP.gpkg")
    if map_path is not None and not Path(map_path).is_file():
        raise InputError(map_path, "no such map file")
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(outdir, "is not a folder")
    if not outdir.parent.exists():
        raise InputError(outdir.parent, "output folder does not exist")
    names = output_names(surveys)
    targets = [outdir / (n + SUFFIX[command]) for n in names]
    summary = outdir / "summary.csv"
    if outdir.is_dir():
        for t in [*targets, summary, run_json_path(summary)]:
            check_output(t, overwrite)  # fail before any work
    outdir.mkdir(exist_ok=True)
    opts = dict(options or {})
    opts["overwrite"] = overwrite
    opts["map"] = str(map_path) if map_path is not None else None
    outcomes: list[SurveyOutcome] = []
    if command is BatchCommand.UPDATE:
        if apply_update is None:
            raise InputError("batch update", "not available")
        assert map_path is not None  # checked above
        for s, t in zip(surveys, targets, strict=True):
            t1 = time.perf_counter()
            try:
                n = apply_update(Path(map_path), Path(s), t)
                outcomes.append(
                    SurveyOutcome(str(s), "ok", time.perf_counter() - t1, n, "", str(t))
                )
            except TreelocError as exc:
                outcomes.append(
                    SurveyOutcome(str(s), "error", time.perf_counter() - t1, 0, str(exc))
                )
            _log_outcome(outcomes[-1])
    else:
        client, cluster = _client(scheduler, workers)
        try:
            from dask.distributed import as_completed

            futures = [
                client.submit(
                    _task, command.value, str(s), str(t), opts, key=f"treeloc-{i}-{n}", pure=False
                )
                for i, (s, t, n) in enumerate(zip(surveys, targets, names, strict=True))
            ]
            done = as_completed(futures)
            it = progress(done, "surveys", len(futures)) if progress else done
            by_key = {}
            for fut in it:
                by_key[fut.key] = done_one = fut.result()
                _log_outcome(done_one)
            outcomes = [by_key[f.key] for f in futures]
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    log.info("writing %s", summary)
    record = run_record(  # the surveys by path: each output's own run.json has checksums
        f"batch {command.value}",
        surveys=[str(s) for s in surveys],
        map=None if map_path is None else str(map_path),
        options={k: v for k, v in opts.items() if k != "map"},
    )
    _write_summary(summary, outcomes, overwrite, record)
    return BatchResult(outcomes, summary, time.perf_counter() - t0)


def _log_outcome(o: SurveyOutcome) -> None:
    """INFO: one line per finished survey (a failure is also in the summary: not a warning)."""
    if o.status == "ok":
        log.info("%s: ok, %d trees in %.1f s -> %s", o.survey, o.trees, o.seconds, o.output)
    else:
        log.info("%s: %s after %.1f s: %s", o.survey, o.status, o.seconds, o.error)
