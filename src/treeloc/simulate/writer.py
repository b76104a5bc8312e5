"""Write a simulated survey: points, trajectory and ``truth/`` (the folder atomically)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.io.atomic import atomic_dir, kill_point, write_bytes
from treeloc.io.clouds import write_pcd, write_ply
from treeloc.io.las import write_points
from treeloc.io.trajectory import write_trajectory
from treeloc.simulate.rosbag import MOUNT_XYZ, write_rosbag1, write_rosbag2
from treeloc.simulate.scenarios import PASS_COLUMNS, Simulation

TREE_COLUMNS = (
    "tree_id",
    "line",
    "index",
    "x",
    "y",
    "z",
    "height",
    "width",
    "depth",
    "kind",
    "seen",
    "time",
    "orchard_x",
    "orchard_y",
    "orchard_z",
    "trunk_radius",
    "crown_lo",
    "crown_hi",
)
OBSERVATION_COLUMNS = ("pass_id", "order", "tree_id", "line", "index", "time", "kind")
CHANGE_COLUMNS = (
    "tree_id",
    "change",
    "remains",
    "line",
    "index",
    "orchard_x",
    "orchard_y",
    "x",
    "y",
    "seen",
)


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


#: the survey forms :func:`write_survey` writes
FORMATS = ("laz", "rosbag2", "rosbag1", "ply", "pcd")


#: top-level entries of a survey folder that a new survey replaces, in whatever format it is
#: written (so a rewrite in another format does not leave two surveys); anything else in the
#: folder is the user's and is kept
SURVEY_ENTRIES = (
    "points.laz",
    "points.ply",
    "points.pcd",
    "survey.bag",
    "trajectory.csv",
    "metadata.yaml",
    "*.mcap",
    "*.db3",
    "truth",
)


def write_survey(
    outdir: str | Path,
    sim: Simulation,
    overwrite: bool = False,
    format: str = "laz",
    bag_storage: str = "mcap",
) -> Path:
    """Write ``sim`` into ``outdir``, whole or not at all.

    Survey files by ``format``: ``laz``: ``points.laz`` (LAS 1.4 format 6, 1 mm, with GPS time)
    and ``trajectory.csv``; ``ply`` / ``pcd``: ``points.ply`` / ``points.pcd`` (float64 x, y, z,
    gps_time) and ``trajectory.csv``; ``rosbag2``: ``outdir`` is a ROS 2 bag
    (``metadata.yaml`` + one ``.mcap``, or ``.db3`` with ``bag_storage='sqlite3'``);
    ``rosbag1``: ``survey.bag`` (see :mod:`treeloc.simulate.rosbag` for the bags' topics).
    Always: ``truth/trees.csv``, ``truth/passes.csv``, ``truth/observations.csv``,
    ``truth/labels.npz`` (``tree_id`` int32, ``surface`` uint8 per simulated point, in time
    order), ``truth/frame.json`` and ``truth/meta.json`` (scenario, seeds, resolved settings);
    with changes (``simulate(changes=K)``) also ``truth/changes.csv`` (:data:`CHANGE_COLUMNS`:
    tree id, ``removed`` or ``planted``, what a removed tree left (``gap`` / ``stump``), line,
    index, position in the orchard (map) frame and in the survey's frame, whether the survey
    passes it).

    The folder is built beside ``outdir`` under a hidden name and renamed into place when
    complete (:func:`treeloc.io.atomic.atomic_dir`): a kill leaves the previous folder or none.
    A non-empty ``outdir`` is refused unless ``overwrite``; then its survey files
    (:data:`SURVEY_ENTRIES`) are replaced and anything else in it is kept.
    """
    if format not in FORMATS:
        raise ValueError(f"unknown survey format {format!r} (one of {', '.join(FORMATS)})")
    final = Path(outdir)
    with atomic_dir(final, overwrite, replaces=SURVEY_ENTRIES) as out:
        _write_survey_files(out, sim, format, bag_storage, name=final.resolve().name)
        kill_point("simulate_after_points")
        _write_truth(out / "truth", sim, format)
    return final


def _write_truth(truth_dir: Path, sim: Simulation, format: str) -> None:
    truth_dir.mkdir(parents=True, exist_ok=True)
    t = sim.truth
    write_bytes(truth_dir / "trees.csv", table_csv(t.trees, TREE_COLUMNS))
    write_bytes(truth_dir / "passes.csv", table_csv(t.passes, PASS_COLUMNS))
    write_bytes(truth_dir / "observations.csv", table_csv(t.observations, OBSERVATION_COLUMNS))
    if t.changes is not None:
        write_bytes(truth_dir / "changes.csv", table_csv(t.changes, CHANGE_COLUMNS))
    buf = io.BytesIO()
    np.savez_compressed(
        buf, tree_id=t.point_tree_id.astype(np.int32), surface=t.point_surface.astype(np.uint8)
    )
    write_bytes(truth_dir / "labels.npz", buf.getvalue())
    write_bytes(truth_dir / "frame.json", t.frame.to_json(t.site).encode())
    write_bytes(truth_dir / "meta.json", meta_json(sim, format).encode())


def _write_survey_files(
    out: Path, sim: Simulation, format: str, bag_storage: str, name: str
) -> None:
    """The survey's points and poses into the (fresh, temporary) folder ``out``; a ROS 2 bag's
    file is named after the folder it will become, ``name``."""
    s = sim.survey
    if format == "laz":
        write_points(out / "points.laz", s.xyz, s.gps_time, s.origin)
    elif format == "ply":
        write_ply(out / "points.ply", s.xyz, s.gps_time, s.origin)
    elif format == "pcd":
        write_pcd(out / "points.pcd", s.xyz, s.gps_time, s.origin)
    elif format == "rosbag1":
        write_rosbag1(out / "survey.bag", sim)
    else:
        write_rosbag2(out, sim, storage=bag_storage, name=name)
    if format in ("laz", "ply", "pcd"):
        write_trajectory(out / "trajectory.csv", s.trajectory, s.origin)


def meta_json(sim: Simulation, format: str = "laz") -> str:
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
            "changes": sim.changes,
            "sensor": sim.sensor.model_dump(),
            "vehicle": sim.vehicle.model_dump(),
            "orchard": sim.orchard_config.model_dump(),
            "format": format,
            "trajectory_is": (
                "LiDAR pose (position of the sensor, vehicle attitude)"
                if format in ("laz", "ply", "pcd")
                else "base_link pose (odometry child frame); the scanner is mounted at "
                f"{list(MOUNT_XYZ)} m in base_link (/tf_static)"
            ),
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
