"""Write closed-loop episodes as MCAP files with a manifest of their stuck verdicts.

Layout of a recording folder (built in a staging folder, `forcewatch.base.files.staging_dir`,
and renamed into place when complete, so a folder with manifest.json is whole and a killed run
leaves the old one):

    manifest.json            every episode: file, scenario, seed, events, stuck verdict, sha256;
                             "failed": episodes whose simulation failed (no file written)
    stuck/<episode>.mcap     episodes whose controller got stuck (the data for a new member)
    not_stuck/<episode>.mcap all others (returned to NORMAL, no event, or not judgeable)

The MCAPs follow DESIGN.md contract 1 (sim_collect.mcap_writer), with the controller's mode,
stiffness scale and abnormal score on /controller/state.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import forcewatch
from export.errors import ExportError
from forcewatch.base.files import atomic_write_json, replace_dir, sha256_file, staging_dir
from pipeline.episode import EpisodeLog
from sim_collect.closed_loop.summaries import DemoEpisode

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "forcewatch-closed-loop-recording"
STUCK_DIR = "stuck"
NOT_STUCK_DIR = "not_stuck"


class EpisodeRecording:
    """A recording folder being written: `add` episodes, then `finish` (or `abort`)."""

    def __init__(self, out_dir: Path | str) -> None:
        self.out = Path(out_dir)
        if (
            self.out.exists()
            and any(self.out.iterdir())
            and not (self.out / MANIFEST_NAME).is_file()
        ):
            raise ExportError(
                f"{self.out}: exists, is not empty and has no {MANIFEST_NAME}; "
                "refusing to replace it"
            )
        self.partial = staging_dir(self.out)
        (self.partial / STUCK_DIR).mkdir()
        (self.partial / NOT_STUCK_DIR).mkdir()
        self.entries: list[dict[str, Any]] = []
        self.failed: list[DemoEpisode] = []  # episodes whose simulation failed (no file)

    def add(self, episode: EpisodeLog, name: str, summary: DemoEpisode) -> Path:
        """Write one episode's MCAP into stuck/ or not_stuck/ by `summary["stuck"]`."""
        from sim_collect.mcap_writer import write_episode_mcap

        rel = Path(STUCK_DIR if summary.get("stuck") else NOT_STUCK_DIR) / f"{name}.mcap"
        path = write_episode_mcap(self.partial / rel, episode)
        keep = {k: v for k, v in summary.items() if k != "plot"}
        self.entries.append(
            {
                **keep,
                "file": rel.as_posix(),
                "seed": episode.metadata.get("seed"),
                "samples": len(episode),
                "sha256": sha256_file(path),
                "bytes": path.stat().st_size,
            }
        )
        return self.out / rel

    def finish(self, info: dict[str, Any]) -> Path:
        """Write manifest.json and move the folder into place; return the manifest's path."""
        stuck = [e for e in self.entries if e.get("stuck")]
        manifest = {
            "format": MANIFEST_FORMAT,
            "format_version": 1,
            "generator": f"forcewatch {forcewatch.__version__} sim_collect.closed_loop.recording",
            **info,
            "counts": {
                "episodes": len(self.entries),
                "stuck": len(stuck),
                "judgeable": sum(1 for e in self.entries if e.get("judgeable")),
                "failed": len(self.failed),
            },
            "episodes": self.entries,
            "failed": self.failed,
        }
        atomic_write_json(self.partial / MANIFEST_NAME, manifest)
        replace_dir(self.partial, self.out)
        return self.out / MANIFEST_NAME

    def abort(self) -> None:
        """Remove the partial folder (the previous recording, if any, stays)."""
        shutil.rmtree(self.partial, ignore_errors=True)
