"""The resolved configuration of a run: one frozen dataclass per stage, composed in :class:`RunConfig`.

``RunConfig.to_dict()`` is what ``prago_run.json`` records; :func:`from_dict` reads it back, so a run is
repeated from its own output (``prago run --config OUT/prago_run.json``, :func:`load_config`). Any field is
set from the command line with ``--set stage.key=value`` (:func:`apply_overrides`). Values are checked against
the field's type (enum-typed ``method`` fields take one of their names), and a bad key or value is one line.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prago_cli.errors import EXIT_USAGE, InputError, PragoError
from prago_cli.io.boxes import BoxesConfig
from prago_cli.io.cameras import CamerasConfig
from prago_cli.networks.apply import NetworksConfig
from prago_cli.stages.box_association import BoxAssociationConfig
from prago_cli.stages.bundle_adjustment import BundleAdjustConfig
from prago_cli.stages.registration import RegistrationConfig
from prago_cli.stages.features import FeaturesConfig, MatchingConfig
from prago_cli.stages.pairs import PairsConfig
from prago_cli.stages.planar import PlanarConfig
from prago_cli.stages.rotation_averaging import RotationAveragingConfig
from prago_cli.stages.translation_averaging import BataConfig, PointPositioningConfig
from prago_cli.stages.triangulation import TriangulationConfig
from prago_cli.stages.two_view import TwoViewConfig
from prago_cli.stages.view_graph import ViewGraphConfig


class ConfigError(PragoError):
    """A configuration key or value that does not exist or does not fit its field (exit code 2)."""

    exit_code = EXIT_USAGE


@dataclass(frozen=True)
class RunConfig:
    seed: int = 0
    num_threads: int = 2
    boxes: BoxesConfig = field(default_factory=BoxesConfig)
    cameras: CamerasConfig = field(default_factory=CamerasConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    pairs: PairsConfig = field(default_factory=PairsConfig)
    box_association: BoxAssociationConfig = field(default_factory=BoxAssociationConfig)
    two_view: TwoViewConfig = field(default_factory=TwoViewConfig)
    planar: PlanarConfig = field(default_factory=PlanarConfig)
    view_graph: ViewGraphConfig = field(default_factory=ViewGraphConfig)
    rotation: RotationAveragingConfig = field(default_factory=RotationAveragingConfig)
    translation: BataConfig = field(default_factory=BataConfig)
    positioning: PointPositioningConfig = field(default_factory=PointPositioningConfig)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    bundle_adjust: BundleAdjustConfig = field(default_factory=BundleAdjustConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    networks: NetworksConfig = field(default_factory=NetworksConfig)

    def __post_init__(self) -> None:
        if self.seed < 0:  # numpy's generators take no negative seed
            raise ConfigError(f"seed: {self.seed} is negative; a seed is 0 or more")
        if self.bundle_adjust.enabled and self.bundle_adjust.clean_tracks:
            raise ConfigError("--bundle-adjust and --clean-tracks exclude each other: the first writes the adjusted poses, "
                              "the second prago's own poses with the adjusted tracks")

    def to_dict(self) -> dict[str, Any]:
        return _to_jsonable(self)

    def replace(self, **changes: Any) -> "RunConfig":
        """Copy with some stage configs (or fields) replaced; ``stage=dict`` updates fields of a stage.

        Values are coerced to the field's type (``"irls"`` becomes ``RotationMethod.IRLS``); an unknown field
        or a value that does not fit raises :class:`ConfigError`.
        """
        kw: dict[str, Any] = {}
        for key, value in changes.items():
            if key not in _FIELDS:
                raise ConfigError(f"unknown config section or field {key!r}")
            current = getattr(self, key)
            if dataclasses.is_dataclass(current) and isinstance(value, dict):
                kw[key] = _replace_stage(key, current, value)
            else:
                kw[key] = value if dataclasses.is_dataclass(value) else coerce(_FIELDS[key], value, key)
        return dataclasses.replace(self, **kw)


_FIELDS: dict[str, Any] = {}  # RunConfig's field name -> type (filled below)


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _replace_stage(section: str, current: Any, values: dict[str, Any]):
    hints = _hints(type(current))
    unknown = sorted(set(values) - set(hints))
    if unknown:
        raise ConfigError(f"unknown {section} option {unknown[0]!r} (known: {', '.join(sorted(hints))})")
    coerced = {k: coerce(hints[k], v, f"{section}.{k}") for k, v in values.items()}
    try:
        return dataclasses.replace(current, **coerced)
    except ValueError as err:  # a stage config's own check (its __post_init__): a bad value, not a crash
        raise ConfigError(f"{section}.{', '.join(sorted(coerced))}: {err}") from None


def coerce(hint: Any, value: Any, name: str, from_text: bool = False) -> Any:
    """``value`` as the field type ``hint`` (JSON values, or strings with ``from_text``); raises
    :class:`ConfigError` naming the field when it does not fit."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and (value is None or (from_text and str(value).lower() in ("none", "null", ""))):
            return None
        others = [a for a in args if a is not type(None)]
        errors = []
        for a in others:
            try:
                return coerce(a, value, name, from_text)
            except ConfigError as err:
                errors.append(err)
        raise errors[0]
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            raise ConfigError(f"{name}: {_show(value)} is not one of {', '.join(m.value for m in hint)}") from None
    if hint is bool:
        if isinstance(value, bool):
            return value
        if from_text and str(value).lower() in _BOOL_WORDS:
            return _BOOL_WORDS[str(value).lower()]
        raise ConfigError(f"{name}: {_show(value)} is not true or false")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if from_text:
            try:
                return int(str(value))
            except ValueError:
                pass
        raise ConfigError(f"{name}: {_show(value)} is not an integer")
    if hint is float:
        try:
            out = float(value) if (from_text or (isinstance(value, (int, float)) and not isinstance(value, bool))) else None
        except (ValueError, OverflowError):
            out = None
        if out is None or not math.isfinite(out):
            raise ConfigError(f"{name}: {_show(value)} is not a finite number")
        return out
    if hint is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{name}: {_show(value)} is not a string")
    if hint is Path:
        if isinstance(value, (str, Path)) and str(value):
            return Path(value)
        raise ConfigError(f"{name}: {_show(value)} is not a path")
    if origin is tuple:
        items = [v for v in str(value).split(",") if v.strip()] if from_text and isinstance(value, str) else value
        if not isinstance(items, (list, tuple)):
            raise ConfigError(f"{name}: {_show(value)} is not a list")
        inner = args[0] if args else Any
        return tuple(coerce(inner, v, name, from_text) for v in items)
    return value


