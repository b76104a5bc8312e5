"""treeloc: tree recognition and GPS-free localisation in orchards from 2D LiDAR.

Implements "LiDAR Based Tree and Platform Localisation in Almond Orchards":
row passes -> 0.2 m slices -> HSMM segmentation -> height signatures -> HMM matching.

The public API, loaded lazily (``import treeloc as tl`` costs no numba import)::

    tl.load_survey(path)                 # a survey from files            (treeloc.io.survey)
    tl.map_survey(survey, cfg)           # survey -> trees                (treeloc.pipeline)
    tl.map_survey_stream(tl.open_stream(path), cfg)  # the same, read in chunks (memory: a pass)
    tl.TreeMap.from_survey_trees(result) # trees -> a map                 (treeloc.treemap)
    tl.read_map(path), tl.write_map(path, tree_map)                     # (treeloc.io.mapfile)
    tl.localise_trees(tree_map, query)   # match a query's trees to a map (treeloc.localise)
    tl.OnlineLocaliser(...)              # one observation at a time      (treeloc.localise)
    tl.survey_turns(query)               # the turn into each new row pass (treeloc.localise)
    tl.survey_advances(query)            # the odometry from tree to tree in a pass (localise)
    tl.load_config(path)                 # settings                       (treeloc.config)
    tl.associate_plants(trees, rows)     # per-side trees -> plants       (treeloc.plants)
    tl.update_inventory(map, query, m, id) # history, missing, new trees  (treeloc.inventory)
    tl.read_history(path, plant_id)      # one plant's observations       (treeloc.io.mapfile)
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

__version__ = "0.2.0.dev0"

_EXPORTS = {
    "load_survey": "treeloc.io.survey",
    "map_survey": "treeloc.pipeline",
    "map_survey_stream": "treeloc.pipeline",
    "open_stream": "treeloc.io.stream",
    "SurveyTrees": "treeloc.pipeline",
    "TreeMap": "treeloc.treemap",
    "TreeTable": "treeloc.treemap",
    "read_map": "treeloc.io.mapfile",
    "write_map": "treeloc.io.mapfile",
    "localise_trees": "treeloc.localise",
    "localise": "treeloc.localise",
    "Matches": "treeloc.localise",
    "OnlineLocaliser": "treeloc.localise",
    "survey_turns": "treeloc.localise",
    "survey_advances": "treeloc.localise",
    "load_config": "treeloc.config",
    "TreelocConfig": "treeloc.config",
    "Mode": "treeloc.config",
    "Direction": "treeloc.config",
    "MotionModel": "treeloc.config",
    "Signatures": "treeloc.signatures",
    "MatchLikelihood": "treeloc.likelihood",
    "self_calibrate": "treeloc.calibration",
    "platform_poses": "treeloc.pose",
    "Poses": "treeloc.pose",
    "associate_plants": "treeloc.plants",
    "PlantTable": "treeloc.plants",
    "update_inventory": "treeloc.inventory",
    "read_history": "treeloc.io.mapfile",
}

__all__ = [
    "Direction",
    "MatchLikelihood",
    "Matches",
    "Mode",
    "MotionModel",
    "OnlineLocaliser",
    "Poses",
    "PlantTable",
    "Signatures",
    "SurveyTrees",
    "TreeMap",
    "TreeTable",
    "TreelocConfig",
    "__version__",
    "associate_plants",
    "load_config",
    "load_survey",
    "localise",
    "localise_trees",
    "map_survey",
    "map_survey_stream",
    "open_stream",
    "platform_poses",
    "read_history",
    "read_map",
    "self_calibrate",
    "survey_advances",
    "survey_turns",
    "update_inventory",
    "write_map",
]

if TYPE_CHECKING:
    from treeloc.calibration import self_calibrate
    from treeloc.config import Direction, Mode, MotionModel, TreelocConfig, load_config
    from treeloc.inventory import update_inventory
    from treeloc.io.mapfile import read_history, read_map, write_map
    from treeloc.io.stream import open_stream
    from treeloc.io.survey import load_survey
    from treeloc.likelihood import MatchLikelihood
    from treeloc.localise import (
        Matches,
        OnlineLocaliser,
        localise,
        localise_trees,
        survey_advances,
        survey_turns,
    )
    from treeloc.pipeline import SurveyTrees, map_survey, map_survey_stream
    from treeloc.plants import PlantTable, associate_plants
    from treeloc.pose import Poses, platform_poses
    from treeloc.signatures import Signatures
    from treeloc.treemap import TreeMap, TreeTable


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'treeloc' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
