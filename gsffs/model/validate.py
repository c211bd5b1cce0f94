"""Whole-file validation of model files, before anything is built from them.

A file someone shared is checked against a declarative schema of its kind (the schemas live
with the formats, in ``gsffs.model.scene_file``) and every problem becomes ONE
``InputError(problem, path)``; nothing half-loads and no ``KeyError`` / ``RuntimeError`` turns
up later, in the middle of refinement. The pieces:

* :class:`MetaSpec`: a metadata field (dotted key), its JSON type, whether it is required and
  a rule on its value; :meth:`Validator.config` derives the same checks for a config
  dataclass stored in the metadata (``FeatureConfig``, ``EncoderConfig``) from its type hints.
* :class:`TensorSpec`: a tensor's name, dtype class ("float" / "int"), shape pattern of ints
  and symbols (``("N", 3)``; a symbol is bound by the metadata or by the first tensor that
  uses it, and may be restricted to a few values) and value checks (finite, > 0, ...).
* :meth:`Validator.module`: the specs of every tensor in a module's state dict, from a module
  freshly built (on the meta device: no memory) from the config the metadata holds.

Checks run in stages (metadata, then configs, then tensor names / dtypes / shapes, then
values), each raising when it found something: a later stage needs the earlier ones right,
and the first problem of the first bad stage is the cause worth reading.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from gsffs.errors import InputError

FLOAT, INT = "float", "int"
Rule = Callable[[Any], "str | None"]  # a problem with a value, or None
Check = Callable[[torch.Tensor], "str | None"]  # a problem with a tensor's values, or None

_MAX_LISTED = 4  # problems shown beside the first one


# ---- JSON types of metadata values ------------------------------------------------------------
def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (_is_int(v) or isinstance(v, float)) and math.isfinite(v)


_JSON_TYPES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "int": (_is_int, "an integer"),
    "number": (_is_number, "a number"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "object": (lambda v: isinstance(v, dict), "an object"),
    "list[str]": (
        lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
        "a list of strings",
    ),
    "list[int]": (lambda v: isinstance(v, list) and all(map(_is_int, v)), "a list of integers"),
}


def json_type_name(value: Any) -> str:
    """The name of a JSON value's type, as a message shows it ("int", "object", "null")."""
    if value is None:
        return "null"
    if isinstance(value, dict):
        return "object"
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)  # nan / inf: a float, but not a usable number
    return type(value).__name__


def type_problem(value: Any, kind: str) -> str | None:
    """``"must be an integer, got str"`` or None; ``kind`` is a key of the JSON types, with a
    trailing "?" where null is allowed too."""
    nullable = kind.endswith("?")
    ok, what = _JSON_TYPES[kind.rstrip("?")]
    if ok(value) or (nullable and value is None):
        return None
    return f"must be {what}{' or null' if nullable else ''}, got {json_type_name(value)}"