_BOOL_WORDS = {"true": True, "false": False, "1": True, "0": False, "yes": True, "no": False, "on": True, "off": False}


def _show(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _to_jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (tuple, list)):
        return [_to_jsonable(x) for x in obj]
    return obj


def from_dict(data: dict[str, Any]) -> RunConfig:
    """Inverse of :meth:`RunConfig.to_dict` (fields left out keep their defaults; unknown keys and values
    that do not fit raise :class:`ConfigError`)."""
    if not isinstance(data, dict):
        raise ConfigError("a configuration is a JSON object")
    cfg = RunConfig()
    for key, value in data.items():
        if key not in _FIELDS:
            raise ConfigError(f"unknown config section or field {key!r}")
        if dataclasses.is_dataclass(getattr(cfg, key)) and not isinstance(value, dict):
            raise ConfigError(f"{key}: expected an object of options")
    return cfg.replace(**data)


def load_config(path: Path) -> RunConfig:
    """The configuration recorded in a ``prago_run.json`` (its ``config``), or a JSON file holding a
    configuration itself. Raises :class:`~prago_cli.errors.InputError` naming the file."""
    from prago_cli.io.untrusted import parse_json

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("config file not found", path=path) from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the config file: {getattr(err, 'strerror', None) or err}", path=path) from None
    data = parse_json(text, path, "the config file")  # one line for any JSON failure; duplicated keys refused
    if isinstance(data, dict) and data.get("format") == "prago-run/1":
        data = data.get("config")
    try:
        return from_dict(data)
    except ConfigError as err:
        raise InputError(str(err), path=path) from None


def apply_overrides(cfg: RunConfig, items: list[str] | tuple[str, ...]) -> RunConfig:
    """``--set`` items, ``stage.key=value`` (or ``seed=3`` for a top-level field), applied in order.

    Raises :class:`ConfigError` (exit code 2) with one line for a malformed item, an unknown key or a value
    that does not fit the field (``--set two_view.method=foo``)."""
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {_show(item)}: expected STAGE.KEY=VALUE")
        section, dot, name = key.strip().partition(".")
        if section not in _FIELDS:
            raise ConfigError(f"--set {key}: unknown config section {section!r} (known: {', '.join(_FIELDS)})")
        current = getattr(cfg, section)
        if dataclasses.is_dataclass(current):
            hints = _hints(type(current))
            if not dot or name not in hints:
                raise ConfigError(f"--set {key}: unknown {section} option {name!r} (known: {', '.join(sorted(hints))})")
            cfg = cfg.replace(**{section: {name: coerce(hints[name], raw, key, from_text=True)}})
        else:
            if dot:
                raise ConfigError(f"--set {key}: {section} has no options")
            cfg = cfg.replace(**{section: coerce(_FIELDS[section], raw, key, from_text=True)})
    return cfg


_FIELDS.update(_hints(RunConfig))
