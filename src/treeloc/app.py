"""What the commands do, with files: load, call the core, write. The CLI only parses and prints."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

from treeloc import __version__
from treeloc.config import TreelocConfig, load_config
from treeloc.errors import InputError
from treeloc.io.atomic import check_output

if TYPE_CHECKING:
    from treeloc.io.survey import SurveySource


def run_map(
    survey: Path | SurveySource,
    output: Path,
    trajectory: Path | None = None,
    config: Path | None = None,
    crs: str | None = None,
    sensor_side: int | None = None,
    overwrite: bool = False,
    progress=None,  # type: ignore[no-untyped-def]
) -> str:
    """``treeloc map``: survey -> GeoPackage map. Returns a one-paragraph summary.

    ``survey`` is a path or a :class:`~treeloc.io.survey.SurveySource` (any survey form and
    its reading options); ``sensor_side`` None: from a bag's mounting, else right."""
    from treeloc.io.mapfile import map_data_from_result, write_map
    from treeloc.io.survey import file_checksum, load_survey
    from treeloc.likelihood import default_match_likelihood
    from treeloc.pipeline import map_survey

    check_output(output, overwrite)  # fail before the long work, not after it
    cfg = load_config(config)
    t0 = time.perf_counter()
    s = load_survey(survey, trajectory, sensor_side=sensor_side)
    t_read = time.perf_counter() - t0
    result = map_survey(s, cfg, progress)
    metadata = {
        "treeloc_version": __version__,
        "created_unix": time.time(),
        "config": cfg.model_dump(mode="json"),
        "inputs": [{"path": p, "sha256": file_checksum(Path(p))} for p in s.sources],
        "origin": s.origin.tolist(),
        "crs": crs,
        "sensor_side": s.sensor_side,
        "likelihood_source": "default",
    }
    write_map(output, map_data_from_result(result, metadata, default_match_likelihood().to_table()), crs=crs, overwrite=overwrite)
    total = time.perf_counter() - t0
    n_small = int(result.trees.small.sum())
    return (
        f"{output}: {len(result.trees)} trees ({n_small} small) in {len(result.passes)} row passes "
        f"from {len(s):,} points; {total:.1f} s (read {t_read:.1f} s)"
    )


def map_model_inputs(m):  # type: ignore[no-untyped-def]
    """(signatures, row_starts, likelihood) of a map read from file."""
    import numpy as np

    from treeloc.likelihood import MatchLikelihood, default_match_likelihood

    row_id = np.asarray(m.trees["row_id"])
    if row_id.size == 0:
        raise InputError(Path(str(m.metadata.get("path", "map"))), "the map holds no trees")
    row_starts = np.flatnonzero(np.concatenate([[True], row_id[1:] != row_id[:-1]]))
    lik = MatchLikelihood.from_table(m.likelihood) if m.likelihood else default_match_likelihood()
    return m.height_signature, row_starts, lik


def localise_trees(m, result, cfg: TreelocConfig, mode: str, direction: str, start_row: int | None = None, model: str = "mirrored"):  # type: ignore[no-untyped-def]
    """Match a mapped query survey's trees to a map (paper 3.3). Returns (map index, probability).

    ``model='mirrored'`` (ours): the direction of travel is part of the state; with
    ``direction='known'`` the gear of each query pass (forward or reverse, read from its
    trajectory) selects the half of the states, with ``'unknown'`` both halves are open.
    ``model='paper'``: the paper's directed model when the direction is known, its undirected
    model when not.
    """
    import numpy as np

    from treeloc.localise import DirectionModel, localise_offline, localise_online_batch

    sigs, row_starts, lik = map_model_inputs(m)
    if model == "paper":
        chosen = DirectionModel.DIRECTED if direction == "known" else DirectionModel.UNDIRECTED
    else:
        chosen = DirectionModel.MIRRORED
    lcfg = cfg.localisation.model_copy(update={"direction": chosen})
    obs = result.trees.height_signature
    gear = None
    if lcfg.direction is DirectionModel.MIRRORED and direction == "known":
        gear_of_pass = {p.row.row_id: p.row.gear for p in result.passes}
        gear = np.array([gear_of_pass[int(r)] for r in result.trees.row_id], dtype=np.int64)
    prior = None
    if start_row is not None:
        map_rows = np.asarray(m.trees["row_id"])[row_starts]
        if start_row not in set(map_rows.tolist()):
            raise InputError(Path("--start-row"), f"map has no row {start_row} (rows: {map_rows.min()}..{map_rows.max()})")
        prior = (map_rows == start_row).astype(np.float64)
    if len(obs) == 0:
        return np.empty(0, dtype=np.int64), np.empty(0)
    run = localise_offline if mode == "offline" else localise_online_batch
    return run(sigs, row_starts, obs, lik, lcfg, gear=gear, start_row_prior=prior)


