"""Shapes and dtypes of the arrays in an .npz without decompressing them.

Listing a 25M-transition MTDiff release (tens of thousands of small files) must be cheap, so `--select`
and the shape checks read only each member's .npy header.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from lerobot_sodp.data.sources.validate import SourceError


def npz_headers(path: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """{key: (shape, dtype)} for every array in the .npz at `path`."""
    out: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for name in zf.namelist():
                if not name.endswith(".npy"):
                    continue
                with zf.open(name) as fh:
                    version = np.lib.format.read_magic(fh)
                    shape, _, dtype = np.lib.format._read_array_header(fh, version)
                out[name[: -len(".npy")]] = (tuple(shape), dtype)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise SourceError(f"{path}: unreadable or truncated .npz file ({type(err).__name__}: {err})") from err
    return out
