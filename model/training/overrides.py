"""`key=value` overrides of a nested dataclass config: parsing, dotted keys, type checks.

    parse_overrides(["lr=3e-4", "image_size=[64,64]"])     # {"lr": 0.0003, "image_size": [64, 64]}
    set_path(tree, RunConfig, ["train", "lr"], 3e-4, "lr")  # checked against TrainConfig.lr: float
    check_section(tree["train"], TrainConfig, "train")      # every known field of a section

A config travels as the plain dict of its dataclasses (the layout of RUN_DIR/config.json) while
overrides land on it; the field types come from the dataclass annotations, so an override is
refused with its value quoted ("lr='abc' must be a number") before any __post_init__ range check.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
import types
import typing


class ConfigError(ValueError):
    """A config key or value the user gave is wrong; the message is one sentence."""


def parse_value(text: str):
    """`3e-4` -> 0.0003, `[64,64]` -> [64, 64], `true` -> True, anything else stays a string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_overrides(items: list[str]) -> dict:
    """`["lr=3e-4", "depth=6"]` -> {"lr": 0.0003, "depth": 6}, in the order given."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"{item!r} is neither a dataset file nor a key=value override")
        key, value = item.split("=", 1)
        out[key.strip()] = parse_value(value.strip())
    return out


@functools.cache
def field_types(cls: type) -> dict[str, object]:
    """Field name -> resolved annotation of a dataclass (string annotations evaluated once)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _fits(value, hint) -> bool:
    if dataclasses.is_dataclass(hint):
        return isinstance(value, dict)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if origin is tuple:
        if args == (int, int) and _is_int(value):
            return True  # a square size: ModelConfig's image_size=64 means (64, 64)
        if not isinstance(value, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_fits(v, args[0]) for v in value)
        return len(value) == len(args) and all(_fits(v, a) for v, a in zip(value, args))
    if origin is list:
        return isinstance(value, (list, tuple)) and all(_fits(v, args[0]) for v in value)
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return _is_int(value)
    if hint is float:
        return _is_int(value) or isinstance(value, float)  # an int is a number; kept as given
    if hint is str:
        return isinstance(value, str)
    if hint is type(None):
        return value is None
    return True  # an annotation this checker does not know is left to the dataclass


_NOUNS = {bool: ("true or false", "booleans"), int: ("an integer", "integers"), float: ("a number", "numbers"),
          str: ("a string", "strings")}


def describe(hint) -> str:
    """What a value of this annotation looks like, for the error message."""
    if dataclasses.is_dataclass(hint):
        return f"a section of {hint.__name__} fields (a JSON object)"
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(describe(a) for a in args)
    if origin in (tuple, list):
        if len(args) == 1 or (len(args) == 2 and args[1] is Ellipsis):
            return f"a list of {_NOUNS.get(args[0], ('', 'values'))[1]}"
        if len(set(args)) == 1 and args[0] in _NOUNS:
            listed = f"a list of {len(args)} {_NOUNS[args[0]][1]}"
            return f"an integer or {listed}" if args == (int, int) else listed
        return f"a list of {len(args)} values"
    return _NOUNS.get(hint, (getattr(hint, "__name__", str(hint)), ""))[0]


# numpy and torch take integers of at most 64 bits: a larger option fails where they first meet
# it (an OverflowError, ValueError or TypeError), after the run folder exists. No setting is
# that large.
INT_LIMIT = 2**63


def _numbers(value):
    """Every number in a value (a list's items too), for the bounds every field has."""
    if isinstance(value, (list, tuple)):
        for v in value:
            yield from _numbers(v)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield value


def check_value(key: str, value, hint) -> None:
    """Refuse a value that does not fit a field's annotation, quoting both; a number must also
    be finite (JSON's 1e999 is inf, and an inf passes every `> 0` check) and fit 64 bits."""
    if not _fits(value, hint):
        raise ConfigError(f"{key}={value!r} must be {describe(hint)}")
    if dataclasses.is_dataclass(hint):
        check_section(value, hint, key)
        return
    many = isinstance(value, (list, tuple))
    for v in _numbers(value):
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{key}={value!r} must {'hold finite numbers' if many else 'be a finite number'}")
        if isinstance(v, int) and not -INT_LIMIT < v < INT_LIMIT:
            raise ConfigError(f"{key}={value!r} is out of range: a number must be below 2**63 in size")


def check_section(section: dict, cls: type, prefix: str) -> None:
    """check_value on every known field of a section; unknown names are the dataclass's to refuse."""
    if not isinstance(section, dict):
        raise ConfigError(f"{prefix}={section!r} must be {describe(cls)}")
    types_ = field_types(cls)
    for name, value in section.items():
        if name in types_:
            check_value(f"{prefix}.{name}", value, types_[name])


def set_path(tree: dict, cls: type, path: list[str], value, key: str) -> None:
    """tree[path[0]]...[path[-1]] = value, where tree is the dict of a `cls` instance.

    Every name on the path must be a field of the dataclass at that depth; the value must fit the
    last field's annotation. `key` is the override as the user wrote it, for the messages.
    """
    node, node_cls = tree, cls
    for depth, name in enumerate(path):
        types_ = field_types(node_cls)
        if name not in types_:
            where = ".".join(path[:depth]) or node_cls.__name__
            raise ConfigError(f"unknown config key {key!r}: {where} has no field {name!r}")
        hint = types_[name]
        if depth == len(path) - 1:
            check_value(key, value, hint)
            node[name] = copy.deepcopy(value)  # a later key inside it must never edit the caller's dict
            return
        if not dataclasses.is_dataclass(hint) or not isinstance(node.get(name), dict):
            raise ConfigError(f"config key {'.'.join(path)} goes inside a value that is not a section")
        node, node_cls = node[name], hint


def leaves(d: dict, prefix: str = ""):
    """(dotted key, value) of every non-dict value of a nested dict (an empty dict has none)."""
    for k, v in d.items():
        if isinstance(v, dict):
            yield from leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v
