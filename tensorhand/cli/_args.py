"""Argument checks shared by the ``tensorhand`` commands (one copy of each).

The ``*_range`` / ``*_type`` functions are argparse ``type=`` checks: a bad value is refused by the parser
before any work (exit code 2, ``argument --x: ...`` naming the option). :func:`check_output` refuses an
output path that cannot be written, also before any work.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from ..errors import InputError

__all__ = ["parse_pair", "int_range", "float_range", "pair_type", "dictionary_type", "dictionary_size",
           "device_type", "check_output"]


def parse_pair(text: str, what: str, low: int = 2, high: int | None = None) -> tuple[int, int]:
    """``"12x9"`` → (12, 9); both counts in [low, high] (InputError naming ``what`` otherwise)."""
    try:
        a, b = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise InputError(f"{what}: expected COLSxROWS such as 12x9, got {text!r}") from None
    if a < low or b < low:
        raise InputError(f"{what}: both counts must be >= {low}, got {text!r}")
    if high is not None and (a > high or b > high):
        raise InputError(f"{what}: both counts must be <= {high}, got {text!r}")
    return a, b


def int_range(low: int, high: int | None = None):
    """argparse ``type=``: a whole number in [low, high]."""
    span = f"≥ {low}" if high is None else f"in [{low}, {high}]"

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number {span}, got {text!r}") from None
        if v < low or (high is not None and v > high):
            raise argparse.ArgumentTypeError(f"expected a whole number {span}, got {v}")
        return v

    parse.__name__ = f"int {span}"
    return parse


def float_range(low: float, high: float, low_open: bool = False):
    """argparse ``type=``: a finite number in [low, high] (``(low, high]`` with ``low_open``)."""
    span = f"{'(' if low_open else '['}{low:g}, {high:g}]"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number in {span}, got {text!r}") from None
        if not math.isfinite(v) or v < low or v > high or (low_open and v == low):
            raise argparse.ArgumentTypeError(f"expected a number in {span}, got {text}")
        return v

    parse.__name__ = f"number in {span}"
    return parse


def pair_type(low: int, high: int):
    """argparse ``type=``: ``COLSxROWS`` / ``WxH`` with both counts in [low, high]."""
    def parse(text: str) -> tuple[int, int]:
        try:
            return parse_pair(text, "value", low, high)
        except InputError as e:
            raise argparse.ArgumentTypeError(str(e).removeprefix("value: ")) from None

    parse.__name__ = "COLSxROWS"
    return parse


def dictionary_type(text: str) -> str:
    """argparse ``type=``: an OpenCV ArUco dictionary name."""
    from ..board import aruco_dictionary

    try:
        aruco_dictionary(text)
    except InputError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def dictionary_size(name: str) -> int:
    """Number of markers in an OpenCV ArUco dictionary."""
    from ..board import aruco_dictionary

    return int(aruco_dictionary(name).bytesList.shape[0])


def device_type(text: str) -> str:
    """argparse ``type=``: a torch device this machine has (``cpu``, ``cuda``, ``cuda:N``, ``mps``)."""
    import torch

    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError, TypeError):
        raise argparse.ArgumentTypeError(f"expected a torch device (cpu, cuda, cuda:N, mps), got {text!r}") from None
    if dev.type == "cpu":
        return text
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise argparse.ArgumentTypeError(f"{text}: CUDA is not available in this torch build/machine; use cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise argparse.ArgumentTypeError(f"{text}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        return text
    if dev.type == "mps" and getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        return text
    raise argparse.ArgumentTypeError(f"device {text!r} is not available on this machine; use cpu")


def check_output(path: Path, option: str, folder: bool = False) -> Path:
    """Refuse an output path that cannot be written, before any work is done.

    Creates the missing parent folders (the folder itself with ``folder``) and
    checks that the place is writable, so a long run does not fail at its last
    step. Raises InputError naming ``option`` and the path.
    """
    path = Path(path)
    target = path if folder else path.parent
    if not folder and path.is_dir():
        raise InputError(f"{option} {path}: is a folder; give a file name")
    if folder and path.exists() and not path.is_dir():
        raise InputError(f"{option} {path}: exists and is not a folder")
    up = target
    while not up.exists() and up != up.parent:
        up = up.parent
    if not up.is_dir():
        raise InputError(f"{option} {path}: {up} is a file, not a folder")
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{option} {path}: cannot create the folder {target} ({e.strerror or e})") from None
    if not os.access(target, os.W_OK | os.X_OK):
        raise InputError(f"{option} {path}: the folder {target} is not writable")
    return path