def run_localise(
    survey: Path | SurveySource,
    map_path: Path,
    output: Path,
    trajectory: Path | None = None,
    mode: str = "offline",
    direction: str = "known",
    start_row: int | None = None,
    config: Path | None = None,
    sensor_side: int | None = None,
    overwrite: bool = False,
    progress=None,  # type: ignore[no-untyped-def]
    model: str = "mirrored",
) -> str:
    """``treeloc localise``: segment the query survey, match its trees to the map, write MATCHES.csv."""
    import numpy as np

    from treeloc.io.export import MATCHES_COLUMNS, write_csv
    from treeloc.io.mapfile import read_map
    from treeloc.io.survey import load_survey
    from treeloc.pipeline import map_survey

    check_output(output, overwrite)
    t0 = time.perf_counter()
    m = read_map(map_path)
    # The query is segmented as the map was, unless told otherwise.
    cfg = load_config(config) if config is not None else TreelocConfig.model_validate(m.metadata.get("config", {}))
    s = load_survey(survey, trajectory, sensor_side=sensor_side)
    result = map_survey(s, cfg, progress)
    best, prob = localise_trees(m, result, cfg, mode, direction, start_row, model)
    t = result.trees
    write_csv(
        output,
        MATCHES_COLUMNS,
        {
            "obs_id": np.arange(len(t)),
            "pass_id": t.row_id,
            "time": t.time,
            "x": t.x + s.origin[0],
            "y": t.y + s.origin[1],
            "width": t.width,
            "tree_id": np.asarray(m.trees["tree_id"])[best] if len(t) else np.empty(0, np.int64),
            "probability": prob,
            "map_row_id": np.asarray(m.trees["row_id"])[best] if len(t) else np.empty(0, np.int64),
            "map_index": np.asarray(m.trees["index"])[best] if len(t) else np.empty(0, np.int64),
        },
        overwrite=overwrite,
    )
    confident = int((prob > 0.9).sum())
    return (
        f"{output}: {len(t)} trees in {len(result.passes)} passes matched to {m.n_trees} map trees "
        f"({mode}, direction {direction}); {confident} with probability > 0.9; {time.perf_counter() - t0:.1f} s"
    )


def run_calibrate(map_path: Path, surveys: list[Path] | list[SurveySource], config: Path | None = None, progress=None) -> str:  # type: ignore[no-untyped-def]
    """``treeloc calibrate``: self-calibrate the map's match likelihood from repeat surveys (no truth)."""
    import numpy as np

    from treeloc.io.mapfile import read_map, update_likelihood
    from treeloc.io.survey import file_checksum, load_survey
    from treeloc.likelihood import SelfCalibrationMethod, calibrate, self_calibrate
    from treeloc.pipeline import map_survey

    m = read_map(map_path)
    cfg = load_config(config)
    sigs, row_starts, _ = map_model_inputs(m)
    same = []
    methods: set[str] = set()
    pairs = 0
    for sv in surveys:
        result = map_survey(load_survey(sv), cfg, progress)
        try:
            sc = self_calibrate(result.trees.height_signature, sigs, row_starts)
            methods.add("sequence matching, length 10")
        except ValueError:
            # Rows too short for unambiguous length-10 sequences: confident smoother matches.
            try:
                sc = self_calibrate(result.trees.height_signature, sigs, row_starts, method=SelfCalibrationMethod.HMM_SMOOTHER)
                methods.add("HMM smoother, p >= 0.99")
            except ValueError as exc:
                raise InputError(getattr(sv, "path", sv), f"cannot self-calibrate ({exc})") from None
        same.append(sc.same_diffs)
        pairs += int(sc.same_diffs.size)
    lik = calibrate(np.concatenate(same))
    update_likelihood(
        map_path,
        lik.to_table(),
        {
            "likelihood_source": f"self-calibrated ({'; '.join(sorted(methods))})",
            "calibration_inputs": [{"path": str(p), "sha256": file_checksum(p) if p.is_file() else None} for p in (Path(getattr(sv, "path", sv)) for sv in surveys)],
        },
    )
    return f"{map_path}: match likelihood self-calibrated from {pairs} confident correspondences in {len(surveys)} survey(s)"
