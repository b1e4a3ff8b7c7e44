"""Checks on source arrays that fail with a message naming the file, the key and expected vs actual.

Every converter input passes through these before a single frame is written, so a bad buffer stops the
conversion with a precise reason instead of producing a dataset with NaNs or misaligned frames.
"""

from __future__ import annotations

import zipfile
import zlib
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np


class SourceError(ValueError):
    """A source file cannot be converted; the message names the file and key and says why."""


def load_npz(path: Path, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """Read every array of an .npz (or only `keys`), turning unreadable/truncated files into SourceError."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = list(npz.files) if keys is None else [k for k in keys if k in npz.files]
            return {name: np.asarray(npz[name]) for name in names}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as err:
        raise SourceError(f"{path}: unreadable or truncated .npz file ({type(err).__name__}: {err})") from err


def pick_key(arrays: Mapping[str, np.ndarray], path: Path, *names: str, required: bool = True) -> str | None:
    """The first of `names` present in `arrays` (aliases like terminals/dones), or a SourceError."""
    for name in names:
        if name in arrays:
            return name
    if required:
        alternatives = " or ".join(repr(n) for n in names)
        raise SourceError(f"{path}: missing key {alternatives}; the file has keys {sorted(arrays)}")
    return None


def check_array(
    arr: np.ndarray,
    path: Path | str,
    key: str,
    *,
    width: int | None = None,
    ndim: int = 2,
    finite: bool = True,
) -> np.ndarray:
    """Check dims (ndim 1: (T,), ndim 2: (T, width)), numeric dtype and finiteness; return it unchanged."""
    if arr.dtype.kind not in "biuf":
        raise SourceError(f"{path}: key '{key}' expected a numeric array, got dtype {arr.dtype}")
    if ndim == 1 and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != ndim:
        expected = "(T,)" if ndim == 1 else f"(T, {width if width is not None else 'D'})"
        raise SourceError(f"{path}: key '{key}' expected shape {expected}, got {arr.shape}")
    if ndim == 2 and width is not None and arr.shape[1] != width:
        raise SourceError(f"{path}: key '{key}' expected shape (T, {width}), got {arr.shape}")
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        value = arr[tuple(bad)]
        raise SourceError(
            f"{path}: key '{key}' has a non-finite value {value} at index {tuple(int(i) for i in bad)}; "
            "expected finite numbers"
        )
    return arr


def check_lengths(arrays: Mapping[str, np.ndarray], path: Path | str) -> int:
    """All arrays share their first dimension; return it."""
    lengths = {key: len(arr) for key, arr in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise SourceError(f"{path}: arrays of unequal length: {lengths}; expected one length T for every key")
    (length,) = set(lengths.values()) or {0}
    if length == 0:
        raise SourceError(f"{path}: arrays are empty (T=0); expected at least one transition")
    return length


def check_flags(arr: np.ndarray, path: Path | str, key: str) -> np.ndarray:
    """A done/success flag array: 0/1 (or bool) values only, returned as bool."""
    arr = check_array(arr, path, key, ndim=1)
    bad = ~np.isin(arr, (0, 1))
    if bad.any():
        i = int(np.argmax(bad))
        raise SourceError(f"{path}: key '{key}' expected 0/1 flags, got {arr[i]} at index {i}")
    return arr.astype(bool)
