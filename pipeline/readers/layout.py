"""The layout of a delimited text table (CSV, TSV, .dat, .txt) as a recipe describes it.

`TableLayout` says how pandas splits the file: the separator (a character, `tab` or
`whitespace`), whether a header row names the columns (else `names`, or the 0-based column
index as a string: "0", "1", ...), a comment character and preamble lines to skip.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

SEPARATOR_WORDS = {"tab": "\t", "whitespace": r"\s+"}
TEXT_SUFFIXES = (".csv", ".tsv", ".txt", ".dat")
"""Suffixes read as delimited text tables."""
_GLUE = (";", "\t", "|", " ")  # separators that a comma-split header can hold glued together


@dataclass(frozen=True)
class TableLayout:
    """How a delimited text table is laid out.

    separator: one character, "tab" or "whitespace" (runs of blanks); None: "," ("tab" for
    .tsv). header: whether the first row (after skip_rows) names the columns. names: column
    names (replacing the header row when there is one). comment: lines starting with it are
    skipped. skip_rows: lines before the header (a preamble without a comment mark).
    """

    separator: str | None = None
    header: bool = True
    names: tuple[str, ...] | None = None
    comment: str | None = None
    skip_rows: int = 0

    def read_csv_args(self, suffix: str) -> dict[str, Any]:
        """Keyword arguments of `pandas.read_csv` for a file with this suffix (not names)."""
        sep = self.separator or ("tab" if suffix.lower() == ".tsv" else ",")
        args: dict[str, Any] = {"sep": SEPARATOR_WORDS.get(sep, sep), "skiprows": self.skip_rows}
        if self.comment is not None:
            args["comment"] = self.comment
        return args

    def split_line(self, line: str, suffix: str) -> list[str]:
        """The fields of one data line (for the check of the last row)."""
        sep = self.read_csv_args(suffix)["sep"]
        if sep == r"\s+":
            return line.split()
        import csv

        return next(csv.reader([line], delimiter=sep), [])


DEFAULT_LAYOUT = TableLayout()


def glued_separator(columns: list[str], wanted: str) -> str | None:
    """The separator (word or character) of a one-column header that holds `wanted` glued to
    other names (`t;fx;fy` read with commas), if any."""
    if len(columns) != 1:
        return None
    for sep in _GLUE:
        parts = columns[0].split() if sep == " " else columns[0].split(sep)
        if len(parts) > 1 and wanted in (p.strip() for p in parts):
            return {"\t": "tab", " ": "whitespace"}.get(sep, sep)
    return None


__all__ = [
    "DEFAULT_LAYOUT",
    "SEPARATOR_WORDS",
    "TEXT_SUFFIXES",
    "TableLayout",
    "glued_separator",
]
