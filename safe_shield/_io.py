"""The files safe_shield writes and reads back: atomic, permission-correct, verified, and data.

- :func:`atomic_open`: write a temporary file beside the target, then rename it over the
  target; the result gets the permissions the umask allows (``0o666 & ~umask``), not
  mkstemp's 0600. A full disk (ENOSPC) raises :class:`~safe_shield.errors.DiskFullError`
  naming the file, the bytes it needs and those free, with the target as it was and the
  temporary removed.
- Sealed files (checkpoints, shield saves, transition counts, comparison results): one ASCII
  header line, then the payload::

      safe-shield-sealed 1 <kind> <version> <payload bytes> <sha256>\\n<payload>

  The SHA-256 covers the header up to the digest and the whole payload, so a changed bit
  anywhere is found. :func:`read_sealed` verifies before it returns a byte.
- Data payloads (:func:`encode_data` / :func:`decode_data`, sealed by
  :func:`write_sealed_data` / :func:`read_sealed_data`): a tree of dicts, lists, JSON
  scalars and numeric numpy arrays as one JSON line followed by the arrays in ``.npy``
  format, read back with ``allow_pickle=False``. Nothing in such a file is code: reading
  one cannot run anything, whoever wrote it. The seal detects damage, not intent, so what
  it holds must still be validated by the reader.
- Checked text files (CSV, ``config.json``): the file itself stays plain (pandas, ``csv``,
  ``json`` read it as before) and a sidecar ``<name>.sha256`` in ``sha256sum`` format, with
  a comment line naming the kind and format version, carries its digest
  (``sha256sum -c <name>.sha256`` checks it too). The sidecar is renamed into place first,
  so a file never exists without one.
- :func:`remove_stale_temporaries`: the ``.<name>.*.tmp`` files a killed write left.

A file that fails its check raises :class:`~safe_shield.errors.DamagedFileError` naming it and
what to do (docs/design.md §9).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import math
import os
import shutil
import tempfile
from collections.abc import Collection, Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from .errors import DELETE_TO_RERUN, DamagedFileError, DiskFullError

__all__ = [
    "atomic_open",
    "decode_data",
    "encode_data",
    "read_checked",
    "read_sealed",
    "read_sealed_any",
    "read_sealed_data",
    "remove_stale_temporaries",
    "sidecar_path",
    "write_checked",
    "write_sealed",
    "write_sealed_data",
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


def _free_bytes(folder: Path) -> int | None:
    """Bytes free for this process in ``folder``'s file system, or None if it cannot tell."""
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


def _is_full(error: BaseException) -> bool:
    return isinstance(error, OSError) and error.errno == errno.ENOSPC


def _temporary(path: Path) -> tuple[int, str]:
    """A new ``.<name>.<random>.tmp`` beside ``path`` (its folder created): (fd, name)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")


def _publish(tmp: str, path: Path) -> None:
    # mkstemp creates 0600; a results file gets what open() would have given it.
    os.chmod(tmp, 0o666 & ~_umask())
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file that replaces ``path`` only when the block exits cleanly.

    A crash (or kill) mid-write leaves the previous file intact, never half a file; the
    temporary it leaves is ``.<name>.<random>.tmp`` beside ``path``
    (:func:`remove_stale_temporaries`). A full disk raises
    :class:`~safe_shield.errors.DiskFullError` (``path`` unchanged, no temporary left).
    """
    path = Path(path)
    try:
        fd, tmp = _temporary(path)
    except OSError as error:
        if _is_full(error):
            raise DiskFullError(path, 1, _free_bytes(path.parent), exact=False) from None
        raise
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        _publish(tmp, path)
    except BaseException as error:
        written = _size(tmp)
        Path(tmp).unlink(missing_ok=True)
        if _is_full(error):  # what reached the disk; the rest of the file was still to come
            raise DiskFullError(path, written, _free_bytes(path.parent), exact=False) from None
        raise


def _size(name: str) -> int:
    try:
        return os.stat(name).st_size
    except OSError:
        return 0


def _write_atomically(files: Sequence[tuple[Path, bytes]]) -> None:
    """Write each (path, data) to a temporary, fsync them all, then rename them in order.

    Nothing is renamed before every temporary is complete, so a full disk (ENOSPC) leaves
    every target as it was and no temporary behind: it raises
    :class:`~safe_shield.errors.DiskFullError` naming the last file, with the bytes of all.
    """
    made: list[tuple[str, Path]] = []
    try:
        for path, data in files:
            fd, tmp = _temporary(path)
            made.append((tmp, path))
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
        for tmp, path in made:
            _publish(tmp, path)
    except BaseException as error:
        for tmp, _ in made:
            Path(tmp).unlink(missing_ok=True)
        if _is_full(error):  # the last file is the one a reader asks for (a sidecar's)
            target = files[-1][0]
            raise DiskFullError(target, sum(len(data) for _, data in files),
                                _free_bytes(target.parent)) from None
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
    data = head + b" " + _digest(head, payload).encode("ascii") + b"\n" + payload
    _write_atomically([(Path(path), data)])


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
    _check_kind(path, found_kind, found_version, kind, version, remedy)
    return payload


