"""Errors raised by training; messages name the file, field or batch and the reason."""

from pathlib import Path

from forcewatch.base.errors import ForcewatchError


class TrainingError(ForcewatchError):
    """Base error of training: bad config, non-finite batch, or a failed run."""


class ConfigError(TrainingError):
    """A training config file is malformed: unknown key, wrong type, or an impossible value."""


class ArtifactError(TrainingError):
    """A model or mixture artifact is missing, malformed, or fails its sha256 check."""


class TrainingInterrupted(KeyboardInterrupt):
    """Training stopped by Ctrl-C; `checkpoint` is the kept checkpoint to resume from (or None)."""

    def __init__(self, checkpoint: Path | None) -> None:
        super().__init__(f"training interrupted (checkpoint {checkpoint})")
        self.checkpoint = checkpoint
