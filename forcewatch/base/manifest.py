"""Reading the JSON manifests every stage writes (info.json, model.json, mixture.json, ...).

One reader, so every manifest is refused with the same message shapes, each naming the file:
`<path>: <what> not found`, `<path>: cannot read <what> (<reason>)`, `<path>: <what> must be a
JSON object`, `<path>: format 'x' is not 'y'`, `<path>: format_version 3 is not supported (this
forcewatch reads up to 2)` and `<path>: required key 'L' is missing`. Each stage passes its own
error type, so a caller can still tell a bad dataset from a bad bundle.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from forcewatch.base.errors import ForcewatchError


def read_json_object(
    path: Path, what: str, error: type[ForcewatchError], *, missing: str | None = None
) -> dict[str, Any]:
    """A JSON object from `path`; `error` naming the file when missing, unreadable or not one.

    missing: the message when the file does not exist (default `<path>: <what> not found`).
    """
    path = Path(path)
    if not path.is_file():
        raise error(missing or f"{path}: {what} not found")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{path}: cannot read {what} ({exc})") from None
    if not isinstance(data, dict):
        raise error(f"{path}: {what} must be a JSON object")
    return data


def read_manifest(
    path: Path,
    what: str,
    error: type[ForcewatchError],
    *,
    max_version: int,
    format: str | None = None,
    required: Sequence[str] = (),
    missing: str | None = None,
) -> dict[str, Any]:
    """A manifest: a JSON object with `format_version` <= max_version (and `format`, when given)
    holding every `required` key; `error` naming the file and the first thing wrong."""
    data = read_json_object(path, what, error, missing=missing)
    if format is not None and data.get("format") != format:
        raise error(f"{path}: format {data.get('format')!r} is not {format!r}")
    version = data.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version > max_version:
        raise error(
            f"{path}: format_version {version!r} is not supported "
            f"(this forcewatch reads up to {max_version})"
        )
    for key in required:
        if key not in data:
            raise error(f"{path}: required key {key!r} is missing")
    return data
