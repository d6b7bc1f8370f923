"""One way to read an input file and check its values: every failure is an ``InputError`` naming the file.

Every loader of tensorhand (``rig.json``, ``detections.npz``, layout YAML,
``session.yaml``, board JSON, overrides CSV) goes through these helpers, so
"file not found", "a folder, not a file", "not readable", "not UTF-8 text",
"not valid JSON/YAML" and "not a .npz archive" read the same everywhere and
no raw library exception (``UnicodeDecodeError``, ``yaml.YAMLError``, NumPy's
``allow_pickle`` hint, ``RecursionError`` of a deeply nested file) reaches
the user.

The value checkers (:func:`check_keys`, :func:`as_number`, :func:`as_int`)
do what JSON/YAML types do not: ``true`` is not a number (``bool`` is an
``int`` in Python), ``"30"`` is not a number, NaN and infinities are not
accepted, and an unknown key gets the nearest known one suggested (a typo
such as ``limit_deg`` must not be silently ignored).
"""

from __future__ import annotations

import difflib
import json
import math
import os
from pathlib import Path
from typing import Any, Collection, Iterable

import numpy as np

from ..errors import InputError

__all__ = ["read_text", "read_json", "read_yaml", "read_npz", "check_keys", "as_number", "as_int",
           "as_str", "type_name"]

#: first bytes of a zip archive (a local file header, or the end record of an empty archive)
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_MAGIC = b"\x93NUMPY"


