"""One config mechanism (forcewatch.base.config_model): recipes and training configs refuse
unknown keys in any section and report every problem as one line of the same shape."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
import yaml

from pipeline.errors import RecipeError
from pipeline.recipe import load_recipe
from training.config import load_config
from training.errors import ConfigError

CHANNELS = {
    name: {"topic": "/w", "fields": ["a", "b", "c"]} for name in ("force", "lin_vel", "ang_vel")
}
# FILE: dotted.key.path: unknown key 'KEY' (allowed: a, b, c)
UNKNOWN = (
    r"^{file}: (?P<where>[\w.]+): unknown key '(?P<key>\w+)' \(allowed: (?P<allowed>[\w, ]+)\)$"
)


def _recipe_error(tmp_path: Path, data: object) -> tuple[Path, str]:
    path = tmp_path / "r.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(RecipeError) as err:
        load_recipe(path)
    return path.resolve(), str(err.value)


def _config_error(tmp_path: Path, text: str) -> tuple[Path, str]:
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    return path, str(err.value)


def test_unknown_key_in_a_nested_section_is_refused(tmp_path: Path) -> None:
    stamp = {"colum": "t"}
    channels = {**CHANNELS, "force": {**CHANNELS["force"], "stamp": stamp}}
    path, message = _recipe_error(tmp_path, {"sources": ["*.mcap"], "channels": channels})
    assert message == (
        f"{path}: channels.force.stamp: unknown key 'colum' "
        "(allowed: column, field, nsecs, rate_hz, secs, unit)"
    )
    extras = {"mode": {"topic": "/s", "field": "m", "kind": "hold"}}
    data = {"sources": ["*.mcap"], "channels": CHANNELS, "extras": extras}
    path, message = _recipe_error(tmp_path, data)
    assert message == (
        f"{path}: extras.mode: unknown key 'kind' "
        "(allowed: field, file, interpolation, rate_hz, stamp, topic)"
    )
    path, message = _config_error(tmp_path, "trainer: {max_epoch: 3}")
    assert message.startswith(f"{path}: trainer: unknown key 'max_epoch' (allowed: accelerator,")


def test_recipe_and_config_errors_have_the_same_shape(tmp_path: Path) -> None:
    recipe_path, recipe_message = _recipe_error(
        tmp_path, {"sources": ["*.mcap"], "channels": CHANNELS, "window": {"length": 3}}
    )
    config_path, config_message = _config_error(tmp_path, "model: {hiden_size: 8}")
    shapes = []
    for path, message in ((recipe_path, recipe_message), (config_path, config_message)):
        match = re.match(UNKNOWN.format(file=re.escape(str(path))), message)
        assert match is not None, message
        shapes.append((match["where"], match["key"]))
    assert shapes == [("window", "length"), ("model", "hiden_size")]
    # A wrong value: FILE: section.key: what is wrong (one line).
    _, recipe_message = _recipe_error(
        tmp_path, {"sources": ["*.mcap"], "channels": CHANNELS, "quality": {"duplicates": 1}}
    )
    _, config_message = _config_error(tmp_path, "data: {batch_size: x}")
    assert recipe_message.endswith(": quality.duplicates: must be a string, got 1")
    assert config_message.endswith(": data.batch_size: expected an integer, got 'x'")
    assert "\n" not in recipe_message + config_message


def test_sections_are_frozen_dataclasses_that_validate_on_replace(tmp_path: Path) -> None:
    path = tmp_path / "r.yaml"
    path.write_text(yaml.safe_dump({"sources": ["*.mcap"], "channels": CHANNELS}))
    recipe = load_recipe(path)
    with pytest.raises(dataclasses.FrozenInstanceError):
        recipe.rate_hz = 50.0  # type: ignore[misc]
    assert dataclasses.replace(recipe, rate_hz=50).rate_hz == 50.0
    with pytest.raises(ValueError, match="greater than 0"):
        dataclasses.replace(recipe, rate_hz=-1.0)
    cfg = load_config(Path(__file__).parents[2] / "training" / "configs" / "default.yaml")
    assert dataclasses.asdict(cfg) == cfg.to_json()
