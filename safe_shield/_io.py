"""The files safe_shield writes and reads back: atomic, permission-correct and verified.

- :func:`atomic_open`: write a temporary file beside the target, then rename it over the
  target; the result gets the permissions the umask allows (``0o666 & ~umask``), not
  mkstemp's 0600.
- Sealed files (checkpoints, shield saves, transition counts, comparison results): one ASCII
  header line, then the payload::

      safe-shield-sealed 1 <kind> <version> <payload bytes> <sha256>\\n<payload>

  The SHA-256 covers the header up to the digest and the whole payload, so a changed bit
  anywhere is found. :func:`read_sealed` verifies before it returns a byte, and
  :func:`read_sealed_pickle` unpickles only a verified payload.
- Checked text files (CSV, ``config.json``): the file itself stays plain (pandas, ``csv``,
  ``json`` read it as before) and a sidecar ``<name>.sha256`` in ``sha256sum`` format, with
  a comment line naming the kind and format version, carries its digest
  (``sha256sum -c <name>.sha256`` checks it too). The sidecar is written first, so a file
  never exists without one.
- :func:`remove_stale_temporaries`: the ``.<name>.*.tmp`` files a killed write left.

A file that fails its check raises :class:`~safe_shield.errors.DamagedFileError` naming it and
what to do (docs/design.md §9).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from .errors import DELETE_TO_RERUN, DamagedFileError

__all__ = [
    "atomic_open",
    "read_checked",
    "read_sealed",
    "read_sealed_any",
    "read_sealed_pickle",
    "remove_stale_temporaries",
    "sidecar_path",
    "write_checked",
    "write_sealed",
    "write_sealed_pickle",
]

_MAGIC = b"safe-shield-sealed"
#: The layout of the header line itself (not of any payload).
_CONTAINER = 1
#: A header line is far shorter; a longer first line is no header.
_MAX_HEADER = 256
_SIDECAR_SUFFIX = ".sha256"
_SIDECAR_TAG = "# safe-shield checksum"


def _umask() -> int:
    """The process umask, read without changing it where the OS tells (Linux >= 4.7)."""
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file that replaces ``path`` only when the block exits cleanly.

    A crash (or kill) mid-write leaves the previous file intact, never half a file; the
    temporary it leaves is ``.<name>.<random>.tmp`` beside ``path``
    (:func:`remove_stale_temporaries`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        # mkstemp creates 0600; a results file gets what open() would have given it.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def remove_stale_temporaries(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """Delete the temporaries (``.<name>.*.tmp``) a killed :func:`atomic_open` of any of
    ``paths`` (or of its sidecar) left; return them. Only for files no live process writes."""
    # One listing per folder, not one glob per path: a reproduction's runs folder holds
    # thousands of files, and a glob per file made this quadratic.
    prefixes: dict[Path, list[str]] = {}
    for path in map(Path, paths):
        prefixes.setdefault(path.parent, []).append(f".{path.name}.")
    removed = []
    for folder, starts in prefixes.items():
        if not folder.is_dir():
            continue
        with os.scandir(folder) as entries:
            candidates = [e.name for e in entries if e.name.endswith(".tmp")]
        for name in candidates:  # `.<name>.<anything>.tmp`
            if any(name.startswith(start) and len(name) >= len(start) + 4 for start in starts):
                stale = folder / name
                stale.unlink(missing_ok=True)
                removed.append(stale)
    return removed


def _digest(*parts: bytes) -> str:
    hasher = hashlib.sha256()
    for part in parts:
        hasher.update(part)
    return hasher.hexdigest()


def _check_token(name: str, value: str) -> None:
    if not value or any(c.isspace() for c in value):
        raise ValueError(f"`{name}` must be a non-empty word without spaces, got {value!r}")


# --- sealed files -----------------------------------------------------------------------------

def write_sealed(path: str | os.PathLike, payload: bytes, *, kind: str, version: int) -> None:
    """Write ``payload`` to ``path`` atomically behind a header with ``kind``, format
    ``version`` and the SHA-256 of both."""
    _check_token("kind", kind)
    head = b"%s %d %s %d %d" % (_MAGIC, _CONTAINER, kind.encode("ascii"), int(version),
                                 len(payload))
    with atomic_open(path, "wb") as handle:
        handle.write(head + b" " + _digest(head, payload).encode("ascii") + b"\n")
        handle.write(payload)


def read_sealed_any(path: str | os.PathLike,
                    remedy: str = DELETE_TO_RERUN) -> tuple[str, int, bytes]:
    """(kind, version, payload) of the sealed file ``path``, verified; else
    :class:`~safe_shield.errors.DamagedFileError` with ``remedy``."""
    data = Path(path).read_bytes()
    end = data.find(b"\n", 0, _MAX_HEADER)
    if not data.startswith(_MAGIC + b" ") or end < 0:
        raise DamagedFileError(path, "not a sealed safe_shield file (no header line: "
                                     "damaged, or written by another program)", remedy)
    fields = data[:end].split(b" ")
    payload = data[end + 1:]
    head = data[:end].rpartition(b" ")[0]
    try:
        if len(fields) != 6:
            raise ValueError(len(fields))
        container, kind, version, size = (int(fields[1]), fields[2].decode("ascii"),
                                          int(fields[3]), int(fields[4]))
        digest = fields[5].decode("ascii")
    except (ValueError, UnicodeDecodeError):
        raise DamagedFileError(path, "unreadable header line", remedy) from None
    if _digest(head, payload) != digest:
        what = (f"{len(payload)} payload bytes of {size}: cut short or extended"
                if len(payload) != size else "a changed byte")
        raise DamagedFileError(path, f"checksum mismatch ({what})", remedy)
    if container != _CONTAINER:
        raise DamagedFileError(path, f"sealed-file layout {container}, this safe_shield "
                                     f"reads {_CONTAINER}", remedy)
    return kind, version, payload


def read_sealed(path: str | os.PathLike, *, kind: str, version: int,
                remedy: str = DELETE_TO_RERUN) -> bytes:
    """The verified payload of a file :func:`write_sealed` wrote with ``kind`` and
    ``version``; anything else raises :class:`~safe_shield.errors.DamagedFileError`."""
    found_kind, found_version, payload = read_sealed_any(path, remedy)
    if found_kind != kind:
        raise DamagedFileError(path, f"holds a {found_kind!r} file, not a {kind!r} file",
                               remedy)
    if found_version != version:
        raise DamagedFileError(path, f"{kind} format version {found_version}, this "
                                     f"safe_shield reads version {version}", remedy)
    return payload


def write_sealed_pickle(path: str | os.PathLike, obj: Any, *, kind: str,
                        version: int) -> None:
    """:func:`write_sealed` of ``pickle.dumps(obj)``."""
    write_sealed(path, pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL), kind=kind,
                 version=version)


def read_sealed_pickle(path: str | os.PathLike, *, kind: str, version: int,
                       remedy: str = DELETE_TO_RERUN) -> Any:
    """The object :func:`write_sealed_pickle` stored, unpickled only once verified."""
    payload = read_sealed(path, kind=kind, version=version, remedy=remedy)
    try:
        return pickle.loads(payload)
    except Exception as error:  # verified bytes that do not unpickle here (e.g. moved code)
        raise DamagedFileError(path, f"verified but unreadable ({error!r})", remedy) from None


# --- checked text files -----------------------------------------------------------------------

def sidecar_path(path: str | os.PathLike) -> Path:
    """The checksum file of ``path``: ``<name>.sha256`` beside it."""
    path = Path(path)
    return path.with_name(path.name + _SIDECAR_SUFFIX)


def write_checked(path: str | os.PathLike, text: str, *, kind: str, version: int) -> None:
    """Write ``text`` (UTF-8) to ``path`` and its sidecar checksum, both atomically.

    The sidecar goes first: a kill in between leaves a sidecar without its file, never a
    file that would pass for checked without one.
    """
    _check_token("kind", kind)
    path = Path(path)
    data = text.encode("utf-8")
    with atomic_open(sidecar_path(path), "w") as handle:
        handle.write(f"{_SIDECAR_TAG} {kind} {int(version)}\n{_digest(data)}  {path.name}\n")
    with atomic_open(path, "wb") as handle:
        handle.write(data)


def read_checked(path: str | os.PathLike, *, kind: str, version: int,
                 remedy: str = DELETE_TO_RERUN) -> str:
    """The text of a file :func:`write_checked` wrote, verified against its sidecar; else
    :class:`~safe_shield.errors.DamagedFileError` with ``remedy``."""
    path = Path(path)
    data = path.read_bytes()
    side = sidecar_path(path)
    try:
        lines = side.read_text(encoding="ascii").split("\n")
    except FileNotFoundError:
        raise DamagedFileError(path, f"its checksum file {side.name} is missing",
                               remedy) from None
    except UnicodeDecodeError:
        lines = []
    tag = f"{_SIDECAR_TAG} {kind} "
    if len(lines) != 3 or lines[2] or not lines[0].startswith(tag):
        raise DamagedFileError(path, f"its checksum file {side.name} is damaged or not for "
                                     f"a {kind!r} file", remedy)
    digest, _, name = lines[1].partition("  ")
    if name != path.name:
        raise DamagedFileError(path, f"its checksum file {side.name} is for {name!r}", remedy)
    if _digest(data) != digest:
        raise DamagedFileError(path, "checksum mismatch: the file changed after it was "
                                     f"written (or {side.name} did)", remedy)
    found = lines[0][len(tag):]
    if found != str(int(version)):
        raise DamagedFileError(path, f"{kind} format version {found}, this safe_shield "
                                     f"reads version {version}", remedy)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise DamagedFileError(path, "not UTF-8 text", remedy) from None
