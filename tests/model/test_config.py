"""Typed config loading: presets, overrides, and errors that name the bad key."""

from __future__ import annotations

import dataclasses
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


def test_a_preset_extends_another_and_overrides_what_it_sets(tmp_path: Path) -> None:
    (tmp_path / "base.yaml").write_text("name: base\ninner: {epochs: 5, lr: 0.5}\n")
    (tmp_path / "child.yaml").write_text("extends: base.yaml\ninner: {epochs: 7}\n")
    assert load_config(Outer, tmp_path / "child.yaml", ["inner.kind=b"]) == Outer(
        name="base", inner=Inner(epochs=7, lr=0.5, kind="b")
    )


@pytest.mark.parametrize(
    "files, message",
    [
        ({"a.yaml": "extends: b.yaml\n", "b.yaml": "extends: a.yaml\n"},
         r"extend each other in a loop \(a\.yaml -> b\.yaml -> a\.yaml\)"),
        ({"a.yaml": "extends: [b, c]\n"}, r"extends must name one preset"),
        ({"a.yaml": "extends: missing.yaml\n"}, r"missing.yaml: config file not found"),
    ],
)
def test_bad_extends_is_named(tmp_path: Path, files: dict[str, str], message: str) -> None:
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    with pytest.raises(VxpError, match=message):
        load_config(Outer, tmp_path / "a.yaml")


def test_cpu_wide_is_cpu_with_the_wider_cloud_network(tmp_path: Path) -> None:
    from model.train.run_config import new_run_config  # the real presets (model/presets)

    cpu, wide = (new_run_config(tmp_path, name) for name in ("cpu", "cpu-wide"))
    assert wide.cloud.network.encoder3 == (64, 64, 64) and cpu.cloud.network.encoder3 == (32, 32)
    assert dataclasses.replace(wide, cloud=cpu.cloud) == cpu


def test_cpu_towns_is_cpu_with_the_multi_town_epochs_and_the_contrast_term(tmp_path: Path) -> None:
    from model.train.run_config import new_run_config

    cpu, towns = (new_run_config(tmp_path, name) for name in ("cpu", "cpu-towns"))
    assert (towns.train_image.epochs, towns.train_local.epochs, towns.train_global.epochs) == (14, 3, 3)
    assert towns.train_global.contrast == 0.01 and cpu.train_global.contrast == 0.0
    assert dataclasses.replace(
        towns, train_image=cpu.train_image, train_local=cpu.train_local, train_global=cpu.train_global
    ) == cpu


def test_a_relative_pretrained_path_is_the_package_s_in_a_preset_and_the_working_folder_s_on_the_command_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from model.nets.mobilenet import IMAGENET_WEIGHTS
    from model.train.run_config import new_run_config

    assert Path(new_run_config(tmp_path, "cpu").image.pretrained) == IMAGENET_WEIGHTS.resolve()
    (tmp_path / "mine.pt").write_bytes(IMAGENET_WEIGHTS.read_bytes())
    monkeypatch.chdir(tmp_path)
    cfg = new_run_config(tmp_path, "cpu", ["image.pretrained=mine.pt"])
    assert Path(cfg.image.pretrained) == tmp_path.resolve() / "mine.pt"
    with pytest.raises(VxpError, match=r"missing\.pt not found"):
        new_run_config(tmp_path, "cpu", ["image.pretrained=missing.pt"])


def test_a_methods_sections_are_filled_and_checked(tmp_path: Path) -> None:
    from model.train.run_config import new_run_config

    vxp, cattaneo, liploc = (new_run_config(tmp_path, name) for name in ("cpu", "cattaneo-cpu", "liploc-cpu"))
    assert vxp.method == "vxp" and vxp.stages == ("image", "local", "global") and vxp.cattaneo is None
    assert cattaneo.stages == ("image", "global") and cattaneo.cloud_network is cattaneo.cattaneo
    assert cattaneo.image == vxp.image  # on the CPU its teacher is VXP's image network (one study trains it once)
    assert liploc.stages == ("liploc",) and liploc.liploc.encoder.pretrained == vxp.image.pretrained
    # a method without its section gets the section's defaults; a wrong method or a mismatched width is refused
    assert new_run_config(tmp_path, "cpu", ["method=liploc"]).train_liploc.batch_size == 32
    with pytest.raises(VxpError, match="method must be one of vxp, cattaneo, liploc"):
        new_run_config(tmp_path, "cpu", ["method=pointnetvlad"])
    with pytest.raises(VxpError, match="cloud descriptor must be as wide as the image descriptor"):
        new_run_config(tmp_path, "liploc-cpu", ["liploc.encoder.descriptor_dim=128"])
