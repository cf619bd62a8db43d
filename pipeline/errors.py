"""Errors raised by the pipeline; messages name the file, topic or field and the reason."""

from forcewatch.base.errors import ForcewatchError


class PipelineError(ForcewatchError):
    """Base error of the pipeline."""


class SchemaError(PipelineError):
    """A table, column or value does not satisfy the canonical episode schema."""


class ReaderError(PipelineError):
    """A log file cannot be read: missing, empty, truncated, or lacking a topic or field."""


class RecipeError(PipelineError):
    """A dataset recipe is malformed: unknown key, wrong type, or an impossible setting."""


class DatasetError(PipelineError):
    """A window dataset on disk is missing, incomplete, or of an unknown format version."""


class ExecutorError(PipelineError):
    """Tasks cannot run: an unknown executor, Ray missing or unreachable, a worker that died."""
