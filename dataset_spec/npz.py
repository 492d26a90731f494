"""The one reader of ``.npz`` array archives a user hands in (frames, predictions, volumes).

A frame or prediction file may be truncated (a copy that stopped, a full disk), foreign (another program's zip)
or hostile (a zip bomb, a pickled object). :func:`read_npz` turns each of these into a ``ValueError`` that names
the file, before anything large is allocated: the archive's member sizes are read from its zip directory and
bounded first, and nothing is unpickled.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Iterable

import numpy as np

#: Largest total of uncompressed array bytes one archive may hold (a 4K RGB-D frame with every pass is ~0.3 GiB).
MAX_NPZ_BYTES = 4 << 30


class NpzError(ValueError):
    """An archive that is not a readable ``.npz`` of arrays, or lacks a required field."""


def read_npz(path: Path | str, required: Iterable[str] = (), what: str = "file",
             max_bytes: int = MAX_NPZ_BYTES) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` at ``path``, by field name.

    Parameters
    ----------
    path : the archive.
    required : field names that must be present (the error lists the fields it has).
    what : what the file is, for the message ("frame", "prediction", ...).
    max_bytes : bound on the sum of the members' uncompressed sizes, checked before any is read.

    Raises
    ------
    FileNotFoundError : ``path`` does not exist.
    NpzError : truncated, foreign, too large, holding objects (pickles), or missing a required field.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} not found")
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise NpzError(f"{path}: not a readable {what} .npz (truncated or not an array archive: {exc})") from None
    foreign = [m.filename for m in members if not m.filename.endswith(".npy")]
    if foreign:
        raise NpzError(f"{path}: not a readable {what} .npz (member '{foreign[0]}' is not a .npy array)")
    total = sum(m.file_size for m in members)
    if total > max_bytes:
        raise NpzError(f"{path}: {what} .npz would unpack to {total / 2**30:.1f} GiB (limit {max_bytes / 2**30:.1f} GiB)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # zlib, EOF, CRC and header errors of a damaged member; ValueError for object arrays
        raise NpzError(f"{path}: not a readable {what} .npz ({type(exc).__name__}: {exc})") from None
    missing = [k for k in required if k not in data]
    if missing:
        raise NpzError(f"{path}: {what} lacks field '{missing[0]}' (has {sorted(data)})")
    return data
