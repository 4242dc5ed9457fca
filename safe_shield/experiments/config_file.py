"""A results folder's ``config.json``: the settings of every result in it, checked on reuse.

The first run writes it; a later run with other settings is refused, so that one folder never
mixes results of two configurations.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .._io import read_checked, write_checked
from ..errors import DamagedFileError, ResultsMismatchError

__all__ = ["check_config"]

#: Kind and format version of ``config.json`` (its ``.sha256`` sidecar names them; a task CSV
#: is a results CSV of :mod:`.results_csv`).
_CONFIG_KIND, _CONFIG_VERSION = "config", 1
_CONFIG_REMEDY = ("restore it, or delete it if every result in that folder was made with "
                  "the settings of this run (else use another output folder)")


def check_config(folder: Path, config: dict[str, Any]) -> None:
    """Refuse to mix results of another configuration (``config``) into ``folder``: the
    first run writes it to ``folder/config.json``, later ones must match it."""
    path = folder / "config.json"
    if path.exists():
        text = read_checked(path, kind=_CONFIG_KIND, version=_CONFIG_VERSION,
                            remedy=_CONFIG_REMEDY)
        try:
            old = json.loads(text)
        except ValueError as error:
            raise DamagedFileError(path, f"verified but not JSON ({error})",
                                   _CONFIG_REMEDY) from None
        if old != config:
            raise ResultsMismatchError(
                f"{folder} holds results of another configuration ({old}), not {config}; "
                "choose another output folder or delete that one"
            )
        return
    write_checked(path, json.dumps(config, indent=2) + "\n", kind=_CONFIG_KIND,
                  version=_CONFIG_VERSION)


