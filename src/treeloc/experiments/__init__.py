"""Reproductions of the paper's evaluation (section 4) on simulated surveys.

Each experiment is a library function returning a result; :func:`run_experiment` (the CLI's
``treeloc experiment NAME``) prints it beside the paper's numbers and saves plots and CSVs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from treeloc.errors import InputError


def _table1(out: Path, seeds: int, small: bool, say: Callable[[str], None]) -> None:
    from treeloc.experiments.table1 import format_table1, run_table1

    res = run_table1(seeds=seeds, small=small)
    text = format_table1(res)
    say(text)
    (out / "table1.txt").write_text(text + "\n")
    rows = {k: {f: getattr(c, f) for f in ("truth_trees", "true_positives", "false_positives", "false_negatives", "merges", "splits", "boundary_errors", "touching_pairs")} for k, c in res.counts.items()}
    (out / "table1.json").write_text(json.dumps({"counts": rows, "passes_found": res.passes_found, "fitted_config": res.fitted.model_dump(mode="json") if res.fitted else None}, indent=1))


def _figs45(out: Path, seeds: int, small: bool, say: Callable[[str], None]) -> None:
    from treeloc.config import TreelocConfig
    from treeloc.experiments.plots import fig4, fig5
    from treeloc.experiments.table1 import simulated_passes

    sp = simulated_passes("map", 0, 0, small, TreelocConfig())
    k = max(range(len(sp.passes)), key=lambda i: sp.passes[i].features.height.shape[0])
    fig4(sp.passes[k], sp.truth[k], out / "fig4.png")
    fig5(sp.passes[k], out / "fig5.png")
    say(f"wrote {out / 'fig4.png'} and {out / 'fig5.png'} (row pass {sp.passes[k].row.row_id} of {sp.label})")


def _poses(out: Path, seeds: int, small: bool, say: Callable[[str], None]) -> None:
    from treeloc.experiments.poses import experiment

    experiment(out, seeds, small, say)


EXPERIMENTS: dict[str, Callable[[Path, int, bool, Callable[[str], None]], None]] = {
    "table1": _table1,
    "fig4": _figs45,
    "fig5": _figs45,
    "poses": _poses,
}


def _register_localisation() -> None:
    from treeloc.experiments import localisation_runs

    EXPERIMENTS.update(localisation_runs.EXPERIMENTS)


def run_experiment(name: str, out: Path, seeds: int = 3, small: bool = False, quiet: bool = False) -> None:
    """Run one experiment (or ``all``), writing its outputs under ``out``."""
    _register_localisation()
    names = list(dict.fromkeys(EXPERIMENTS.values())) if name == "all" else None
    if names is None and name not in EXPERIMENTS:
        raise InputError(Path(name), f"unknown experiment (choose from {', '.join(sorted(EXPERIMENTS))}, all)")
    out.mkdir(parents=True, exist_ok=True)

    def say(text: str) -> None:
        if not quiet:
            print(text, flush=True)

    for fn in names or [EXPERIMENTS[name]]:
        t0 = time.perf_counter()
        fn(out, seeds, small, say)
        say(f"[{fn.__name__.strip('_')}: {time.perf_counter() - t0:.0f} s]")
