"""Typed-dataclass configuration machinery: build, override, validate and serialise configs.

A config is a tree of frozen dataclasses whose fields carry type hints. Presets (YAML) and
``--set a.b=value`` overrides are plain nested mappings applied on top of the defaults:
only the keys they name change. Everything is checked when it is applied, so that an
unknown key, a wrong type or a bad value fails at load time with the full key path
(``model.backbone.strides: expected 3 entries, got 2``), never late with an
``AttributeError`` deep in training.

Supported field types: ``bool``, ``int``, ``float``, ``str``, ``Literal[...]``,
``X | None``, ``tuple[X, ...]``, ``tuple[X, Y]``, ``list[X]``, ``dict[str, X]`` and nested
dataclasses (also inside tuples). A dataclass may define ``validate(self)`` raising
``ValueError``; it runs after every change and its message is prefixed with the key path.
A dataclass may also define ``rebase(self, overrides) -> instance`` to pick the instance an
override starts from (e.g. a class config whose defaults depend on the class name), and a
classmethod ``preset(name)``: a mapping with a ``preset`` key then starts from that preset,
and a bare string value is that preset; or a classmethod ``preset_overrides(name) ->
mapping``: the preset's overrides are then applied to the current value before the
mapping's other keys (a partial preset, e.g. a model's widths).
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml


class ConfigError(ValueError):
    """A config key, type or value is wrong; the message names the full key path."""


def _join(path: str, key) -> str:
    return f"{path}.{key}" if path else str(key)


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(tp, value, path: str, current=None):
    """Converts ``value`` (from YAML or a default) to the field type ``tp``; ``current`` is
    the field's present value, into which mapping overrides of dataclasses are merged."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)

    if origin in (typing.Union, types.UnionType):
        if value is None:
            if type(None) in args:
                return None
            raise ConfigError(f"{path}: must not be null")
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return _convert(option, value, path, current if _matches(option, current) else None)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{path}: no accepted type fits: {'; '.join(errors)}")

    if value is None:
        raise ConfigError(f"{path}: must not be null (expected {_type_name(tp)})")

    if origin is Literal:
        if isinstance(value, bool) and bool not in map(type, args):
            # YAML 1.1 reads off / on / yes / no as booleans: map back to the spelling the
            # options use (train.amp=off).
            spellings = ("on", "yes", "true") if value else ("off", "no", "false")
            value = next((a for a in args if isinstance(a, str) and a.lower() in spellings), value)
        if value not in args:
            raise ConfigError(f"{path}: must be one of {list(args)}, got {value!r}")
        return value

    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if dataclasses.is_dataclass(value) and isinstance(value, tp):
            return value
        if isinstance(value, str) and callable(getattr(tp, "preset", None)):
            value = {"preset": value}  # a bare name: that preset
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a mapping of {tp.__name__} fields, got {value!r}")
        base = current if isinstance(current, tp) else tp()
        return apply_overrides(base, value, path)

    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            # PyYAML reads "3e-3" (no dot) as a string; accept what float() accepts.
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{path}: expected a number, got {value!r}")
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value

    if origin is tuple:
        if isinstance(value, Mapping) and isinstance(current, tuple):
            # {index: override} edits single entries, e.g. --set model.classes.0.nms_iou=0.5
            items = list(current)
            for key, item in value.items():
                index = _index(key, len(items), path)
                element_type = args[0] if len(args) == 2 and args[1] is Ellipsis else args[index]
                items[index] = _convert(element_type, item, _join(path, index), items[index])
            return tuple(items)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, _join(path, i)) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} entries, got {len(value)}")
        return tuple(_convert(a, v, _join(path, i)) for i, (a, v) in enumerate(zip(args, value)))

    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        return [_convert(args[0], v, _join(path, i)) for i, v in enumerate(value)]

    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a mapping, got {value!r}")
        return {_convert(args[0], k, path): _convert(args[1], v, _join(path, k)) for k, v in value.items()}

    raise ConfigError(f"{path}: unsupported field type {tp!r}")


def _matches(tp, value) -> bool:
    return (
        isinstance(tp, type)
        and dataclasses.is_dataclass(tp)
        and isinstance(value, tp)
        or (typing.get_origin(tp) is tuple and isinstance(value, tuple))
    )


