"""The search space of ``stereo tune``: candidate values for config keys.

Owns the space file (YAML: for each config key, dotted or nested, a list of
values or a range ``{from, to, step}``), its validation (every value is
checked by :meth:`stereo.config.Config.replace`, so an unknown key or an
out-of-range value fails before any run, naming the file and the key) and
the grid of its points (:class:`SearchSpace`).

Example::

    matching.window: [7, 9, 11, 15]
    matching.min_score: {from: 0.5, to: 0.9, step: 0.1}   # 0.5, 0.6, ..., 0.9
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from stereo.config import Config, read_yaml
from stereo.errors import ConfigError

RANGE_KEYS = ("from", "to", "step")
MAX_VALUES_PER_KEY = 1000
# A range's end is included when within this fraction of a step (0.5 + 4 * 0.1 is 0.9000000000000001).
_END_TOLERANCE = 1e-9
_DIGITS = 12  # range values are rounded to this many decimals


@dataclass(frozen=True)
class SearchSpace:
    """Candidate values by dotted config key, in the file's order.

    The grid's point ``i`` takes the values of the mixed-radix digits of
    ``i``, the first key varying slowest.
    """

    values: dict[str, tuple]
    source: str = "<space>"

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.values)

    @property
    def size(self) -> int:
        """Number of points of the grid."""
        return math.prod(len(v) for v in self.values.values())

    def point(self, index: int) -> dict[str, Any]:
        """The overrides ``{dotted key: value}`` of grid point ``index``."""
        if not 0 <= index < self.size:
            raise IndexError(f"grid point {index} is outside 0..{self.size - 1}")
        chosen = {}
        for key in reversed(self.keys):
            index, digit = divmod(index, len(self.values[key]))
            chosen[key] = self.values[key][digit]
        return {key: chosen[key] for key in self.keys}


def _range_values(spec: Mapping, source: str, key: str) -> tuple:
    missing = [k for k in RANGE_KEYS if k not in spec]
    extra = [k for k in spec if k not in RANGE_KEYS]
    if missing or extra:
        raise ConfigError(f"{source}: {key}: a range needs exactly the keys from, to, step"
                          + (f"; missing {', '.join(missing)}" if missing else "")
                          + (f"; unknown {', '.join(map(str, extra))}" if extra else ""))
    lo, hi, step = (spec[k] for k in RANGE_KEYS)
    for name, value in zip(RANGE_KEYS, (lo, hi, step), strict=True):
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"{source}: {key}.{name}: must be a finite number, got {value!r}")
    if step <= 0:
        raise ConfigError(f"{source}: {key}.step: must be > 0, got {step!r}")
    if hi < lo:
        raise ConfigError(f"{source}: {key}: 'to' ({hi!r}) is below 'from' ({lo!r})")
    count = math.floor((hi - lo) / step + _END_TOLERANCE) + 1
    if count > MAX_VALUES_PER_KEY:
        raise ConfigError(f"{source}: {key}: the range has {count} values, more than {MAX_VALUES_PER_KEY}; "
                          "use a larger step")
    if all(isinstance(v, int) for v in (lo, hi, step)):
        return tuple(lo + i * step for i in range(count))
    return tuple(round(lo + i * step, _DIGITS) for i in range(count))


def _leaves(data: Mapping, source: str, prefix: str = "") -> dict[str, tuple]:
    """``{dotted key: values}`` of a (possibly nested) space mapping."""
    found: dict[str, tuple] = {}
    for name, spec in data.items():
        if not isinstance(name, str):
            raise ConfigError(f"{source}: keys must be strings, got {name!r}")
        key = f"{prefix}{name}"
        if isinstance(spec, Mapping) and any(k in spec for k in RANGE_KEYS):
            values = _range_values(spec, source, key)
        elif isinstance(spec, Mapping):
            nested = _leaves(spec, source, key + ".")
            if not nested:
                raise ConfigError(f"{source}: {key}: empty; expected config keys with lists of values")
            clash = next((k for k in nested if k in found), None)
            if clash is not None:
                raise ConfigError(f"{source}: {clash}: given twice")
            found.update(nested)
            continue
        elif isinstance(spec, list):
            if not spec:
                raise ConfigError(f"{source}: {key}: the list of values is empty")
            values = tuple(spec)
        else:
            raise ConfigError(f"{source}: {key}: expected a list of values or a range {{from, to, step}}, "
                              f"got {spec!r}")
        if key in found:
            raise ConfigError(f"{source}: {key}: given twice")
        if len(set(map(repr, values))) != len(values):
            raise ConfigError(f"{source}: {key}: a value is listed twice in {list(values)!r}")
        found[key] = values
    return found


def parse_space(data: Any, source: str = "<space>", base: Config | None = None) -> SearchSpace:
    """A :class:`SearchSpace` from the parsed YAML ``data``, every value
    checked against the config schema over ``base`` (default: the defaults).
    Raises :class:`ConfigError` naming ``source`` and the key."""
    if not isinstance(data, Mapping) or not data:
        raise ConfigError(f"{source}: expected a mapping of config keys to lists of values, e.g. "
                          "matching.window: [7, 9, 11]")
    values = _leaves(data, source)
    base = base or Config()
    for key, candidates in values.items():
        for value in candidates:
            base.replace({key: value}, source=source)
    return SearchSpace(values, source)


def load_space(path, base: Config | None = None) -> SearchSpace:
    """Read and check a space file (see the module docstring)."""
    return parse_space(read_yaml(path, "the search space file"), str(path), base)
