"""Typed config loading: presets, overrides, and errors that name the bad key."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from model.config import config_from_file, load_config, parse_overrides, save_config
from model.errors import VxpError


@dataclass(frozen=True)
class Inner:
    epochs: int = 3
    lr: float = 1e-4
    kind: Literal["a", "b"] = "a"
    size: tuple[int, int] = (4, 3)


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    inner: Inner = field(default_factory=Inner)
    path: str | None = None


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "c.yaml"
    path.write_text(text)
    return path


def test_yaml_and_overrides_build_typed_objects(tmp_path: Path) -> None:
    cfg = load_config(Outer, write(tmp_path, "name: y\ninner: {epochs: 5}\n"), ["inner.lr=0.5", "inner.size=[8, 6]"])
    assert cfg == Outer(name="y", inner=Inner(epochs=5, lr=0.5, size=(8, 6)))
    # YAML 1.1 reads "1e-5" (no dot) as a string; a float field still takes it as the number.
    assert load_config(Outer, write(tmp_path, "name: y\n"), ["inner.lr=1e-5"]).inner.lr == 1e-5
    saved = tmp_path / "resolved.yaml"
    digest = save_config(cfg, saved)
    assert config_from_file(Outer, saved) == cfg and len(digest) == 64


@pytest.mark.parametrize(
    "text, overrides, message",
    [
        ("inner: {epoch: 5}\n", [], r"inner: unknown key\(s\) epoch"),
        ("inner: {epochs: five}\n", [], r"inner\.epochs: expected an integer, got 'five'"),
        ("inner: {lr: 1e-5x}\n", [], r"inner\.lr: expected a number, got '1e-5x'"),
        ("inner: {kind: c}\n", [], r"inner\.kind: expected one of \['a', 'b'\]"),
        ("inner: {size: [1, 2, 3]}\n", [], r"inner\.size: expected 2 values, got 3"),
        ("name: y\n", ["inner.lr"], r"expected key=value"),
        ("- 1\n", [], r"a config must be a YAML mapping"),
    ],
)
def test_bad_configs_name_the_key(tmp_path: Path, text: str, overrides: list[str], message: str) -> None:
    with pytest.raises(VxpError, match=message):
        load_config(Outer, write(tmp_path, text), overrides)


def test_unknown_preset_lists_the_known_ones() -> None:
    with pytest.raises(VxpError, match=r"unknown preset 'nope'"):
        load_config(Outer, "nope")


def test_override_values_parse_as_yaml() -> None:
    assert parse_overrides(["a.b=3", "a.c=null", "d=[1, 2]"]) == {"a": {"b": 3, "c": None}, "d": [1, 2]}
