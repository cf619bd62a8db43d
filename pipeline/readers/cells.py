"""Table cells that hold a list or tuple (`"(0.1, 0.2, 0.3)"`), addressed as `column[i]`.

Some tools export a vector message field as one column of Python/JSON sequence text. A field
`force[1]` of a table whose `force` column holds such text is element 1 of every cell.
"""

from __future__ import annotations

import re

import numpy as np
import numpy.typing as npt
import pandas as pd

from pipeline.errors import ReaderError

_ELEMENT = re.compile(r"^(.+)\[(\d+)\]$")
_SPLIT = r"[,;\s]+"


def element_of(field: str, columns: list[str]) -> tuple[str, int] | None:
    """(column, index) when `field` is `column[i]` of a column that exists (and `field` not)."""
    if field in columns:
        return None
    match = _ELEMENT.match(field)
    if match is None or match.group(1) not in columns:
        return None
    return match.group(1), int(match.group(2))


def looks_like_sequence(value: object) -> bool:
    """Whether a cell's text is a bracketed sequence of numbers."""
    text = str(value).strip()
    return len(text) > 1 and text[0] in "([" and text[-1] in ")]"


def split_cells(column: pd.Series, name: str, file: str, row0: int) -> npt.NDArray[np.float64]:
    """The numbers (n, m) of sequence cells (n,) that all hold m numbers."""
    text = column.astype(str).str.strip().str.strip("()[]").str.strip()
    parts = text.str.split(_SPLIT, regex=True).tolist()
    sizes = np.array([len(cell) for cell in parts])
    if len(sizes) and not (sizes == sizes[0]).all():
        i = int(np.argmax(sizes != sizes[0]))
        raise ReaderError(
            f"column {name} of {file}: row {row0 + i} holds {sizes[i]} values "
            f"({column.iloc[i]!r}), row {row0} holds {sizes[0]}"
        )
    try:
        return np.array(parts, dtype=np.float64).reshape(len(column), -1)
    except ValueError:
        for i, cell in enumerate(parts):
            try:
                [float(v) for v in cell]
            except ValueError:
                raise ReaderError(
                    f"column {name} of {file}: row {row0 + i} holds {column.iloc[i]!r}, "
                    "not a sequence of numbers"
                ) from None
        raise


__all__ = ["element_of", "looks_like_sequence", "split_cells"]
