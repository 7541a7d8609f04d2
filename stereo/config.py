"""The typed configuration: frozen dataclasses, each validated when it is made.

Owns the schema of every tunable (one dataclass per section, each field with
its range, checked in the section's ``__post_init__``), loading from YAML with
a one-line error naming the file and the dotted key, and merging overrides (a
config file, then a pair's ``pair.yaml``). Each stage takes its section.
``configs/default.yaml`` mirrors the defaults here, key for key, with comments;
a test keeps the two equal. The package ships the same file as
``stereo/data/default.yaml`` (:func:`default_config_text`, what ``stereo
config --defaults`` prints: an installed package has no ``configs/``); a
test keeps the two copies identical.
"""

from __future__ import annotations

import dataclasses
import math
from importlib import resources
import re
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import yaml

from stereo.errors import ConfigError

Check = Callable[[Any], str | None]


def _odd_at_least(lo: int) -> Check:
    return lambda v: None if v >= lo and v % 2 == 1 else f"must be an odd integer >= {lo}"


def _at_least(lo: float) -> Check:
    return lambda v: None if v >= lo else f"must be >= {lo}"


def _greater(lo: float) -> Check:
    return lambda v: None if v > lo else f"must be > {lo}"


def _between(lo: float, hi: float) -> Check:
    return lambda v: None if lo <= v <= hi else f"must be between {lo} and {hi}"


def _open_between(lo: float, hi: float) -> Check:
    return lambda v: None if lo < v < hi else f"must be strictly between {lo} and {hi}"


def _one_of(*choices: Any) -> Check:
    return lambda v: None if v in choices else "must be one of " + ", ".join(map(str, choices))


def _param(default: Any, check: Check | None = None) -> Any:
    return field(default=default, metadata={"check": check})


class _Section:
    """A config section: every field is checked (type and range) in
    ``__post_init__``, so a bad value is refused however the object is made
    (from YAML, or in Python: ``MatchingConfig(window=4)``); an integer given
    for a float field becomes a float."""

    section: ClassVar[str]

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            value, problem = _checked(getattr(self, f.name), hints[f.name], f.metadata.get("check"))
            if problem is not None:
                raise ConfigError(f"{self.section}.{f.name}: {problem}")
            object.__setattr__(self, f.name, value)


@dataclass(frozen=True)
class MatchingConfig(_Section):
    """Hierarchical correlation matching (002 sections 2, 2.1 and 3)."""

    section: ClassVar[str] = "matching"

    window: int = _param(9, _odd_at_least(3))
    min_score: float = _param(0.6, _open_between(-1.0, 1.0))
    lr_tolerance: float = _param(1.0, _greater(0.0))
    min_texture: float = _param(0.003, _at_least(0.0))
    grid_step: int = _param(2, _at_least(1))
    pyramid_min_size: int = _param(64, _at_least(16))
    interest_cell: int = _param(32, _at_least(4))
    interest_per_cell: int = _param(4, _at_least(1))
    search_radius: int = _param(5, _at_least(1))
    retries: int = _param(4, _at_least(0))
    fill_points_px: int = _param(3, _at_least(0))
    second_pass_sigma: float = _param(1.5, _at_least(0.0))
    discontinuity_window: int = _param(5, lambda v: None if v == 0 or (v >= 3 and v % 2 == 1)
                                       else "must be 0 (off) or an odd integer >= 3")
    discontinuity_px: float = _param(1.0, _greater(0.0))
    discontinuity_p1: float = _param(0.15, _at_least(0.0))
    discontinuity_p2: float = _param(0.8, _at_least(0.0))
    discontinuity_bin_px: int = _param(500_000, _at_least(0))
    discontinuity_cost: str = _param("census", _one_of("census", "ncc"))
    discontinuity_refine_window: int = _param(9, lambda v: None if v == 0 or (v >= 3 and v % 2 == 1)
                                              else "must be 0 (off) or an odd integer >= 3")
    window_shape_sigma: float = _param(0.0, _at_least(0.0))
    lsq_sigma: float = _param(0.0, _at_least(0.0))


@dataclass(frozen=True)
class GeometryConfig(_Section):
    """Robust estimation of M_I and Q (002 sections 2.1 to 2.3)."""

    section: ClassVar[str] = "geometry"

    ransac_threshold_px: float = _param(1.0, _greater(0.0))
    ransac_confidence: float = _param(0.999, _open_between(0.0, 1.0))
    ransac_max_iters: int = _param(10000, _at_least(1))
    seed: int = _param(0, _at_least(0))


@dataclass(frozen=True)
class GcpConfig(_Section):
    """Absolute orientation from ground control points (002 section 2.5)."""

    section: ClassVar[str] = "gcp"

    reject_blunders: bool = _param(False)
    blunder_factor: float = _param(5.0, _greater(1.0))
    refine_with_matches: bool = _param(True)


@dataclass(frozen=True)
class DemConfig(_Section):
    """The elevation grid."""

    section: ClassVar[str] = "dem"

    resolution: float | None = _param(None, _greater(0.0))
    fill_max_px: int = _param(12, _at_least(0))
    edge_fill_px: int = _param(6, _at_least(0))
    median_px: int = _param(5, _one_of(0, 3, 5))
    smooth_sigma: float = _param(0.0, _at_least(0.0))


@dataclass(frozen=True)
class IoConfig(_Section):
    """Reading the inputs."""

    section: ClassVar[str] = "io"

    max_pixels: int = _param(400_000_000, _at_least(1))


