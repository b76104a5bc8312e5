"""Orchard LiDAR simulator (never imported by the mapping/localisation pipeline).

``simulate(Scenario.MAP, orchard_seed=0, seed=0, small=True)`` returns a :class:`Simulation`
(``.survey``, ``.truth``); ``write_survey(outdir, sim)`` writes the contract's survey folder.

Names load lazily so that ``treeloc.simulate.cli`` (imported by ``treeloc --help``) stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Gear": "config",
    "OrchardConfig": "config",
    "Scenario": "config",
    "SensorConfig": "config",
    "Surface": "config",
    "TreeKind": "config",
    "VehicleConfig": "config",
    "FrameTransform": "frames",
    "SiteToOrchard": "frames",
    "Simulation": "scenarios",
    "Truth": "scenarios",
    "simulate": "scenarios",
    "summary": "writer",
    "write_survey": "writer",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        module = importlib.import_module(f"treeloc.simulate.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'treeloc.simulate' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
