"""Reproductions of the paper's evaluation (section 4) on simulated surveys.

Each experiment is a library function returning a result; :func:`run_experiment` (the CLI's
``treeloc experiment NAME``) prints it beside the paper's numbers and saves plots and CSVs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path

from treeloc.errors import InputError


def _table1(
    out: Path, seeds: int, small: bool, say: Callable[[str], None], _trees: str = "simple"
) -> None:
    from treeloc.experiments.table1 import format_table1, run_table1

    res = run_table1(seeds=seeds, small=small)
    text = format_table1(res)
    say(text)
    (out / "table1.txt").write_text(text + "\n")
    rows = {
        k: {
            f: getattr(c, f)
            for f in (
                "truth_trees",
                "true_positives",
                "false_positives",
                "false_negatives",
                "merges",
                "splits",
                "boundary_errors",
                "touching_pairs",
            )
        }
        for k, c in res.counts.items()
    }
    (out / "table1.json").write_text(
        json.dumps(
            {
                "counts": rows,
                "passes_found": res.passes_found,
                "fitted_config": res.fitted.model_dump(mode="json") if res.fitted else None,
            },
            indent=1,
        )
    )


def _figs45(
    out: Path, seeds: int, small: bool, say: Callable[[str], None], _trees: str = "simple"
) -> None:
    from treeloc.config import TreelocConfig
    from treeloc.experiments.plots import fig4, fig5
    from treeloc.experiments.table1 import simulated_passes

    sp = simulated_passes("map", 0, 0, small, TreelocConfig())
    k = max(range(len(sp.passes)), key=lambda i: sp.passes[i].features.height.shape[0])
    fig4(sp.passes[k], sp.truth[k], out / "fig4.png")
    fig5(sp.passes[k], out / "fig5.png")
    say(
        f"wrote {out / 'fig4.png'} and {out / 'fig5.png'} (row pass {sp.passes[k].row.row_id} of "
        f"{sp.label})"
    )


class ExperimentName(StrEnum):
    """The experiments of ``treeloc experiment NAME``."""

    TABLE1 = "table1"
    FIG4 = "fig4"
    FIG5 = "fig5"
    TABLE2 = "table2"
    FIG11 = "fig11"
    FIG12 = "fig12"
    REVERSE = "reverse"
    CALIBRATION = "calibration"
    LOCALISATION = "localisation"
    POSES = "poses"
    TURNS = "turns"
    INVENTORY = "inventory"
    ALL = "all"


#: ``runner(out, seeds, small, say, trees)``
Runner = Callable[[Path, int, bool, Callable[[str], None], str], None]


def _lazy(module: str, name: str) -> Runner:
    """A runner of ``module.name(seeds, small, cache, say) -> result``: compute, print, write.

    The result object formats itself (``result.format()``) and writes its files
    (``result.write(out)``); computing never prints or writes.
    """

    def run(
        out: Path, seeds: int, small: bool, say: Callable[[str], None], trees: str = "simple"
    ) -> None:
        from importlib import import_module

        fn = getattr(import_module(module), name)
        kw = {"trees": trees} if trees != "simple" else {}
        result = fn(seeds, small, out / "rows_cache", say, **kw)
        say(result.format())
        result.write(out)

    run.__name__ = name.removeprefix("run_")
    return run


#: experiments that take another tree model than ``simple``
TREE_MODEL_EXPERIMENTS = ("table2", "fig11", "fig12", "reverse", "calibration", "localisation")


_RUNS = "treeloc.experiments.localisation_runs"


def _inventory(
    out: Path, seeds: int, small: bool, say: Callable[[str], None], _trees: str = "simple"
) -> None:
    from treeloc.experiments.inventory import run_inventory

    result = run_inventory(out / "inventory", seeds=seeds, small=small, say=say)
    say(result.format())
    result.write(out)


#: name -> runner, static (experiments that make the same outputs share a runner)
EXPERIMENTS: dict[ExperimentName, Runner] = {
    ExperimentName.TABLE1: _table1,
    ExperimentName.FIG4: _figs45,
    ExperimentName.FIG5: _figs45,
    ExperimentName.TABLE2: _lazy(_RUNS, "run_table2"),
    ExperimentName.FIG11: _lazy(_RUNS, "run_fig11"),
    ExperimentName.FIG12: _lazy(_RUNS, "run_fig12"),
    ExperimentName.REVERSE: _lazy(_RUNS, "run_reverse"),
    ExperimentName.CALIBRATION: _lazy(_RUNS, "run_calibration"),
    ExperimentName.LOCALISATION: _lazy(_RUNS, "run_localisation"),
    ExperimentName.POSES: _lazy("treeloc.experiments.poses", "run_poses"),
    ExperimentName.TURNS: _lazy("treeloc.experiments.turns", "run_turns"),
    ExperimentName.INVENTORY: _inventory,
}


def run_experiment(
    name: ExperimentName | str,
    out: Path,
    seeds: int = 3,
    small: bool = False,
    quiet: bool = False,
    trees: str = "simple",
) -> None:
    """Run one experiment (or ``all``), writing its outputs under ``out``.

    ``trees``: the simulator's tree model (``simple``, the README's numbers, or
    ``individual``), for the experiments of :data:`TREE_MODEL_EXPERIMENTS`.
    """
    try:
        name = ExperimentName(name)
    except ValueError:
        choices = ", ".join(n.value for n in ExperimentName)
        raise InputError(Path(str(name)), f"unknown experiment (choose from {choices})") from None
    if trees not in ("simple", "individual"):
        raise InputError(Path("--trees"), f"must be simple or individual, not {trees!r}")
    if trees != "simple" and name.value not in TREE_MODEL_EXPERIMENTS:
        raise InputError(
            Path("--trees"), f"only {', '.join(TREE_MODEL_EXPERIMENTS)} take --trees {trees}"
        )
    if name is ExperimentName.ALL:
        runners = list(dict.fromkeys(EXPERIMENTS.values()))
    else:
        runners = [EXPERIMENTS[name]]
    out.mkdir(parents=True, exist_ok=True)

    def say(text: str) -> None:
        if not quiet:
            print(text, flush=True)

    for fn in runners:
        t0 = time.perf_counter()
        fn(out, seeds, small, say, trees)
        label = fn.__name__.strip("_")
        _write_run_json(out / f"{label}.run.json", label, seeds, small, time.perf_counter() - t0)
        say(f"[{label}: {time.perf_counter() - t0:.0f} s]")


def _write_run_json(path: Path, name: str, seeds: int, small: bool, seconds: float) -> None:
    """Provenance of an experiment's outputs: version, config, seeds, sizes."""
    from treeloc.config import TreelocConfig
    from treeloc.io.atomic import write_text
    from treeloc.io.provenance import run_record

    record = run_record(
        f"experiment {name}",
        config=TreelocConfig().model_dump(mode="json"),
        seeds={"orchard_seeds": list(range(int(seeds))), "small": bool(small)},
        seconds=round(seconds, 3),
    )
    write_text(path, json.dumps(record, indent=1) + "\n")
