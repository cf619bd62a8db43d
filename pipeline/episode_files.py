"""The files of one episode: its source, and the other files some channels come from.

A recipe channel with `file` (one signal per file) is read from a file beside the source
(`ChannelSpec.companion`); the episode's hash, which keys the ingest cache, covers all of them.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from forcewatch.base.files import sha256_file
from pipeline.errors import ReaderError
from pipeline.readers import LogReader, open_log
from pipeline.recipe import Recipe


def companions(src: Path, recipe: Recipe) -> dict[str, Path]:
    """The other files of `src`'s episode: channel `file` template -> path (see ChannelSpec)."""
    out: dict[str, Path] = {}
    for spec in [*recipe.channels.values(), *recipe.extras.values()]:
        path = spec.companion(src)
        if spec.file is not None and path is not None:
            out[spec.file] = path
    return out


def episode_sha256(src: Path, recipe: Recipe) -> str:
    """sha256 of a source, or, when channels come from other files too, of all their hashes."""
    digest = source_sha256(src)
    others = companions(src, recipe)
    if not others:
        return digest
    h = hashlib.sha256(digest.encode())
    for template, path in sorted(others.items()):
        if path.is_file():
            h.update(f"\0{template}\0{sha256_file(path)}".encode())
    return h.hexdigest()


def source_sha256(path: Path) -> str:
    """sha256 of a file's bytes, or of a bag directory's files (names and bytes, sorted)."""
    if not path.is_dir():
        return sha256_file(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(path)).encode() + b"\0")
        with f.open("rb") as fh:
            while block := fh.read(1 << 20):
                h.update(block)
    return h.hexdigest()


def open_companions(src: Path, recipe: Recipe) -> dict[str, tuple[Path, LogReader]]:
    """Readers of the episode's other files by channel `file`; ReaderError naming a missing one."""
    out: dict[str, tuple[Path, LogReader]] = {}
    for template, path in companions(src, recipe).items():
        if not path.is_file():
            names = [
                n
                for n, s in [*recipe.channels.items(), *recipe.extras.items()]
                if s.file == template
            ]
            raise ReaderError(
                f"{src}: file {path.name} of channel {', '.join(names)} not found beside it "
                f"(file: {template})"
            )
        out[template] = (path, open_log(path, typestore=recipe.typestore, table=recipe.layout))
    return out


__all__ = ["companions", "episode_sha256", "open_companions", "source_sha256"]
