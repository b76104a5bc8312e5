"""What the commands do, with files: load, call the core, write. The CLI only parses and prints."""

from __future__ import annotations

import time
from pathlib import Path

from treeloc import __version__
from treeloc.config import TreelocConfig, load_config
from treeloc.errors import InputError, OutputExistsError


def _check_output(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise OutputExistsError(path)
    if not path.parent.exists():
        raise InputError(path.parent, "output folder does not exist")


def run_map(
    survey: Path,
    output: Path,
    trajectory: Path | None = None,
    config: Path | None = None,
    crs: str | None = None,
    sensor_side: int = 1,
    overwrite: bool = False,
    progress=None,  # type: ignore[no-untyped-def]
) -> str:
    """``treeloc map``: survey -> GeoPackage map. Returns a one-paragraph summary."""
    from treeloc.io.mapfile import map_data_from_result, write_map
    from treeloc.io.survey import file_checksum, load_survey
    from treeloc.likelihood import default_likelihood_table
    from treeloc.pipeline import map_survey

    _check_output(output, overwrite)  # fail before the long work, not after it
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
        "sensor_side": sensor_side,
        "likelihood_source": "default",
    }
    write_map(output, map_data_from_result(result, metadata, default_likelihood_table(cfg.localisation)), crs=crs, overwrite=overwrite)
    total = time.perf_counter() - t0
    n_small = int(result.trees.small.sum())
    return (
        f"{output}: {len(result.trees)} trees ({n_small} small) in {len(result.passes)} row passes "
        f"from {len(s):,} points; {total:.1f} s (read {t_read:.1f} s)"
    )


def localise_config(config: Path | None, mode: str, direction: str) -> TreelocConfig:
    return load_config(config)
