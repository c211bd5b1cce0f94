"""Typed dataclass configs: named profiles, to/from dicts, YAML files and dotted overrides.

A config is a (nested) dataclass. Each kind of config (training, localization, the privacy
audit, the generated rooms) keeps its named variants in one :class:`Profiles` registry; the
CLI reads the names from there. ``apply_overrides(cfg, {"geometry.iterations": "300"})``
returns a copy with the field changed and the string coerced to the field's type; an
unknown key or a value of the wrong type raises ``InputError`` naming the key.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Generic, TypeVar

from gsffs.errors import InputError

T = TypeVar("T")


class Profiles(Generic[T]):
    """Named configs of one kind: ``PROFILES["cpu"]`` builds a fresh config every time (so a
    caller may change it), ``list(PROFILES)`` are the names, in registration order.

    Register a builder with ``@PROFILES.register("name", "one line on what it is for")``.
    """

    def __init__(self, what: str) -> None:
        self.what = what  # "training profile", "localization profile", ...
        self._builders: dict[str, Callable[[], T]] = {}
        self._docs: dict[str, str] = {}

    def register(self, name: str, doc: str) -> Callable[[Callable[[], T]], Callable[[], T]]:
        def add(builder: Callable[[], T]) -> Callable[[], T]:
            if name in self._builders:
                raise ValueError(f"{self.what} {name!r} is registered twice")
            self._builders[name], self._docs[name] = builder, doc
            return builder

        return add

    def __getitem__(self, name: str) -> T:
        if name not in self._builders:
            raise InputError(f"unknown {self.what} {name!r}; choose one of {list(self)}")
        return self._builders[name]()

    def __contains__(self, name: object) -> bool:
        return name in self._builders

    def __iter__(self) -> Iterator[str]:
        return iter(self._builders)

    def __len__(self) -> int:
        return len(self._builders)

    def describe(self) -> str:
        """One line per profile, ``name: what it is for`` (for help texts)."""
        return "; ".join(f"{name}: {doc}" for name, doc in self._docs.items())


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def _coerce(value: Any, kind: Any, key: str) -> Any:
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if origin is typing.Union or origin is types.UnionType:
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except InputError:
                continue
        raise InputError(f"config key {key!r}: {value!r} is not a {kind}")
    if origin in (list, tuple):
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        inner = args[0] if args else str
        return origin(_coerce(v, inner, key) for v in value)
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("0", "false", "no", "off"):
            return False
        raise InputError(f"config key {key!r}: {value!r} is not a boolean")
    if kind in (int, float, str):
        if kind is int and isinstance(value, float) and not value.is_integer():
            raise InputError(f"config key {key!r}: {value!r} is not an integer")
        try:
            if kind is int and isinstance(value, str):
                return int(float(value)) if float(value).is_integer() else int(value)
            return kind(value)
        except (TypeError, ValueError):
            raise InputError(f"config key {key!r}: {value!r} is not a {kind.__name__}") from None
    return value


def apply_overrides(cfg: T, overrides: dict[str, Any]) -> T:
    """A copy of ``cfg`` with dotted keys (``"geometry.iterations"``) set, types coerced."""
    for key, value in overrides.items():
        cfg = _set(cfg, key.split("."), value, key)
    return cfg


def _set(cfg: Any, parts: list[str], value: Any, key: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    name = parts[0]
    if name not in fields:
        raise InputError(f"unknown config key {key!r} (known here: {', '.join(fields)})")
    current = getattr(cfg, name)
    if len(parts) > 1:
        if not dataclasses.is_dataclass(current):
            raise InputError(f"config key {key!r}: {name!r} has no sub-keys")
        return dataclasses.replace(cfg, **{name: _set(current, parts[1:], value, key)})
    if dataclasses.is_dataclass(current):
        if not isinstance(value, dict):
            raise InputError(f"config key {key!r} is a section; give a mapping")
        return dataclasses.replace(cfg, **{name: apply_overrides(current, value)})
    hints = typing.get_type_hints(type(cfg))
    return dataclasses.replace(cfg, **{name: _coerce(value, hints[name], key)})


def flatten(mapping: dict, prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1}."""
    out: dict[str, Any] = {}
    for k, v in mapping.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def load_yaml_overrides(path: str | Path) -> dict[str, Any]:
    """A YAML file of (nested) config values -> dotted overrides."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise InputError("config file not found", path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise InputError(f"not valid YAML ({exc})", path) from None
    if not isinstance(data, dict):
        raise InputError("the top level must be a mapping of config keys", path)
    return flatten(data)


def parse_set_args(items: list[str]) -> dict[str, str]:
    """['a.b=1', 'c=x'] -> {'a.b': '1', 'c': 'x'}."""
    out = {}
    for item in items:
        if "=" not in item:
            raise InputError(f"--set expects key=value, got {item!r}")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def from_dict(kind: type[T], data: dict) -> T:
    """Rebuild a config dataclass from ``to_dict`` output (e.g. a checkpoint's JSON)."""
    return apply_overrides(kind(), flatten(data))
