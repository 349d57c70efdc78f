"""Configs from YAML files and ``--set key=value`` overrides, for every layer.

A config is a (nested) dataclass; :func:`build` makes one from plain data and refuses, with the
dotted key in the message, an unknown key or a value of the wrong type. :func:`load_recipe`
(a YAML file and the chain of ``base:`` recipes it starts from), :func:`merge` and
:func:`parse_overrides` make that plain data from files and the command line.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from pathlib import Path


class ConfigError(ValueError):
    """A config key that does not exist or a value of the wrong type (one line, with the key)."""


def _describe(hint) -> str:
    if hint is type(None):
        return "null"
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_describe(h) for h in typing.get_args(hint))
    if typing.get_origin(hint) is tuple:
        return "a list"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        hint, getattr(hint, "__name__", str(hint))
    )


def _convert(hint, value, key: str):
    """``value`` as the type ``hint`` asks for, or a ConfigError naming ``key``."""
    origin = typing.get_origin(hint)
    if hint is typing.Any:
        return value
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if type(value) in options:  # an exact match first: 5 stays an int in ``float | int``
            return value
        if isinstance(value, dict):  # Optional[SomeConfig] given as a mapping
            for option in options:
                if dataclasses.is_dataclass(option):
                    return build(option, value, key)
        for option in options:
            try:
                return _convert(option, value, key)
            except ConfigError:
                continue
    elif dataclasses.is_dataclass(hint):
        return build(hint, value, key)
    elif origin is tuple:
        if isinstance(value, list | tuple):
            args = typing.get_args(hint)
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(_convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
            if len(args) == len(value):
                return tuple(
                    _convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
                )
            raise ConfigError(f"{key} must be a list of {len(args)} values, got {value!r}")
    elif origin is dict or hint is dict:
        if isinstance(value, dict):
            return value
    elif hint is type(None):
        if value is None:
            return None
    elif hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif isinstance(hint, type):
        if isinstance(value, hint):
            return value
    else:
        return value  # a hint this checker does not know: taken as it is
    raise ConfigError(f"{key} must be {_describe(hint)}, got {value!r}")


def build(cls, data, where: str = ""):
    """A ``cls`` (a dataclass, nested ones built too) from plain data. Unknown keys and values of
    the wrong type are refused by their dotted key (``where`` is the key of ``data`` itself)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'the config'} must be a mapping of keys, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        keys = ", ".join(f"{where}.{k}" if where else str(k) for k in unknown)
        raise ConfigError(f"unknown key(s): {keys}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints[name], value, f"{where}.{name}" if where else name)
    return cls(**kwargs)


def relative_to_cwd(path: str | os.PathLike) -> str:
    """``path``, saying which folder a relative one is taken from: the configs and sweeps of the
    repository name their files from the repository's root, and clfnet runs from there."""
    if Path(path).is_absolute():
        return str(path)
    return f"{path} (relative to the current folder {Path.cwd()}; run clfnet from the repository root)"


def load_yaml(path: str | os.PathLike) -> dict:
    """A YAML config file as a mapping (safe_load: a config cannot run code)."""
    import yaml

    if not Path(path).is_file():
        raise ConfigError(f"no config file at {relative_to_cwd(path)}")
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path} is not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a mapping of config keys")
    return data


def differences(a: dict, b: dict) -> list[str]:
    """The dotted keys whose values differ between two nested configs (or that only one has), sorted."""
    fa, fb = flatten(a), flatten(b)
    return sorted(k for k in fa.keys() | fb.keys() if fa.get(k) != fb.get(k))


#: The key by which a recipe names the recipe it starts from (a path relative to the recipe's own
#: folder); a recipe without it starts from the config dataclasses' defaults.
BASE = "base"


def flatten(d: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``: a nested config by its dotted keys (and as MLflow params)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def load_recipe(path: str | os.PathLike, _chain: tuple = ()) -> tuple[dict, dict[str, str]]:
    """A recipe with its ``base:`` chain resolved: the merged mapping (the recipe's own keys over
    its base's, and so on) and, per dotted key, the file that set it."""
    path = Path(path)
    data = load_yaml(path)
    base = data.pop(BASE, None)
    here = path.resolve()
    if here in _chain:
        loop = " -> ".join(str(p) for p in (*_chain, here))
        raise ConfigError(f"{path}: its base chain comes back to itself ({loop})")
    own = {key: str(path) for key in flatten(data)}
    if base is None:
        return data, own
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: base must name a recipe file, got {base!r}")
    inherited, sources = load_recipe(path.parent / base, (*_chain, here))
    return merge(inherited, data), {**sources, **own}


def merge(base: dict, override: dict) -> dict:
    """Nested dict update (override wins)."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def parse_overrides(items: list[str] | None) -> dict:
    """``["trainer.max_epochs=3", "data.path=x.zarr"]`` -> nested dict (values parsed as YAML)."""
    import yaml

    out: dict = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set takes key=value (for example trainer.max_epochs=3), got {item!r}")
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item}: {part} is set to a value and has no keys")
        try:
            node[leaf] = yaml.safe_load(value)
        except yaml.YAMLError:
            node[leaf] = value  # not YAML (an unbalanced quote, say): the text itself
    return out
