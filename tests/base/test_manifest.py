"""forcewatch.base.manifest: every manifest is refused with the same message shapes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from forcewatch.base.errors import ForcewatchError
from forcewatch.base.manifest import read_json_object, read_manifest


class StageError(ForcewatchError):
    """A stage's own error type, which the reader must raise."""


KEYS: dict[str, Any] = {"max_version": 2, "format": "thing", "required": ("L",)}


def _write(path: Path, data: object) -> Path:
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "{p}: thing manifest not found"),
        ("{not json", "{p}: cannot read thing manifest (Expecting property name"),
        ([1, 2], "{p}: thing manifest must be a JSON object"),
        ({"format": "other", "format_version": 1}, "{p}: format 'other' is not 'thing'"),
        (
            {"format": "thing", "format_version": 3},
            "{p}: format_version 3 is not supported (this forcewatch reads up to 2)",
        ),
        (
            {"format": "thing", "format_version": True},
            "{p}: format_version True is not supported (this forcewatch reads up to 2)",
        ),
        (
            {"format": "thing", "format_version": 2},
            "{p}: required key 'L' is missing",
        ),
    ],
)
def test_each_fault_is_one_message_naming_the_file(
    tmp_path: Path, content: object, message: str
) -> None:
    path = tmp_path / "m.json"
    if isinstance(content, str):
        path.write_text(content)
    elif content is not None:
        _write(path, content)
    with pytest.raises(StageError) as err:
        read_manifest(
            path, "thing manifest", StageError, max_version=2, format="thing", required=("L",)
        )
    assert str(err.value).startswith(message.format(p=path))


def test_a_good_manifest_is_returned_whole(tmp_path: Path) -> None:
    data = {"format": "thing", "format_version": 1, "L": 20, "extra": [1]}
    path = _write(tmp_path / "m.json", data)
    assert (
        read_manifest(path, "thing", StageError, max_version=2, format="thing", required=("L",))
        == data
    )


def test_a_missing_file_can_say_what_the_folder_is_not(tmp_path: Path) -> None:
    with pytest.raises(StageError, match=r"^.*ds: not a window dataset \(info.json missing\)$"):
        read_json_object(
            tmp_path / "ds" / "info.json",
            "dataset manifest",
            StageError,
            missing=f"{tmp_path / 'ds'}: not a window dataset (info.json missing)",
        )
