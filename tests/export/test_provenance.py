"""export.runtime.provenance: which recipe a bundle was made from, found from any folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from export.runtime.bundle import BundleInfo
from export.runtime.provenance import bundle_recipe
from pipeline.window_dataset import write_window_dataset
from tests.synthetic.generator import make_episode

REPO = Path(__file__).resolve().parents[2]


def _bundle_on(tmp_path: Path, recipe: str) -> BundleInfo:
    """A bundle (manifest only) whose one member's dataset records `recipe` as its recipe."""
    episodes = [make_episode(s, 1.0, rate_hz=100.0) for s in range(2)]
    ds = write_window_dataset(
        tmp_path / "ds",
        {"train": episodes[:1], "val": episodes[1:]},
        L=20,
        provenance={"recipe": recipe},
    )
    return BundleInfo(
        root=tmp_path / "bundle",
        L=20,
        rate_hz=100.0,
        input_names=(),
        target_names=(),
        members=({"path": "member-000", "data": {"path": str(ds)}},),
        files={},
        raw={},
    )


def test_a_repository_relative_recipe_is_found_from_another_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`make` records recipes relative to the checkout (datasets/sim.yaml); a verb run from
    elsewhere still finds it, in this repository."""
    bundle = _bundle_on(tmp_path, "datasets/sim.yaml")
    monkeypatch.chdir(tmp_path)
    assert bundle_recipe(bundle) == REPO / "datasets" / "sim.yaml"


def test_a_recipe_that_is_nowhere_gives_none(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    bundle = _bundle_on(tmp_path, "datasets/gone.yaml")
    monkeypatch.chdir(tmp_path)
    assert bundle_recipe(bundle) is None
