"""The base error of forcewatch: the CLI prints its message on one line and exits non-zero."""


class ForcewatchError(Exception):
    """An error a user can act on; its message names the file, topic or field and the reason."""
