"""Typed, bounded configuration sections (after Klipper's ``configfile``).

Every module that owns a physical thing reads its own section through a
:class:`Section`: each getter names the key, its type and its allowed range,
and :meth:`Section.check_unused` rejects every key nobody asked for.  Every
error is a :class:`ConfigError` naming the file, the key path and what is
allowed, so an operator can fix the file without reading code.

    sec = load_yaml_section("config/machines/helix-ref.yaml")
    pitch = sec.getfloat("layer_mm", minval=0.01, maxval=10.0)
    heads = [h for h in sec.getsections("heads")]
    sec.check_unused()
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Iterable, Sequence

import yaml

_SENTINEL = object()


class ConfigError(ValueError):
    """A configuration file or value is wrong. The message says where and what is allowed."""


def _fmt_range(minval, maxval, above=None, below=None) -> str:
    parts = []
    if minval is not None:
        parts.append(f">= {minval}")
    if above is not None:
        parts.append(f"> {above}")
    if maxval is not None:
        parts.append(f"<= {maxval}")
    if below is not None:
        parts.append(f"< {below}")
    return " and ".join(parts) if parts else "any value"


class Section:
    """One mapping of a config file, with typed getters and unknown-key rejection."""

    def __init__(self, data: Any, source: str, path: str = ""):
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: {path or 'top level'} must be a mapping of keys to values, "
                              f"got {type(data).__name__}")
        self.data = data
        self.source = str(source)
        self.path = path
        self._used: set[str] = set()
        self._children: list[Section] = []

    # -- helpers -------------------------------------------------------------
    def where(self, key: str | None = None) -> str:
        p = self.path
        if key is not None:
            p = f"{p}.{key}" if p else key
        return f"{self.source}: {p}" if p else self.source

    def error(self, key: str | None, msg: str) -> ConfigError:
        return ConfigError(f"{self.where(key)}: {msg}")

    def has(self, key: str) -> bool:
        return key in self.data

    def keys(self) -> list[str]:
        return list(self.data.keys())

    def _raw(self, key: str, default):
        self._used.add(key)
        if key in self.data and self.data[key] is not None:
            return self.data[key]
        if default is _SENTINEL:
            raise self.error(key, "is required but missing")
        return default

    def _check_range(self, key, value, minval, maxval, above, below):
        if ((minval is not None and value < minval) or (maxval is not None and value > maxval)
                or (above is not None and value <= above) or (below is not None and value >= below)):
            raise self.error(key, f"value {value!r} is out of range; allowed: "
                                  f"{_fmt_range(minval, maxval, above, below)}")

    # -- typed getters ---------------------------------------------------------
    def get(self, key: str, default=_SENTINEL):
        return self._raw(key, default)

    def getstr(self, key: str, default=_SENTINEL, choices: Sequence[str] | None = None) -> str:
        v = self._raw(key, default)
        if v is None:
            return v
        if not isinstance(v, str):
            raise self.error(key, f"must be a string, got {type(v).__name__} {v!r}")
        if choices is not None and v not in choices:
            raise self.error(key, f"value {v!r} is not one of: {', '.join(map(str, choices))}")
        return v

    def getchoice(self, key: str, choices: dict | Sequence, default=_SENTINEL):
        v = self._raw(key, default)
        if isinstance(choices, dict):
            if v not in choices:
                raise self.error(key, f"value {v!r} is not one of: {', '.join(map(str, choices))}")
            return choices[v]
        if v not in choices:
            raise self.error(key, f"value {v!r} is not one of: {', '.join(map(str, choices))}")
        return v

    def getbool(self, key: str, default=_SENTINEL) -> bool:
        v = self._raw(key, default)
        if not isinstance(v, bool):
            raise self.error(key, f"must be true or false, got {v!r}")
        return v

    def getint(self, key: str, default=_SENTINEL, minval=None, maxval=None) -> int:
        v = self._raw(key, default)
        if v is None:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            else:
                raise self.error(key, f"must be a whole number, got {type(v).__name__} {v!r}")
        self._check_range(key, v, minval, maxval, None, None)
        return v

    def getfloat(self, key: str, default=_SENTINEL, minval=None, maxval=None,
                 above=None, below=None) -> float:
        v = self._raw(key, default)
        if v is None:
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.error(key, f"must be a number, got {type(v).__name__} {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.error(key, f"must be a finite number, got {v!r}")
        self._check_range(key, v, minval, maxval, above, below)
        return v

    def getlist(self, key: str, default=_SENTINEL, item=None, minlen=0, maxlen=None) -> list:
        """A list; ``item`` converts/validates each element: callable(value, where) -> value."""
        v = self._raw(key, default)
        if v is None:
            return v
        if not isinstance(v, (list, tuple)):
            raise self.error(key, f"must be a list, got {type(v).__name__} {v!r}")
        if len(v) < minlen or (maxlen is not None and len(v) > maxlen):
            raise self.error(key, f"must have between {minlen} and {maxlen if maxlen is not None else 'any number of'} "
                                  f"items, has {len(v)}")
        if item is None:
            return list(v)
        return [item(x, self.where(f"{key}[{i}]")) for i, x in enumerate(v)]

    def getfloatlist(self, key, default=_SENTINEL, minval=None, maxval=None, minlen=0, maxlen=None):
        def conv(x, where):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
                raise ConfigError(f"{where}: must be a finite number, got {x!r}")
            x = float(x)
            if (minval is not None and x < minval) or (maxval is not None and x > maxval):
                raise ConfigError(f"{where}: value {x!r} is out of range; allowed: {_fmt_range(minval, maxval)}")
            return x
        return self.getlist(key, default, item=conv, minlen=minlen, maxlen=maxlen)

    def getintlist(self, key, default=_SENTINEL, minval=None, maxval=None, minlen=0, maxlen=None):
        def conv(x, where):
            if isinstance(x, bool) or not isinstance(x, int):
                raise ConfigError(f"{where}: must be a whole number, got {x!r}")
            if (minval is not None and x < minval) or (maxval is not None and x > maxval):
                raise ConfigError(f"{where}: value {x!r} is out of range; allowed: {_fmt_range(minval, maxval)}")
            return x
        return self.getlist(key, default, item=conv, minlen=minlen, maxlen=maxlen)

    def getsection(self, key: str, default=_SENTINEL) -> "Section":
        v = self._raw(key, {} if default is _SENTINEL else default)
        if default is _SENTINEL and key not in self.data:
            raise self.error(key, "is required but missing")
        child = Section(v, self.source, f"{self.path}.{key}" if self.path else key)
        self._children.append(child)
        return child

    def getsections(self, key: str, default=_SENTINEL, minlen=0, maxlen=None) -> list["Section"]:
        v = self.getlist(key, default, minlen=minlen, maxlen=maxlen)
        out = []
        for i, d in enumerate(v or []):
            child = Section(d, self.source, f"{self.path}.{key}[{i}]" if self.path else f"{key}[{i}]")
            self._children.append(child)
            out.append(child)
        return out

    def check_unused(self, recursive: bool = True) -> None:
        """Reject keys nobody read: a typo must not be silently ignored."""
        unknown = [k for k in self.data if k not in self._used]
        if unknown:
            known = sorted(self._used)
            raise ConfigError(f"{self.where()}: unknown key(s) {', '.join(map(repr, unknown))}; "
                              f"known keys here: {', '.join(known) if known else '(none)'}")
        if recursive:
            for c in self._children:
                c.check_unused(True)


def load_yaml(path: str | os.PathLike) -> Any:
    """Parse a YAML file; every failure is a ConfigError naming the file (and line, where YAML knows it)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        loc = f" line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e)
        raise ConfigError(f"{p}:{loc}: not valid YAML: {problem}") from None