def _check_kind(path: str | os.PathLike, found_kind: str, found_version: int, kind: str,
                version: int, remedy: str) -> None:
    if found_kind != kind:
        raise DamagedFileError(path, f"holds a {found_kind!r} file, not a {kind!r} file",
                               remedy)
    if found_version != version:
        raise DamagedFileError(path, f"{kind} format version {found_version}, this "
                                     f"safe_shield reads version {version}", remedy)


def read_sealed_data(path: str | os.PathLike, *, kind: str, version: int,
                     remedy: str = DELETE_TO_RERUN, pickled: Collection[int] = (),
                     pickled_remedy: str | None = None) -> Any:
    """The tree :func:`write_sealed_data` stored, verified and decoded (never unpickled).

    A file of one of the ``pickled`` format versions (written by an earlier safe_shield as a
    pickle) is refused unread, with ``pickled_remedy`` (default ``remedy``); anything else
    that is not a data payload of ``kind`` and ``version`` raises
    :class:`~safe_shield.errors.DamagedFileError` with ``remedy``.
    """
    found_kind, found_version, payload = read_sealed_any(path, remedy)
    if found_kind == kind and found_version in pickled:
        raise DamagedFileError(
            path, f"{kind} format version {found_version} was written by an earlier version "
                  "of safe_shield that stored pickles, which cannot be loaded safely "
                  "(unpickling a file can run any code)", pickled_remedy or remedy)
    _check_kind(path, found_kind, found_version, kind, version, remedy)
    try:
        return decode_data(payload)
    except ValueError as error:
        raise DamagedFileError(path, f"verified but not a data payload ({error})",
                               remedy) from None


def write_sealed_data(path: str | os.PathLike, tree: Any, *, kind: str, version: int) -> None:
    """:func:`write_sealed` of :func:`encode_data` of ``tree``."""
    write_sealed(path, encode_data(tree), kind=kind, version=version)


# --- data payloads: JSON and .npy arrays, nothing that runs -----------------------------------

#: The version of the data payload layout (the first JSON line's ``data``).
_DATA = 1
#: The JSON object standing for the i-th array: {"$array": i}.
_ARRAY_KEY = "$array"
#: numpy dtype kinds a data payload holds: bool, signed and unsigned integers, floats.
_ARRAY_KINDS = frozenset("biuf")


def encode_data(tree: Any) -> bytes:
    """``tree`` as bytes: dicts with string keys, lists (tuples become lists), None, bool,
    int, float, str, and numpy arrays of bool, integer or float dtype (numpy scalars become
    Python ones). One ASCII JSON line holds the tree with each array replaced by
    ``{"$array": i}``, then come the arrays in ``.npy`` format. Anything else raises
    TypeError naming where it is; a dict key ``"$array"`` raises ValueError."""
    blobs: list[bytes] = []

    def walk(node: Any, where: str) -> Any:
        if node is None or isinstance(node, (bool, str)):
            return node
        if isinstance(node, np.bool_):
            return bool(node)
        if isinstance(node, (int, np.integer)):
            return int(node)
        if isinstance(node, (float, np.floating)):
            return float(node)
        if isinstance(node, np.ndarray):
            if node.dtype.kind not in _ARRAY_KINDS or node.dtype.fields is not None:
                raise TypeError(f"{where}: an array of dtype {node.dtype} cannot be stored "
                                "(only bool, integer and float arrays)")
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, node, allow_pickle=False)
            blobs.append(buffer.getvalue())
            return {_ARRAY_KEY: len(blobs) - 1}
        if isinstance(node, dict):
            out = {}
            for key, value in node.items():
                if not isinstance(key, str):
                    raise TypeError(f"{where}: dict key {key!r} is not a string")
                if key == _ARRAY_KEY:
                    raise ValueError(f"{where}: the dict key {_ARRAY_KEY!r} is reserved")
                out[key] = walk(value, f"{where}.{key}")
            return out
        if isinstance(node, (list, tuple)):
            return [walk(value, f"{where}[{i}]") for i, value in enumerate(node)]
        raise TypeError(f"{where}: a {type(node).__name__} cannot be stored in a data file")

    tree = walk(tree, "data")
    head = json.dumps({"data": _DATA, "arrays": [len(b) for b in blobs], "tree": tree},
                      ensure_ascii=True, separators=(",", ":"))
    return head.encode("ascii") + b"\n" + b"".join(blobs)


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        repeated = sorted({k for k, _ in pairs if sum(1 for j, _ in pairs if j == k) > 1})
        raise ValueError(f"a JSON object repeats the key(s) {repeated}")
    return out


