"""What a bundle was made from: its datasets' recipe; which calibration files were training data.

Each member of a bundle names its window dataset (`members[].data.path` in bundle.json); the
dataset's info.json lists its sources with their sha256 and which episodes (files or chunks of
them) went to which split. A calibration file whose sha256 is one of those sources was seen in
training (train split) or in model selection (val split), so its scores are optimistic.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from export.runtime.bundle import BundleInfo


@dataclass(frozen=True)
class Overlap:
    """One calibration file that is a source of a member's dataset, and the splits it fed."""

    path: str
    member: str
    dataset: str
    splits: tuple[str, ...]


def _splits_of(info: dict[str, Any], source: str) -> tuple[str, ...]:
    """Splits holding an episode cut from `source` (names are its stem, stem#i or stem@j)."""
    stem = Path(source).stem
    assignment: dict[str, list[str]] = info["provenance"].get("split", {}).get("assignment", {})
    out = []
    for name, episodes in assignment.items():
        if any(e == stem or e.startswith((f"{stem}#", f"{stem}@")) for e in episodes):
            out.append(name)
    return tuple(sorted(out))


def training_overlap(bundle: BundleInfo, files: Sequence[tuple[str, str]]) -> list[Overlap]:
    """Calibration files (path, sha256) that are sources of a member's dataset; datasets that
    are no longer at their recorded path are skipped (nothing to compare with)."""
    found: list[Overlap] = []
    for member in bundle.members:
        data = member.get("data") or {}
        folder = Path(str(data.get("path", "")))
        manifest = folder / "info.json"
        if not data.get("path") or not manifest.is_file():
            continue
        info = json.loads(manifest.read_text())
        sources = {
            str(s.get("sha256")): str(s.get("path"))
            for s in info.get("provenance", {}).get("sources", [])
        }
        for path, digest in files:
            if digest in sources:
                splits = _splits_of(info, sources[digest]) or ("unknown split",)
                found.append(Overlap(path, str(member.get("path", "")), str(folder), splits))
    return found


def member_datasets(bundle: BundleInfo) -> list[Path]:
    """Dataset folders of the bundle's members that are still at their recorded path."""
    out = []
    for member in bundle.members:
        path = (member.get("data") or {}).get("path")
        if path and (Path(str(path)) / "info.json").is_file():
            out.append(Path(str(path)))
    return out


def bundle_recipe(bundle: BundleInfo) -> Path | None:
    """The recipe calibration.json records (`method.recipe`), else the one the first member's
    dataset was built from (info.json `provenance.recipe`), each tried as given, then relative
    to the working folder and this repository; None when none is found."""
    repo = Path(__file__).resolve().parents[2]  # export/runtime/provenance.py
    recorded: list[str] = []
    if bundle.is_calibrated:
        method = json.loads(bundle.calibration_path.read_text()).get("method", {})
        recorded += [str(method["recipe"])] if method.get("recipe") else []
    for folder in member_datasets(bundle):
        info = json.loads((folder / "info.json").read_text())
        recorded += [str(info["provenance"]["recipe"])] if info["provenance"].get("recipe") else []
    for text in recorded:
        for base in (Path.cwd(), repo):
            candidate = base / text  # an absolute path stays itself
            if candidate.is_file():
                return candidate.resolve()
    return None
