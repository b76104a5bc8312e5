"""Imports of libraries without a module they import at once and treeloc does not need.

laspy imports pyproj for GeoTIFF CRS keys and pyogrio for a version check; treeloc reads no
CRS from a LAS header and hands GDAL its CRS as a string, so a ``treeloc map`` of a LAS/LAZ
survey uses pyproj nowhere, and importing it cost ~0.06 s of CPU. pyproj stays importable:
where it is imported already (or later, e.g. to check a ``--crs``) nothing changes.

Standard library only: the console entry (:mod:`treeloc._entry`) uses it first.
"""

from __future__ import annotations

import importlib
import sys
import threading
from types import ModuleType

#: the module left out of :func:`import_without_pyproj`'s imports
LEFT_OUT = "pyproj"

_LOCK = threading.Lock()


def import_without_pyproj(name: str) -> ModuleType:
    """``importlib.import_module(name)``, with pyproj not importable while it runs (its
    ``import pyproj`` raises ModuleNotFoundError, which laspy and pyogrio take as pyproj not
    installed) unless pyproj is imported already. Errors are the import's own."""
    with _LOCK:
        if name in sys.modules or LEFT_OUT in sys.modules:
            return importlib.import_module(name)
        sys.modules[LEFT_OUT] = None  # type: ignore[assignment]
        try:
            return importlib.import_module(name)
        finally:
            if LEFT_OUT in sys.modules and sys.modules[LEFT_OUT] is None:
                del sys.modules[LEFT_OUT]