def decode_data(payload: bytes) -> Any:
    """The tree :func:`encode_data` made of ``payload``; ValueError saying what is wrong.

    The arrays are read with ``allow_pickle=False`` after their headers are checked (a
    numeric dtype, a size that matches the bytes there), so no payload can run code or make
    this allocate more than it holds.
    """
    end = payload.find(b"\n")
    if end < 0:
        raise ValueError("no JSON line")
    try:
        head = json.loads(payload[:end].decode("ascii"), object_pairs_hook=_unique_keys)
    except (UnicodeDecodeError, ValueError, RecursionError) as error:
        raise ValueError(f"its first line is not JSON: {error}") from None
    if not isinstance(head, dict) or set(head) != {"data", "arrays", "tree"} \
            or head["data"] != _DATA or isinstance(head["data"], bool):
        raise ValueError("its JSON line is not a data header")
    sizes = head["arrays"]
    if not isinstance(sizes, list) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in sizes):
        raise ValueError("its array sizes are not a list of byte counts")
    rest = memoryview(payload)[end + 1:]
    if sum(sizes) != len(rest):
        raise ValueError(f"{len(rest)} bytes of arrays, the header says {sum(sizes)}")
    arrays, offset = [], 0
    for i, size in enumerate(sizes):
        arrays.append(_read_npy(bytes(rest[offset:offset + size]), i))
        offset += size
    used: set[int] = set()

    def walk(node: Any) -> Any:
        if isinstance(node, dict):
            if _ARRAY_KEY in node:
                index = node[_ARRAY_KEY]
                if len(node) != 1 or not isinstance(index, int) or isinstance(index, bool) \
                        or not 0 <= index < len(arrays) or index in used:
                    raise ValueError(f"a bad array reference {node!r}")
                used.add(index)
                return arrays[index]
            return {key: walk(value) for key, value in node.items()}
        if isinstance(node, list):
            return [walk(value) for value in node]
        return node

    try:
        tree = walk(head["tree"])
    except RecursionError:
        raise ValueError("its tree is nested too deeply") from None
    if len(used) != len(arrays):
        raise ValueError(f"{len(arrays) - len(used)} array(s) that the tree never uses")
    return tree


def _read_npy(blob: bytes, index: int) -> np.ndarray:
    """Array ``index`` of a payload from its ``.npy`` bytes, checked before it is read."""
    buffer = io.BytesIO(blob)
    try:
        version = np.lib.format.read_magic(buffer)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(buffer)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(buffer)
        else:
            raise ValueError(f".npy version {version}")
        if dtype.kind not in _ARRAY_KINDS or dtype.fields is not None or dtype.hasobject:
            raise ValueError(f"dtype {dtype}")
        if any(n < 0 for n in shape) or \
                math.prod(shape) * dtype.itemsize != len(blob) - buffer.tell():
            raise ValueError(f"shape {shape} of {dtype} in {len(blob) - buffer.tell()} bytes")
        buffer.seek(0)
        return np.load(buffer, allow_pickle=False)
    except Exception as error:  # whatever numpy makes of a crafted header
        raise ValueError(f"array {index} is not a numeric .npy array ({error})") from None

# --- checked text files -----------------------------------------------------------------------

def sidecar_path(path: str | os.PathLike) -> Path:
    """The checksum file of ``path``: ``<name>.sha256`` beside it."""
    path = Path(path)
    return path.with_name(path.name + _SIDECAR_SUFFIX)


def write_checked(path: str | os.PathLike, text: str, *, kind: str, version: int) -> None:
    """Write ``text`` (UTF-8) to ``path`` and its sidecar checksum, both atomically.

    Both are written completely before either is renamed into place, the sidecar first: a
    kill between the two renames leaves a new sidecar beside the old file (or none), never
    a file that would pass for checked without one; a full disk changes neither.
    """
    _check_token("kind", kind)
    path = Path(path)
    data = text.encode("utf-8")
    side = f"{_SIDECAR_TAG} {kind} {int(version)}\n{_digest(data)}  {path.name}\n"
    _write_atomically([(sidecar_path(path), side.encode("ascii")), (path, data)])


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
