"""One typed, frozen configuration per stage, nested in :class:`TreelocConfig`.

Each stage's model lives beside its code; this module only composes them. Units are in the
field names (``slice_width_m``, ``gap_min_m``). The resolved config is saved in every map.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from treeloc.errors import InputError
from treeloc.ground import GroundConfig
from treeloc.localise import LocaliserConfig
from treeloc.rows import RowConfig
from treeloc.segment import SegmentationConfig
from treeloc.slices import SliceConfig


class TreelocConfig(BaseModel):
    """The whole pipeline's settings, paper defaults."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rows: RowConfig = Field(default_factory=RowConfig)
    ground: GroundConfig = Field(default_factory=GroundConfig)
    slices: SliceConfig = Field(default_factory=SliceConfig)
    segmentation: SegmentationConfig = Field(default_factory=SegmentationConfig)
    localisation: LocaliserConfig = Field(default_factory=LocaliserConfig)

    def to_json(self) -> str:
        return self.model_dump_json(indent=1)


def load_config(path: str | Path | None, overrides: dict[str, Any] | None = None) -> TreelocConfig:
    """Read a JSON (or YAML, if PyYAML is present) config file; validation errors become one line."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise InputError(p, "no such config file")
        text = p.read_text()
        try:
            if p.suffix in (".yaml", ".yml"):
                import yaml  # type: ignore[import-untyped]

                data = yaml.safe_load(text) or {}
            else:
                data = json.loads(text)
        except Exception as exc:
            raise InputError(p, f"unreadable config ({exc})") from None
    data.update(overrides or {})
    try:
        return TreelocConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise InputError(path or "<config>", f"{where}: {first['msg']}") from None
