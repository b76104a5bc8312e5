"""Shared fixtures: numba's cache in a temp dir; small simulated surveys built once per session."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(tempfile.gettempdir(), "treeloc-numba-cache"))
os.environ.setdefault("MPLBACKEND", "Agg")
