"""Write a simulated survey: ``points.laz``, ``trajectory.csv`` and ``truth/`` (atomic per file)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import OutputExistsError
from treeloc.io.atomic import write_bytes
from treeloc.io.las import write_points
from treeloc.io.trajectory import write_trajectory
from treeloc.simulate.scenarios import Simulation

TREE_COLUMNS = ("tree_id", "line", "index", "x", "y", "z", "height", "width", "depth", "kind",
                "seen", "time", "orchard_x", "orchard_y", "orchard_z", "trunk_radius", "crown_lo", "crown_hi")  # fmt: skip
PASS_COLUMNS = ("pass_id", "t_start", "t_end", "line", "side", "gear", "direction", "alley",
                "x0", "y0", "x1", "y1", "n_trees")  # fmt: skip
OBSERVATION_COLUMNS = ("pass_id", "order", "tree_id", "line", "index", "time", "kind")


def _fmt(v: object) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return str(v)


def table_csv(table: dict[str, NDArray], columns: tuple[str, ...]) -> bytes:
    """CSV text of a column table (floats with full ``repr`` precision)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    n = len(table[columns[0]])
    for i in range(n):
        w.writerow([_fmt(table[c][i]) for c in columns])
    return buf.getvalue().encode()


def write_survey(outdir: str | Path, sim: Simulation, overwrite: bool = False) -> Path:
    """Write ``sim`` into ``outdir`` (created if needed).

    Files: ``points.laz`` (LAS 1.4 format 6, 1 mm, with GPS time), ``trajectory.csv``,
    ``truth/trees.csv``, ``truth/passes.csv``, ``truth/observations.csv``,
    ``truth/labels.npz`` (``tree_id`` int32, ``surface`` uint8 per point in file order),
    ``truth/frame.json`` and ``truth/meta.json`` (scenario, seeds, resolved settings). Refuses a non-empty ``outdir`` unless ``overwrite``.
    """
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(out)
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise OutputExistsError(out)
    truth_dir = out / "truth"
    truth_dir.mkdir(parents=True, exist_ok=True)
    s = sim.survey
    write_points(out / "points.laz", s.xyz, s.gps_time, s.origin)
    write_trajectory(out / "trajectory.csv", s.trajectory, s.origin)
    t = sim.truth
    write_bytes(truth_dir / "trees.csv", table_csv(t.trees, TREE_COLUMNS))
    write_bytes(truth_dir / "passes.csv", table_csv(t.passes, PASS_COLUMNS))
    write_bytes(truth_dir / "observations.csv", table_csv(t.observations, OBSERVATION_COLUMNS))
    buf = io.BytesIO()
    np.savez_compressed(
        buf, tree_id=t.point_tree_id.astype(np.int32), surface=t.point_surface.astype(np.uint8)
    )
    write_bytes(truth_dir / "labels.npz", buf.getvalue())
    write_bytes(truth_dir / "frame.json", t.frame.to_json(t.site).encode())
    write_bytes(truth_dir / "meta.json", meta_json(sim).encode())
    return out


def meta_json(sim: Simulation) -> str:
    """Provenance: scenario, seeds, version and every resolved setting of the simulation."""
    import json

    from treeloc import __version__

    return json.dumps(
        {
            "treeloc_version": __version__,
            "scenario": sim.scenario.value,
            "orchard_seed": sim.orchard_seed,
            "seed": sim.seed,
            "small": sim.small,
            "sensor": sim.sensor.model_dump(),
            "vehicle": sim.vehicle.model_dump(),
            "orchard": sim.orchard_config.model_dump(),
            "trajectory_is": "LiDAR pose (position of the sensor, vehicle attitude)",
            "n_points": len(sim.survey),
        },
        indent=1,
    )


def summary(sim: Simulation) -> str:
    """A few lines describing what the simulated orchard and survey hold."""
    tr = sim.truth.trees
    kinds = {k: int(np.sum(tr["kind"] == k)) for k in ("normal", "small", "missing")}
    n_lines = len(np.unique(tr["line"]))
    p = sim.truth.passes
    seen = sorted({f"{int(ln)}{sd[0]}" for ln, sd in zip(p["line"], p["side"], strict=True)})
    dur = float(sim.survey.gps_time.max() - sim.survey.gps_time.min()) if len(sim.survey) else 0.0
    return (
        f"scenario {sim.scenario.value}: orchard seed {sim.orchard_seed}, survey seed {sim.seed}\n"
        f"orchard: {n_lines} lines, {len(tr['tree_id'])} positions "
        f"({kinds['normal']} normal, {kinds['small']} small, {kinds['missing']} missing)\n"
        f"survey: {len(p['pass_id'])} row passes (line+side: {', '.join(seen)}), "
        f"{len(sim.survey):,} points over {dur:.0f} s at {sim.sensor.rate_hz:g} Hz, "
        f"{sim.sensor.angular_resolution_deg:g} deg"
    )