def _hint_kind(hint: Any) -> tuple[str, int | None] | None:
    """A dataclass field's type hint -> (JSON type, fixed list length); None: not checked."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1 and len(args) == 2:
            found = _hint_kind(inner[0])
            return None if found is None else (found[0] + "?", found[1])
        return None
    if hint is bool:
        return "bool", None
    if hint is int:
        return "int", None
    if hint is float:
        return "number", None
    if hint is str:
        return "str", None
    if hint is dict or origin is dict:
        return "object", None
    if origin in (list, tuple) and args:
        item = {str: "str", int: "int"}.get(args[0])
        if item is None:
            return None
        fixed = len(args) if origin is tuple and Ellipsis not in args else None
        return f"list[{item}]", fixed
    return None


# ---- rules on metadata values ------------------------------------------------------------
def at_least(low: float) -> Rule:
    return lambda v: None if v >= low else f"is {v}, must be >= {low}"


def above(low: float) -> Rule:
    return lambda v: None if v > low else f"is {v}, must be > {low}"


def one_of(*allowed: Any) -> Rule:
    return lambda v: None if v in allowed else f"is {v!r}, must be one of {list(allowed)}"


def each(rule: Rule) -> Rule:
    def check(values: Iterable) -> str | None:
        for v in values:
            problem = rule(v)
            if problem:
                return f"holds a value that {problem}"
        return None

    return check


@dataclass(frozen=True)
class MetaSpec:
    """One metadata field: dotted ``key`` (checked only where its parent is an object),
    JSON ``kind``, ``required``, and a ``rule`` on a value of the right type."""

    key: str
    kind: str
    required: bool = True
    rule: Rule | None = None


# ---- checks on tensor values ------------------------------------------------------------
def finite(t: torch.Tensor) -> str | None:
    return None if bool(torch.isfinite(t).all()) else "holds NaN or Inf"


def positive(why: str) -> Check:
    def check(t: torch.Tensor) -> str | None:
        low = float(t.min()) if t.numel() else 1.0
        return None if low > 0 else f"holds {low:g} <= 0 (must be > 0: {why})"

    return check


def non_negative(why: str) -> Check:
    def check(t: torch.Tensor) -> str | None:
        low = float(t.min()) if t.numel() else 0.0
        return None if low >= 0 else f"holds {low:g} < 0 (must be >= 0: {why})"

    return check


def within(low: float, high: float, why: str) -> Check:
    def check(t: torch.Tensor) -> str | None:
        if not t.numel():
            return None
        lo, hi = float(t.min()), float(t.max())
        bad = lo if lo < low else hi if hi > high else None
        return None if bad is None else f"holds {bad:g} outside [{low:g}, {high:g}] ({why})"

    return check


def no_zero_rows(what: str) -> Check:
    def check(t: torch.Tensor) -> str | None:
        zero = (t == 0).all(dim=-1).nonzero()
        return None if not len(zero) else f"holds an all-zero {what} (row {int(zero[0, 0])})"

    return check


def rigid_transforms(t: torch.Tensor) -> str | None:
    """[..., 4, 4] world-to-camera matrices: a rotation (orthonormal to 1e-4, det +1), a
    translation and the row (0, 0, 0, 1)."""
    if not t.numel():
        return None
    m = t.double().reshape(-1, 4, 4)
    r = m[:, :3, :3]
    eye = torch.eye(3, dtype=m.dtype)
    bad_r = ((r @ r.transpose(1, 2) - eye).abs().amax(dim=(1, 2)) > 1e-4) | (
        torch.linalg.det(r) < 0
    )
    bad_row = (m[:, 3] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=m.dtype)).abs().amax(1) > 0
    bad = (bad_r | bad_row).nonzero()
    if not len(bad):
        return None
    i = int(bad[0, 0])
    what = "a last row other than (0, 0, 0, 1)" if bad_row[i] else "a matrix that is no rotation"
    return f"holds {what} (pose {i})"


def class_labels(num_classes: int) -> Check:
    def check(t: torch.Tensor) -> str | None:
        if not t.numel():
            return None
        lo, hi = int(t.min()), int(t.max())
        if lo < 0:
            return f"holds {lo} < 0"
        return None if hi < num_classes else f"holds {hi} >= num_classes {num_classes}"

    return check


@dataclass(frozen=True)
class TensorSpec:
    """One tensor a file must (or may) hold: dtype class, shape pattern, value checks."""

    name: str
    dtype: str  # FLOAT or INT
    shape: tuple[int | str, ...]
    checks: tuple[Check, ...] = ()
    required: bool = True
    aliases: tuple[str, ...] = ()  # older spellings the loader reads in its place
    note: str = ""  # where a fixed shape comes from, for the message


def _dtype_problem(t: torch.Tensor, kind: str) -> str | None:
    name = str(t.dtype).removeprefix("torch.")
    if kind == FLOAT and not t.is_floating_point():
        return f"has dtype {name}, expected a floating-point type"
    integer = not (t.is_floating_point() or t.is_complex() or t.dtype == torch.bool)
    if kind == INT and not integer:
        return f"has dtype {name}, expected an integer type"
    return None


# ---- the validator -------------------------------------------------------------------------
class Validator:
    """Collects the problems of one file; :meth:`done` raises them as one InputError.

    ``symbols``: name -> (value, where it comes from), for shape patterns; ``choices``: the
    values a symbol that no metadata binds may take.
    """

    def __init__(self, path: str | Path | None) -> None:
        self.path = None if path is None else Path(path)
        self.problems: list[str] = []
        self.symbols: dict[str, tuple[int, str]] = {}
        self.choices: dict[str, tuple[int, ...]] = {}

    def add(self, problem: str) -> None:
        self.problems.append(problem)

    def done(self) -> None:
        """Raise the problems found so far (the end of a stage)."""
        if not self.problems:
            return
        first, rest = self.problems[0], self.problems[1:]
        if rest:
            listed = "; ".join(rest[:_MAX_LISTED])
            more = f"; and {len(rest) - _MAX_LISTED} more" if len(rest) > _MAX_LISTED else ""
            first += f" (and {len(rest)} more problem{'s' * (len(rest) > 1)}: {listed}{more})"
        raise InputError(first, self.path)

    # -- metadata --
    def meta(self, meta: dict, specs: Sequence[MetaSpec], where: str = "") -> None:
        """Type, presence and rule of every field in ``specs``."""
        for spec in specs:
            parent: Any = meta
            *heads, last = spec.key.split(".")
            for head in heads:
                parent = parent.get(head) if isinstance(parent, dict) else None
            if not isinstance(parent, dict):
                continue  # the parent is absent (optional) or already reported
            label = f"metadata '{where}{spec.key}'"
            if last not in parent:
                if spec.required:
                    self.add(f"{label} is missing")
                continue
            value = parent[last]
            problem = type_problem(value, spec.kind)
            if problem is None and spec.rule is not None and value is not None:
                problem = spec.rule(value)
            if problem:
                self.add(f"{label} {problem}")

    def config(
        self, cls: type, data: dict, where: str, rules: dict[str, Rule] | None = None
    ) -> None:
        """A config dataclass stored as a JSON object: no unknown keys, each value of its
        field's type, and ``rules`` on the values (missing keys take the defaults)."""
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(data) - set(names))
        if unknown:
            self.add(f"metadata '{where}' has unknown keys {unknown}")
        specs = []
        for name in names:
            found = _hint_kind(hints[name])
            if found is not None:
                kind, length = found
                specs.append(MetaSpec(name, kind, False, _length(length)))
        self.meta(data, specs, where=f"{where}.")
        if self.problems:
            return  # the rules below read the values: only when all are well typed
        defaults = {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls)}
        for name, rule in (rules or {}).items():
            value = data.get(name, defaults[name])
            problem = None if value is None else rule(value)
            if problem:
                self.add(f"metadata '{where}.{name}' {problem}")

    # -- tensors --
    def module(
        self, prefix: str, build: Callable[[], torch.nn.Module], where: str
    ) -> list[TensorSpec]:
        """Specs of every tensor of ``build()``'s state dict (float ones finite), under
        ``prefix``; a config that cannot be built is a problem of the metadata ``where``."""
        try:
            with torch.device("meta"):  # shapes only: no memory, however large the config
                state = build().state_dict()
        except InputError as exc:
            self.add(f"metadata '{where}' cannot be built: {exc.problem}")
            return []
        except Exception as exc:  # noqa: BLE001 (torch / transformers raise many types)
            self.add(f"metadata '{where}' cannot be built ({type(exc).__name__}: {exc})")
            return []
        note = f"the module built from metadata '{where}'"
        return [
            TensorSpec(
                prefix + k,
                FLOAT if v.is_floating_point() else INT,
                tuple(v.shape),
                (finite,) if v.is_floating_point() else (),
                note=note,
            )
            for k, v in state.items()
        ]

    def tensors(
        self,
        tensors: dict[str, torch.Tensor],
        specs: Sequence[TensorSpec],
        unexpected: Callable[[list[str]], str],
    ) -> None:
        """Presence, dtype and shape of every spec and no tensor beyond them (raising), then
        the value checks (raising)."""
        found: list[tuple[TensorSpec, torch.Tensor, str]] = []
        known: set[str] = set()
        for spec in specs:
            names = (spec.name, *spec.aliases)
            known.update(names)
            name = next((n for n in names if n in tensors), None)
            if name is None:
                if spec.required:
                    self.add(f"missing tensor '{spec.name}'")
                continue
            t = tensors[name]
            problem = _dtype_problem(t, spec.dtype) or self._shape_problem(spec, t.shape)
            if problem:
                self.add(f"tensor '{name}' {problem}")
            else:
                found.append((spec, t, name))
        extra = sorted(set(tensors) - known)
        if extra:
            self.add(unexpected(extra))
        self.done()
        with torch.no_grad():
            for spec, t, name in found:
                for check in spec.checks:
                    problem = check(t)
                    if problem:
                        self.add(f"tensor '{name}' {problem}")
                        break
        self.done()

    def _shape_problem(self, spec: TensorSpec, shape: torch.Size) -> str | None:
        new: dict[str, int] = {}
        ok = len(shape) == len(spec.shape)
        for want, got in zip(spec.shape, shape, strict=False):
            if isinstance(want, int):
                ok = ok and want == got
            elif want in self.symbols:
                ok = ok and self.symbols[want][0] == got
            elif want in new:
                ok = ok and new[want] == got
            elif want in self.choices and got not in self.choices[want]:
                ok = False
            else:
                new[want] = got
        if ok:  # bind only from a tensor that matches as a whole
            for axis, want in enumerate(spec.shape):
                if isinstance(want, str) and want in new:
                    where = "rows" if axis == 0 else f"axis {axis}"
                    self.symbols[want] = (new.pop(want), f"{where} of '{spec.name}'")
            return None
        pattern = ", ".join(map(str, spec.shape))
        symbols = list(dict.fromkeys(s for s in spec.shape if isinstance(s, str)))
        given = [f"{s} = {self.symbols[s][0]} ({self.symbols[s][1]})" for s in symbols
                 if s in self.symbols]  # fmt: skip
        given += [f"{s} in {list(self.choices[s])}" for s in symbols
                  if s not in self.symbols and s in self.choices]  # fmt: skip
        tail = f" with {', '.join(given)}" if given else ""
        tail += f" ({spec.note})" if spec.note else ""
        return f"has shape {list(shape)}, expected [{pattern}]{tail}"


def _length(length: int | None) -> Rule | None:
    """The rule of a fixed-length list (a ``tuple[int, int]`` field)."""
    if length is None:
        return None
    return lambda v: None if len(v) == length else f"has {len(v)} values, expected {length}"


__all__ = [
    "FLOAT",
    "INT",
    "Check",
    "MetaSpec",
    "Rule",
    "TensorSpec",
    "Validator",
    "above",
    "at_least",
    "class_labels",
    "each",
    "finite",
    "json_type_name",
    "no_zero_rows",
    "non_negative",
    "one_of",
    "positive",
    "type_problem",
    "within",
]