@dataclass(frozen=True)
class TilingConfig(_Section):
    """Matching a pair too large to hold by tiles (:mod:`stereo.match.tiled`)."""

    section: ClassVar[str] = "tiling"

    tile_px: int = _param(0, lambda v: None if v == 0 or v >= MIN_TILE_PX else f"must be 0 or >= {MIN_TILE_PX}")
    max_memory_gb: float | None = _param(None, _greater(0.0))


# The smallest tile: below it the margins are most of the tile.
MIN_TILE_PX = 64


@dataclass(frozen=True)
class Config:
    """Every tunable of a run, one section per pipeline stage."""

    matching: MatchingConfig = field(default_factory=MatchingConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    gcp: GcpConfig = field(default_factory=GcpConfig)
    dem: DemConfig = field(default_factory=DemConfig)
    io: IoConfig = field(default_factory=IoConfig)
    tiling: TilingConfig = field(default_factory=TilingConfig)

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            if not isinstance(getattr(self, f.name), hints[f.name]):
                raise ConfigError(f"{f.name}: must be a {hints[f.name].__name__}, got {getattr(self, f.name)!r}")

    def replace(self, overrides: Mapping[str, Any], source: str = "<overrides>") -> Config:
        """A copy with ``overrides`` (nested mapping or dotted keys) applied."""
        return _build(Config, _merge(asdict(self), _nest(overrides, source), source), source, "")


def asdict(config: Config) -> dict[str, Any]:
    """The config as a nested plain dict (YAML-ready)."""
    return dataclasses.asdict(config)


def default_config_text() -> str:
    """The commented default config file, as the package ships it."""
    return resources.files("stereo").joinpath("data", "default.yaml").read_text(encoding="utf-8")


def load_config(path: str | Path | None = None) -> Config:
    """Load a YAML config file over the defaults; ``None`` gives the defaults.

    Raises :class:`ConfigError` naming the file and dotted key of the first
    unknown key, wrong type or out-of-range value.
    """
    if path is None:
        return Config()
    data = read_yaml(path, "config file")
    if data is None:
        data = {}
    return Config().replace(data, str(path))


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, reading the floats of YAML 1.2 that YAML 1.1 reads as strings."""


# YAML 1.2's floats (core schema) with a fraction or an exponent: YAML 1.1
# wants a dot and a signed exponent, so it reads 1e6 and 1.0e6 as strings.
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:(?:\.[0-9]+|[0-9]+\.[0-9]*)(?:[eE][-+]?[0-9]+)?|[0-9]+[eE][-+]?[0-9]+)$"),
    list("-+.0123456789"),
)


def read_yaml(path: str | Path, what: str) -> Any:
    """The YAML document of the file ``path`` (None when it is empty), ``what``
    naming the file in the messages ("config file").

    Floats are read as YAML 1.2 does (``1e6``, ``1.0e6``). Raises
    :class:`ConfigError` naming the file: it cannot be read, is not UTF-8
    text, or is not valid YAML (with the line).
    """
    source = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(f"{source}: cannot read {what} ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{source}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})") from None
    try:
        return yaml.load(text, Loader=_Loader)  # noqa: S506 (a SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}:" if mark is not None else ""
        raise ConfigError(f"{source}:{where} not valid YAML") from None


def _nest(overrides: Mapping[str, Any], source: str) -> dict[str, Any]:
    """Turn ``{"matching.window": 9}`` into ``{"matching": {"window": 9}}``."""
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"{source}: expected a mapping of config keys, got {type(overrides).__name__}")
    nested: dict[str, Any] = {}
    for key, value in overrides.items():
        if not isinstance(key, str):
            raise ConfigError(f"{source}: config keys must be strings, got {key!r}")
        head, _, rest = key.partition(".")
        if rest:
            value = _nest({rest: value}, source)
        if isinstance(value, Mapping) and isinstance(nested.get(head), Mapping):
            value = _merge(nested[head], value, source)
        nested[head] = value
    return nested


def _merge(base: Mapping[str, Any], over: Mapping[str, Any], source: str) -> dict[str, Any]:
    merged = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = _merge(merged[key], value, source)
        else:
            merged[key] = value
    return merged


def _build(cls: type, data: Mapping[str, Any], source: str, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{source}: {prefix}{key}: unknown key (known here: {known})")
    values = {}
    for name, f in fields.items():
        key = f"{prefix}{name}"
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            sub = data.get(name, {})
            if not isinstance(sub, Mapping):
                raise ConfigError(f"{source}: {key}: must be a mapping of keys, got {sub!r}")
            values[name] = _build(hint, sub, source, key + ".")
        elif name in data:
            values[name] = data[name]
    try:
        return cls(**values)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _checked(value: Any, hint: Any, check: Check | None) -> tuple[Any, str | None]:
    """``value`` as a field of type ``hint`` holds it (an integer for a float
    field becomes a float) and what is wrong with it (None: nothing)."""
    optional = isinstance(hint, types.UnionType) and type(None) in typing.get_args(hint)
    if value is None:
        return None, None if optional else "must not be empty"
    base = next(t for t in typing.get_args(hint) if t is not type(None)) if optional else hint
    if base is bool:
        ok = isinstance(value, bool)
        kind = "true or false"
    elif base is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
        kind = "an integer"
    elif base is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        kind = "a finite number"
        value = float(value) if ok else value
    else:
        ok = isinstance(value, base)
        kind = f"a {base.__name__}"
    if not ok:
        return value, f"must be {kind}, got {value!r}"
    reason = check(value) if check is not None else None
    return value, None if reason is None else f"{reason}, got {value!r}"