def _index(key, length: int, path: str) -> int:
    try:
        index = int(key)
    except (TypeError, ValueError):
        raise ConfigError(f"{path}: expected an entry index, got {key!r}") from None
    if not 0 <= index < length:
        raise ConfigError(f"{path}: index {index} out of range (the list has {length} entries)")
    return index


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def apply_overrides(config, overrides: Mapping, path: str = ""):
    """Returns a copy of the dataclass ``config`` with the nested mapping ``overrides``
    applied (only the keys it names change), validated, errors naming the key path."""
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"{path or 'config'}: expected a mapping, got {overrides!r}")
    names = [f.name for f in dataclasses.fields(config)]
    if "preset" in overrides and "preset" not in names and callable(getattr(type(config), "preset", None)):
        # {"preset": name, ...}: start from the class's named preset, then the other keys.
        overrides = dict(overrides)
        name = overrides.pop("preset")
        try:
            config = type(config).preset(name)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{_join(path, 'preset')}: {exc}") from None
    elif "preset" in overrides and "preset" not in names and callable(getattr(type(config), "preset_overrides", None)):
        # {"preset": name, ...}: the preset's overrides on top of the current value, then
        # the other keys.
        overrides = dict(overrides)
        name = overrides.pop("preset")
        try:
            layer = type(config).preset_overrides(name)
        except ValueError as exc:
            raise ConfigError(f"{_join(path, 'preset')}: {exc}") from None
        config = apply_overrides(config, layer, f"{path} (preset {name})")
    rebase = getattr(config, "rebase", None)
    if rebase is not None:
        config = rebase(overrides)
    hints = _hints(type(config))
    changes = {}
    for key, value in overrides.items():
        key_path = _join(path, key)
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"{key_path}: unknown key{hint} (known: {', '.join(names)})")
        changes[key] = _convert(hints[key], value, key_path, getattr(config, key))
    try:
        result = dataclasses.replace(config, **changes)
    except ValueError as exc:
        raise ConfigError(f"{path or 'config'}: {exc}") from None
    check(result, path)
    return result


def check(config, path: str = "") -> None:
    """Runs ``config.validate()`` (if defined), prefixing errors with ``path``."""
    validate = getattr(config, "validate", None)
    if validate is not None:
        try:
            validate()
        except ConfigError:
            raise
        except ValueError as exc:
            raise ConfigError(f"{path or 'config'}: {exc}") from None


def to_dict(config) -> dict:
    """Plain nested dict (lists for tuples) that YAML and ``torch.save`` store as is."""

    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(config)


def field_values(config, *, exclude: tuple[str, ...] = ()) -> dict[str, Any]:
    """``{name: value}`` of the dataclass ``config``'s own fields but ``exclude`` (values as
    they are: not copied or converted, unlike ``dataclasses.asdict``), e.g. to pass a config
    section on as the keyword arguments of the same names."""
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name not in exclude}


def parse_assignment(text: str) -> dict:
    """``"a.b.c=value"`` -> ``{"a": {"b": {"c": value}}}`` with ``value`` read as YAML
    (so ``[1, 2]``, ``true``, ``null``, ``0.5`` work)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. train.steps=100")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: malformed key {key!r}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {text!r}: the value is not valid YAML ({exc})") from None
    nested: Any = value
    for part in reversed(key.split(".")):
        nested = {part: nested}
    return nested


def merge_overrides(assignments) -> dict:
    """One nested mapping from several ``"a.b=value"`` strings, so that they are applied
    (and validated) together: ``--set model.backbone.strides=... --set
    model.backbone.upsample_strides=...`` must not fail on the state between the two."""
    merged: dict = {}

    def merge(into: dict, new: dict):
        for key, value in new.items():
            if isinstance(value, dict) and isinstance(into.get(key), dict):
                merge(into[key], value)
            else:
                into[key] = value

    for text in assignments:
        merge(merged, parse_assignment(text))
    return merged


def named_yaml(folder: Path, name: str | Path, what: str, known_as: str) -> Path:
    """``folder/<name>.yaml``; raises :class:`ConfigError` listing the names known there (its
    YAML files' stems) when there is none: ``no <what> 'x'; <known_as>: a, b (or give a YAML
    path)``."""
    candidate = folder / f"{name}.yaml"
    if not candidate.is_file():
        known = sorted(p.stem for p in folder.glob("*.yaml"))
        raise ConfigError(f"no {what} {name!r}; {known_as}: {', '.join(known)} (or give a YAML path)")
    return candidate


def read_yaml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"config file {path}: expected a mapping at the top level, got {type(data).__name__}")
    return dict(data)
