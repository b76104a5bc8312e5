"""The choices of the commands' options (string enums), apart from :mod:`treeloc.config` (which
re-exports them) so that the command line is parsed before pydantic and numpy are imported."""

from __future__ import annotations

from enum import StrEnum


class Mode(StrEnum):
    """Localisation mode (paper 3.3)."""

    ONLINE = "online"
    """Filtering: each match from the observations up to it (forward algorithm)."""
    OFFLINE = "offline"
    """Smoothing: each match from the whole survey (forward-backward)."""


class Direction(StrEnum):
    """Whether the direction of travel (gear) of each query pass is known."""

    KNOWN = "known"
    UNKNOWN = "unknown"


class MotionModel(StrEnum):
    """Which family of map HMMs to use (``localise --model``)."""

    MIRRORED = "mirrored"
    """Ours: direction of travel in the state; reverse gear sees mirrored signatures."""
    PAPER = "paper"
    """The paper's directed model (direction known) or undirected model (unknown)."""


class Transitions(StrEnum):
    """How the map HMM moves the vehicle from one row pass to the next (``--transitions``)."""

    TURN = "turn"
    """Ours: the turn's odometry (relative motion in the query's own frame) weights where it
    enters, compared with the map's tree positions; a floor on every row entry."""
    PAPER = "paper"
    """The paper's: the row-end mass spread evenly over every row entry of the map."""
