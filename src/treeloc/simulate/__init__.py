"""Orchard LiDAR simulator (never imported by the mapping/localisation pipeline).

``simulate(Scenario.MAP, orchard_seed=0, seed=0, small=True)`` returns a :class:`Simulation`
(``.survey``, ``.truth``); ``write_survey(outdir, sim)`` writes the contract's survey folder.
"""

from treeloc.simulate.config import (
    Gear,
    OrchardConfig,
    Scenario,
    SensorConfig,
    Surface,
    TreeKind,
    VehicleConfig,
)
from treeloc.simulate.frames import FrameTransform, SiteToOrchard
from treeloc.simulate.scenarios import Simulation, Truth, simulate
from treeloc.simulate.writer import summary, write_survey

__all__ = [
    "FrameTransform",
    "Gear",
    "OrchardConfig",
    "Scenario",
    "SensorConfig",
    "Simulation",
    "SiteToOrchard",
    "Surface",
    "TreeKind",
    "Truth",
    "VehicleConfig",
    "simulate",
    "summary",
    "write_survey",
]