def load_yaml_section(path: str | os.PathLike) -> Section:
    return Section(load_yaml(path), str(path))


def config_dir() -> Path:
    """Folder with shipped profiles: $HELIXHOST_CONFIG_DIR, else the package's ``config/``."""
    env = os.environ.get("HELIXHOST_CONFIG_DIR")
    if env:
        return Path(env)
    from importlib.resources import files
    return Path(str(files("helixhost.profiles")))


def resolve_profile(kind: str, name_or_path: str | os.PathLike) -> Path:
    """Find ``config/<kind>/<name>.yaml`` for a bare name, or take a path as it is."""
    s = str(name_or_path)
    p = Path(s)
    if p.suffix in (".yaml", ".yml") or os.sep in s or p.exists():
        if not p.exists():
            raise ConfigError(f"{p}: {kind[:-1] if kind.endswith('s') else kind} profile file not found")
        return p
    cand = config_dir() / kind / f"{s}.yaml"
    if cand.exists():
        return cand
    avail = sorted(q.stem for q in (config_dir() / kind).glob("*.yaml"))
    raise ConfigError(f"no {kind[:-1]} profile named {s!r}; available: {', '.join(avail) or '(none)'} "
                      f"in {config_dir() / kind}, or give a path to a .yaml file")


def available_profiles(kind: str) -> list[str]:
    return sorted(q.stem for q in (config_dir() / kind).glob("*.yaml"))


def ensure_iterable(x) -> Iterable:
    return x if isinstance(x, (list, tuple)) else [x]
