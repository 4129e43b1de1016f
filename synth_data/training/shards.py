"""Shards of arrays on disk: byte-for-byte deterministic .npz files, written atomically.

numpy's own ``savez`` stamps each zip entry with the current time, so the same arrays give different
bytes; here every entry carries a fixed timestamp, so the same seed gives the same file. The .npz is a
plain zip archive (read by numpy.load and any zip tool); its deflated entries are compressed by ISA-L
(the ``isal`` package: standard deflate, faster than zlib at a similar ratio for these arrays),
or by zlib where isal is not installed (``DEFLATE`` names which).
"""

from __future__ import annotations

import io
import struct
import zipfile
from pathlib import Path

import numpy as np

from qgait.io import atomic_write

try:
    import isal
    from isal import isal_zlib as _deflate

    DEFLATE = f"isal {isal.__version__}"
except ImportError:  # pragma: no cover - isal is a dependency; zlib keeps the files readable without it
    import zlib as _deflate

    DEFLATE = f"zlib {_deflate.ZLIB_RUNTIME_VERSION}"

_FIXED_DATE = (1980, 1, 1, 0, 0, 0)
_DOS_TIME, _DOS_DATE = 0, (0 << 9) | (1 << 5) | 1  # 1980-01-01 00:00:00 in MS-DOS form
_ZIP32_LIMIT = 0xFFFF_FFFF
"""Sizes and offsets at or over this need the ZIP64 extensions: such files are written by zipfile instead."""


def write_npz(path: str | Path, arrays: dict[str, np.ndarray], compress: bool = True, level: int = 6,
              stored: frozenset[str] = frozenset()) -> None:
    """Write arrays to ``path`` as a numpy .npz with fixed timestamps, via a temporary name and a rename.

    With ``compress`` every entry is deflated at ``level`` (zlib's scale, 1-9; ISA-L's levels 1-3 are used as
    levels 1-2, 3-5 and 6-9) except the names in ``stored`` (arrays such as noisy images that deflate by
    little for much CPU time); without it nothing is."""
    def write(tmp: Path) -> None:
        try:
            _write_zip(tmp, arrays, compress, level, stored)
        except _NeedsZip64Error:
            _write_zip64(tmp, arrays, compress, level, stored)

    atomic_write(path, write)


class _NeedsZip64Error(Exception):
    """An entry or the archive is too large for a plain zip (or a name needs zipfile's UTF-8 flag)."""


def _contiguous(value: np.ndarray) -> np.ndarray:
    """The value as a C-contiguous array of its own shape (0-d stays 0-d, as np.ascontiguousarray would not)."""
    array = np.asarray(value)
    return array if array.flags.c_contiguous else np.ascontiguousarray(array)


def _npy_header(array: np.ndarray) -> bytes:
    """The .npy header (format 1.0) of an array."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(array))
    return buf.getvalue()


def _deflate_level(level: int) -> int:
    """The compressor's level for a zlib-scale level 1-9."""
    if DEFLATE.startswith("isal"):
        return 1 if level <= 2 else (2 if level <= 5 else 3)
    return level


def _write_zip(path: Path, arrays: dict[str, np.ndarray], compress: bool, level: int,
               stored: frozenset[str]) -> None:
    """A plain zip archive of .npy entries, sorted by name: local headers, data, central directory."""
    central, offset = [], 0
    with open(path, "wb") as f:
        for name in sorted(arrays):
            array = _contiguous(arrays[name])
            header, data = _npy_header(array), memoryview(array.reshape(-1).view(np.uint8))
            size = len(header) + array.nbytes
            crc = _deflate.crc32(data, _deflate.crc32(header))
            method = 8 if compress and name not in stored else 0
            if method:
                packer = _deflate.compressobj(_deflate_level(level), _deflate.DEFLATED, -15)
                body = [packer.compress(header), packer.compress(data), packer.flush()]
            else:
                body = [header, data]
            packed = sum(len(b) for b in body)
            if max(size, packed, offset) >= _ZIP32_LIMIT or not name.isascii():  # (zipfile flags UTF-8 names)
                raise _NeedsZip64Error
            entry = f"{name}.npy".encode()
            fields = (20, 0, method, _DOS_TIME, _DOS_DATE, crc, packed, size, len(entry))
            f.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, *fields, 0) + entry)
            for b in body:
                f.write(b)
            central.append(struct.pack("<IH", 0x02014B50, 20) + struct.pack("<HHHHHIIIHHHHHII", *fields, 0, 0, 0, 0,
                                                                             0, offset) + entry)
            offset += 30 + len(entry) + packed
        directory = b"".join(central)
        if offset + len(directory) >= _ZIP32_LIMIT or len(central) >= 0xFFFF:
            raise _NeedsZip64Error
        f.write(directory)
        f.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(central), len(central), len(directory), offset, 0))


def _write_zip64(path: Path, arrays: dict[str, np.ndarray], compress: bool, level: int,
                 stored: frozenset[str]) -> None:
    """The same archive through zipfile (with ZIP64 records where needed; deflated by zlib)."""
    with zipfile.ZipFile(path, "w", allowZip64=True) as zf:
        for name in sorted(arrays):
            array = _contiguous(arrays[name])
            header = _npy_header(array)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_FIXED_DATE)
            info.file_size = len(header) + array.nbytes
            if compress and name not in stored:
                info.compress_type = zipfile.ZIP_DEFLATED
                _set_level(info, level)
            else:
                info.compress_type = zipfile.ZIP_STORED
            with zf.open(info, "w", force_zip64=info.file_size >= _ZIP32_LIMIT) as entry:
                entry.write(header)
                entry.write(memoryview(array.reshape(-1).view(np.uint8)))


def _set_level(info: zipfile.ZipInfo, level: int) -> None:
    """Set a zip entry's deflate level (``compress_level`` from Python 3.13, ``_compresslevel`` before)."""
    setattr(info, "compress_level" if "compress_level" in dir(zipfile.ZipInfo) else "_compresslevel", level)


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of an .npz file, loaded into memory."""
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}
