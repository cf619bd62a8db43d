"""Errors of the export stage; messages name the bundle file and the reason."""

from forcewatch.base.errors import ForcewatchError


class ExportError(ForcewatchError):
    """A model or mixture cannot be exported, or the exported graph fails a check."""


class BundleError(ForcewatchError):
    """A detector bundle is missing a file, malformed, or cannot be loaded."""


class TamperedBundleError(BundleError):
    """A bundle file's sha256 differs from the one recorded in bundle.json."""


class CalibrationError(ForcewatchError):
    """Calibration inputs are missing or unusable (no episodes, no events, bad calibration.json)."""


class GainLawError(ForcewatchError):
    """A gain law's rates or release settings are out of range (DESIGN.md eqs. 7/8)."""
