"""Typed configuration: dataclasses filled from YAML presets, saved fully resolved beside every result.

`load_config(Type, preset_or_path, overrides)` builds a dataclass tree from a preset in model/presets/ (or a YAML
file), applying dotted `key=value` overrides; unknown keys and wrong types are errors that name the key, so a
config key that nothing reads cannot exist.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from model.errors import VxpError

PRESETS_DIR = Path(__file__).parent / "presets"
T = TypeVar("T")


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESETS_DIR.glob("*.yaml"))


_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(value, option, where)
            except VxpError as err:
                errors.append(str(err))
        raise VxpError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin is typing.Literal:
        if value not in typing.get_args(hint):
            raise VxpError(f"{where}: expected one of {list(typing.get_args(hint))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise VxpError(f"{where}: expected a mapping, got {value!r}")
        return from_dict(hint, value, where)
    if origin in (tuple, list):
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise VxpError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise VxpError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        items = [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if hint is Any:
        return value
    if hint is float:
        if isinstance(value, str) and _FLOAT.fullmatch(value.strip()):
            return float(value)  # YAML 1.1 reads exponents without a dot ("1e-5") as strings
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise VxpError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise VxpError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise VxpError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise VxpError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"{where}: unsupported config type {hint!r}")


def from_dict(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """A dataclass tree from plain data (as YAML or a checkpoint holds it), strictly checked."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise VxpError(f"{where or 'config'}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(names))})")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    return cls(**kwargs)


def to_dict(config: Any) -> dict[str, Any]:
    def plain(v: Any) -> Any:
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(config))


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = data
    for key in keys[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise VxpError(f"override {dotted}: {key} is not a section")
    node[keys[-1]] = value


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """`a.b=3` strings -> nested dict; values parsed as YAML (numbers, booleans, lists, null)."""
    result: dict[str, Any] = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise VxpError(f"override {item!r}: expected key=value, e.g. train.image.epochs=5")
        _set_dotted(result, key.strip(), yaml.safe_load(text))
    return result


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except (OSError, yaml.YAMLError) as err:
        raise VxpError(f"{path}: cannot read config: {err}") from None
    if not isinstance(data, dict):
        raise VxpError(f"{path}: a config must be a YAML mapping")
    return data


def _preset_path(preset: str | Path) -> Path:
    path = Path(preset)
    if not path.suffix:
        path = PRESETS_DIR / f"{preset}.yaml"
        if not path.is_file():
            raise VxpError(f"unknown preset {preset!r} (known: {', '.join(preset_names())})")
    elif not path.is_file():
        raise VxpError(f"{path}: config file not found")
    return path


def read_preset(preset: str | Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A preset's values. `extends: NAME` (a preset name, or a YAML path relative to this file) starts from that
    preset and overrides what this file sets, so a variant preset states only what it changes."""
    path = _preset_path(preset).resolve()
    if path in seen:
        raise VxpError(f"{path}: presets extend each other in a loop ({' -> '.join(p.name for p in (*seen, path))})")
    data = read_yaml(path)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise VxpError(f"{path}: extends must name one preset, got {base!r}")
    parent = base if not Path(base).suffix else path.parent / base
    return _merge(read_preset(parent, (*seen, path)), data)


def load_config(cls: type[T], preset: str | Path, overrides: list[str] | dict[str, Any] | None = None) -> T:
    """A preset name (model/presets/NAME.yaml) or a YAML file path, plus overrides."""
    extra = overrides if isinstance(overrides, dict) else parse_overrides(overrides)
    return from_dict(cls, _merge(read_preset(preset), extra), "")


def save_config(config: Any, path: Path) -> str:
    """Write the resolved config as YAML; returns its sha256 (recorded by checkpoints and exports)."""
    text = yaml.safe_dump(to_dict(config), sort_keys=False)
    Path(path).write_text(text, encoding="utf-8")
    return hashlib.sha256(text.encode()).hexdigest()


def config_from_file(cls: type[T], path: Path) -> T:
    return from_dict(cls, read_yaml(Path(path)), "")
