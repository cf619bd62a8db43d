"""constraints.txt pins what pyproject.toml asks for, torch as its CPU build on Linux."""

from __future__ import annotations

import platform
import re
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[2]


def _pins() -> dict[str, Version]:
    """Name -> pinned version of every constraint that applies on this platform."""
    pins: dict[str, Version] = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        if req.marker is not None and not req.marker.evaluate():
            continue
        (spec,) = req.specifier
        assert spec.operator == "==", line
        pins[canonicalize_name(req.name)] = Version(spec.version)
    return pins


def _requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = [r for group in project["optional-dependencies"].values() for r in group]
    return [Requirement(r) for r in [*project["dependencies"], *extras]]


def test_every_dependency_is_pinned_within_its_bounds() -> None:
    pins = _pins()
    for req in _requirements():
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is not pinned in constraints.txt"
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"constraints.txt pins {req.name}=={pins[name]} outside pyproject's {req.specifier}"
        )


def test_torch_pin_is_the_cpu_build_on_linux() -> None:
    torch_pin = _pins()["torch"]
    if platform.system() == "Linux":
        assert torch_pin.local == "cpu"
    else:
        assert torch_pin.local is None  # macOS and Windows wheels of PyPI are CPU builds


def test_make_setup_installs_with_the_constraints_and_checks_the_build() -> None:
    makefile = (ROOT / "Makefile").read_text()
    install = re.search(r"^PIP_INSTALL := (.+)$", makefile, re.MULTILINE)
    assert install is not None and "-c constraints.txt" in install.group(1)
    assert "torch.version.cuda" in makefile  # setup refuses a CUDA torch


def test_installed_torch_is_the_cpu_build() -> None:
    import torch

    assert torch.version.cuda is None, f"torch {torch.__version__} is a CUDA build"
