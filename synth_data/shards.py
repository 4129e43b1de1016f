"""Shards of arrays on disk: byte-for-byte deterministic .npz files, written atomically, and atomic JSON.

numpy's own ``savez`` stamps each zip entry with the current time, so the same arrays give different
bytes; here every entry carries a fixed timestamp, so the same seed gives the same file.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

_FIXED_DATE = (1980, 1, 1, 0, 0, 0)


def write_npz(path: str | Path, arrays: dict[str, np.ndarray], compress: bool = True, level: int = 6,
              stored: frozenset[str] = frozenset()) -> None:
    """Write arrays to ``path`` as a numpy .npz with fixed timestamps, via a temporary name and a rename.

    With ``compress`` every entry is deflated at zlib ``level`` except the names in ``stored`` (arrays
    such as noisy images that deflate by little for much CPU time); without it nothing is."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    with zipfile.ZipFile(tmp, "w") as zf:
        for name in sorted(arrays):
            array = np.ascontiguousarray(arrays[name])
            buf = io.BytesIO()
            np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(array))
            header = buf.getvalue()
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_DATE)
            info.file_size = len(header) + array.nbytes
            if compress and name not in stored:
                info.compress_type = zipfile.ZIP_DEFLATED
                _set_level(info, level)
            else:
                info.compress_type = zipfile.ZIP_STORED
            with zf.open(info, "w") as entry:  # the array's bytes go straight in: no copy of the data
                entry.write(header)
                entry.write(memoryview(array.reshape(-1).view(np.uint8)))
    os.replace(tmp, path)


def _set_level(info: zipfile.ZipInfo, level: int) -> None:
    """Set a zip entry's deflate level (``compress_level`` from Python 3.13, ``_compresslevel`` before)."""
    setattr(info, "compress_level" if "compress_level" in dir(zipfile.ZipInfo) else "_compresslevel", level)


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of an .npz file, loaded into memory."""
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def write_json(path: str | Path, obj: object) -> None:
    """Write ``obj`` as indented JSON via a temporary name and a rename."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_jsonable) + "\n")
    os.replace(tmp, path)


def json_round_trip(obj: object) -> object:
    """``obj`` as it reads back from the JSON that write_json writes (tuples become lists, numpy values
    plain numbers): what to compare a freshly built dict with when checking it against a file."""
    return json.loads(json.dumps(obj, sort_keys=True, default=_jsonable))


def _jsonable(value: object) -> object:
    """JSON form of numpy scalars, arrays and paths."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")