def type_name(v: Any) -> str:
    """A user-facing name of a parsed JSON/YAML value's type (``true`` → ``a boolean``)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"a boolean ({str(v).lower()})"
    if isinstance(v, str):
        return f"a string ({v[:40]!r})"
    if isinstance(v, (int, float)):
        return f"the number {v!r}"
    if isinstance(v, dict):
        return "a mapping"
    if isinstance(v, (list, tuple)):
        return f"a list of {len(v)}"
    return type(v).__name__


def _existing_file(path: str | os.PathLike, what: str) -> Path:
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: {what} not found")
    if p.is_dir():
        raise InputError(f"{p}: is a folder; expected a {what}")
    return p


def read_bytes(path: str | os.PathLike, what: str = "file") -> bytes:
    """The bytes of ``path``; ``InputError`` if it is missing, a folder or unreadable."""
    p = _existing_file(path, what)
    try:
        return p.read_bytes()
    except OSError as e:
        raise InputError(f"{p}: cannot read the {what} ({e.strerror or e})") from None


def read_text(path: str | os.PathLike, what: str = "file") -> str:
    """UTF-8 text of ``path`` (a leading byte-order mark is dropped, as Excel and Notepad write one)."""
    p = Path(path)
    data = read_bytes(p, what)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"{p}: not a {what} (not UTF-8 text: byte {e.start} is {data[e.start:e.start + 1]!r}; "
                         "save it as UTF-8)") from None


def read_json(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """Parse a JSON file.

    ``NaN``/``Infinity`` literals parse (Python's ``json`` writes them, e.g. in
    a report kept in ``rig.json``); the value checkers refuse them where a
    number is used.
    """
    p = Path(path)
    text = read_text(p, what)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{p}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except RecursionError:
        raise InputError(f"{p}: not a usable {what} (nested too deeply)") from None
    except ValueError as e:  # e.g. Python's limit on the digits of an integer
        why = "an integer with too many digits" if "digits" in str(e) else str(e)
        raise InputError(f"{p}: not a usable {what} ({why})") from None


def read_yaml(path: str | os.PathLike, what: str = "YAML file") -> Any:
    """Parse a YAML file with ``yaml.safe_load`` (no object construction)."""
    import yaml

    p = Path(path)
    text = read_text(p, what)
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's parser where built in: same results, faster
    try:
        return yaml.load(text, Loader=loader)  # noqa: S506 - a SafeLoader
    except yaml.MarkedYAMLError as e:
        mark = f" (line {e.problem_mark.line + 1}, column {e.problem_mark.column + 1})" if e.problem_mark else ""
        raise InputError(f"{p}: not valid YAML{mark}: {e.problem or e.context or 'syntax error'}") from None
    except (yaml.YAMLError, ValueError, TypeError, OverflowError, RecursionError) as e:
        # ValueError/OverflowError: e.g. a timestamp like 2020-13-45 that PyYAML cannot construct
        raise InputError(f"{p}: not valid YAML ({type(e).__name__}: {e})") from None


def read_npz(path: str | os.PathLike, what: str = "tensorhand .npz file") -> dict[str, np.ndarray]:
    """All arrays of a ``.npz`` archive, never unpickling anything.

    Anything that is not a zip archive of plain ``.npy`` arrays (a text file,
    a lone ``.npy``, a pickle, an archive with object arrays or other members)
    raises ``InputError`` saying it is not a ``what``.
    """
    p = _existing_file(path, what)
    try:
        with p.open("rb") as fh:
            head = fh.read(6)
    except OSError as e:
        raise InputError(f"{p}: cannot read the {what} ({e.strerror or e})") from None
    if head.startswith(_NPY_MAGIC):
        raise InputError(f"{p}: not a {what}: it is a single NumPy .npy array, not a .npz archive of named arrays")
    if not head.startswith(_ZIP_MAGIC):
        raise InputError(f"{p}: not a {what} (a .npz file is a zip archive; this file "
                         f"{'is empty' if not head else 'starts with ' + repr(head[:4])})")
    out: dict[str, np.ndarray] = {}
    try:
        with np.load(p, allow_pickle=False) as z:
            for k in z.files:
                try:
                    v = z[k]
                except ValueError:  # an object array: would need unpickling
                    raise InputError(f"{p}: not a {what}: key {k!r} holds Python objects (pickled data), "
                                     "which tensorhand never loads") from None
                if not isinstance(v, np.ndarray):  # a zip member that is not a .npy array
                    raise InputError(f"{p}: not a {what}: member {k!r} is not a NumPy array")
                out[k] = v
    except InputError:
        raise
    except MemoryError:
        raise InputError(f"{p}: not a usable {what}: an array in it is too large for this machine's memory") \
            from None
    except Exception as e:  # noqa: BLE001 - untrusted bytes: zipfile, zlib, bz2, lzma and NumPy header errors alike
        raise InputError(f"{p}: not a {what} (corrupt or truncated archive: {type(e).__name__})") from None
    return out


def check_keys(
    d: dict, known: Collection[str], where: str, required: Iterable[str] = (), what: str = "key",
) -> None:
    """Unknown keys are errors naming ``where``, the key and the nearest known key; required keys must be present."""
    for k in d:
        if not isinstance(k, str) or k not in known:
            near = difflib.get_close_matches(str(k), sorted(known), n=1, cutoff=0.6)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise InputError(f"{where}: unknown {what} {k!r}{hint}; known: {sorted(known)}")
    missing = [k for k in required if k not in d]
    if missing:
        raise InputError(f"{where}: missing {what}(s) {missing}")


def as_number(
    v: Any, where: str, *, positive: bool = False, nonnegative: bool = False,
    low: float | None = None, high: float | None = None,
) -> float:
    """A finite real number (``int`` or ``float`` but not ``bool`` or a string), optionally in a range."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise InputError(f"{where}: expected a number, got {type_name(v)}")
    try:
        x = float(v)
    except OverflowError:  # an integer too large for a float
        raise InputError(f"{where}: expected a finite number, got an integer of {int(v).bit_length()} bits") from None
    if not math.isfinite(x):
        raise InputError(f"{where}: expected a finite number, got {v!r}")
    if positive and not x > 0:
        raise InputError(f"{where}: expected a positive number, got {v!r}")
    if nonnegative and x < 0:
        raise InputError(f"{where}: expected a number >= 0, got {v!r}")
    if (low is not None and x < low) or (high is not None and x > high):
        raise InputError(f"{where}: {v!r} is outside the plausible range [{low}, {high}]")
    return x


def as_int(v: Any, where: str, *, low: int | None = None, high: int | None = None) -> int:
    """An integer (not ``bool``, not ``2.5``, not ``"3"``), optionally in ``[low, high]``."""
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise InputError(f"{where}: expected an integer, got {type_name(v)}")
    i = int(v)
    if (low is not None and i < low) or (high is not None and i > high):
        rng = f">= {low}" if high is None else f"<= {high}" if low is None else f"in [{low}, {high}]"
        raise InputError(f"{where}: expected an integer {rng}, got {i}")
    return i


def as_str(v: Any, where: str, *, nonempty: bool = True) -> str:
    """A string (YAML ``name: 12`` is a number, not a name)."""
    if not isinstance(v, str):
        raise InputError(f"{where}: expected a string, got {type_name(v)}")
    if nonempty and not v.strip():
        raise InputError(f"{where}: expected a non-empty string")
    return v
