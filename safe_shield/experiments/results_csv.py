"""Results CSV files: written atomically with a ``.sha256`` checksum sidecar, read back verified.

The CSV itself stays plain for pandas and ``csv``; the sidecar names its kind and format
version (``safe_shield._io``). Floats print exactly, so a file read back gives the same numbers.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from .._io import read_checked, write_checked
from ..errors import DamagedFileError

__all__ = ["CSV_KIND", "CSV_VERSION", "read_csv", "write_csv"]

#: Kind and format version of a results CSV (named in its ``.sha256`` sidecar).
CSV_KIND, CSV_VERSION = "results-csv", 1
_CSV_REMEDY = "delete it and run the command that wrote it again"

#: Column types of every results CSV (the rest are floats).
_INT_COLUMNS = {"seed", "episode", "seeds", "episodes", "violations", "overrides"}
_STR_COLUMNS = {"agent", "mode"}
_BOOL_COLUMNS = {"shielded", "mixing", "masking"}


def write_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]],
              columns: Sequence[str]) -> None:
    """Write ``rows`` (only ``columns``, in that order) atomically, with a checksum sidecar
    ``<name>.sha256``; floats print exactly."""
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows([row[c] for c in columns] for row in rows)
    write_checked(path, text.getvalue(), kind=CSV_KIND, version=CSV_VERSION)


def _parse(column: str, text: str) -> Any:
    if column in _STR_COLUMNS:
        return text
    if column in _BOOL_COLUMNS:
        if text not in ("True", "False"):
            raise ValueError(f"column {column!r} holds {text!r}, not True or False")
        return text == "True"
    return int(text) if column in _INT_COLUMNS else float(text)


def read_csv(path: str | os.PathLike, *, verify: bool = True) -> list[dict[str, Any]]:
    """Read a results CSV back: counts as ``int``, ``shielded``, ``mixing`` and ``masking`` as
    ``bool``, ``agent`` and
    ``mode`` as ``str``, the rest ``float``.

    With ``verify`` (the default) the file must match its checksum sidecar and every row
    must be complete, else :class:`~safe_shield.errors.DamagedFileError`; ``verify=False``
    reads a CSV without its sidecar (a copy, or one edited by hand).
    """
    if verify:
        text = read_checked(path, kind=CSV_KIND, version=CSV_VERSION, remedy=_CSV_REMEDY)
    else:
        text = Path(path).read_text(encoding="utf-8")
    reader = csv.DictReader(io.StringIO(text, newline=""))
    rows = []
    for line, row in enumerate(reader, start=2):
        try:
            if None in row or None in row.values():
                raise ValueError("a field too many or too few")
            rows.append({k: _parse(k, v) for k, v in row.items()})
        except ValueError as error:
            raise DamagedFileError(path, f"line {line} is not a row ({error})",
                                   _CSV_REMEDY) from None
    return rows
