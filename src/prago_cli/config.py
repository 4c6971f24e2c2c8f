"""The resolved configuration of a run: one frozen dataclass per stage, composed in :class:`RunConfig`.

``RunConfig.to_dict()`` is what ``prago_run.json`` records; :func:`from_dict` reads it back, so a run
can be repeated from its own output.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prago_cli.box_association import BoxAssociationConfig
from prago_cli.bundle_adjustment import BundleAdjustConfig
from prago_cli.features import FeaturesConfig, MatchingConfig
from prago_cli.io.boxes import BoxesConfig
from prago_cli.io.cameras import CamerasConfig
from prago_cli.networks.apply import NetworksConfig
from prago_cli.rotation_averaging import RotationAveragingConfig
from prago_cli.translation_averaging import BataConfig, PointPositioningConfig
from prago_cli.triangulation import TriangulationConfig
from prago_cli.two_view import TwoViewConfig
from prago_cli.view_graph import ViewGraphConfig


@dataclass(frozen=True)
class RunConfig:
    seed: int = 0
    num_threads: int = 2
    boxes: BoxesConfig = field(default_factory=BoxesConfig)
    cameras: CamerasConfig = field(default_factory=CamerasConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    box_association: BoxAssociationConfig = field(default_factory=BoxAssociationConfig)
    two_view: TwoViewConfig = field(default_factory=TwoViewConfig)
    view_graph: ViewGraphConfig = field(default_factory=ViewGraphConfig)
    rotation: RotationAveragingConfig = field(default_factory=RotationAveragingConfig)
    translation: BataConfig = field(default_factory=BataConfig)
    positioning: PointPositioningConfig = field(default_factory=PointPositioningConfig)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    bundle_adjust: BundleAdjustConfig = field(default_factory=BundleAdjustConfig)
    networks: NetworksConfig = field(default_factory=NetworksConfig)

    def to_dict(self) -> dict[str, Any]:
        return _to_jsonable(self)

    def replace(self, **changes: Any) -> "RunConfig":
        """Copy with some stage configs (or fields) replaced; ``stage=dict`` updates fields of a stage."""
        kw: dict[str, Any] = {}
        for key, value in changes.items():
            current = getattr(self, key)
            if dataclasses.is_dataclass(current) and isinstance(value, dict):
                kw[key] = dataclasses.replace(current, **value)
            else:
                kw[key] = value
        return dataclasses.replace(self, **kw)


def _to_jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (tuple, list)):
        return [_to_jsonable(x) for x in obj]
    return obj


def from_dict(data: dict[str, Any]) -> RunConfig:
    """Inverse of :meth:`RunConfig.to_dict` (unknown keys are an error)."""
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(RunConfig):
        if f.name not in data:
            continue
        value = data[f.name]
        default = getattr(RunConfig(), f.name)
        if dataclasses.is_dataclass(default):
            names = {g.name for g in dataclasses.fields(default)}
            unknown = set(value) - names
            if unknown:
                raise ValueError(f"unknown {f.name} options: {sorted(unknown)}")
            sub = {}
            for g in dataclasses.fields(default):
                if g.name in value:
                    v = value[g.name]
                    cur = getattr(default, g.name)
                    if isinstance(cur, tuple) or (v is not None and isinstance(v, list)):
                        v = tuple(v)
                    if g.name.endswith("_file") and v is not None:
                        v = Path(v)
                    sub[g.name] = v
            kw[f.name] = dataclasses.replace(default, **sub)
        else:
            kw[f.name] = value
    unknown = set(data) - {f.name for f in dataclasses.fields(RunConfig)}
    if unknown:
        raise ValueError(f"unknown config sections: {sorted(unknown)}")
    return RunConfig(**kw)
