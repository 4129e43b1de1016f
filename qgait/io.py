"""Files written whole or not at all: a temporary name beside the target, then ``os.replace``; and JSON.

Every writer of the project goes through :func:`atomic_write` (or the text, bytes and JSON forms on top of
it), so an interrupted run never leaves a half-written file under a final name, and every output gets the
same permissions: ``0666`` less the process umask, as ``open()`` would give it (``mkstemp`` alone gives 0600).
Temporary files are named ``.<name>.<random>.tmp<suffix>`` in the target's folder (same filesystem, so the
rename is atomic), and the suffix is kept so writers that choose a format by extension (PNG, ``.pt``) work.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def publishable(path: str | Path) -> None:
    """Give a file the permissions a plain ``open()`` would: 0666 less the umask."""
    os.chmod(path, 0o666 & ~_umask())


def temporary_beside(path: str | Path) -> Path:
    """A new, empty temporary file in ``path``'s folder (created), named ``.<name>.<random>.tmp<suffix>``: write
    it, then :func:`commit` it onto ``path`` (or unlink it). For writers that stream, like a growing log."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp_name)


def commit(tmp: str | Path, path: str | Path) -> Path:
    """Give a finished temporary file the permissions of a plain new file and rename it onto ``path``."""
    publishable(tmp)
    os.replace(tmp, path)
    return Path(path)


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it onto ``path``.

    The parent folder is created. On any exception (KeyboardInterrupt included) the temporary file is removed
    and ``path`` is left as it was. Returns ``path``."""
    tmp = temporary_beside(path)
    try:
        write(tmp)
        return commit(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write bytes to ``path`` atomically."""
    return atomic_write(path, lambda p: p.write_bytes(data))


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write text (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def save_figure(fig: object, path: str | Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG to ``path`` atomically, then close it (also when saving fails)."""
    import matplotlib.pyplot as plt

    try:
        return atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=dpi))
    finally:
        plt.close(fig)


def json_safe(value: object) -> object:
    """``value`` with numpy scalars and arrays made plain, paths made strings, tuples made lists, and NaN or
    infinite floats made ``None`` (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def json_text(obj: object) -> str:
    """``obj`` as indented JSON with sorted keys and a final newline (after :func:`json_safe`)."""
    return json.dumps(json_safe(obj), indent=2, sort_keys=True, allow_nan=False) + "\n"


def write_json(path: str | Path, obj: object) -> Path:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` atomically."""
    return atomic_write_text(path, json_text(obj))


def json_round_trip(obj: object) -> object:
    """``obj`` as it reads back from the JSON that write_json writes (tuples become lists, numpy values
    plain numbers): what to compare a freshly built dict with when checking it against a file."""
    return json.loads(json_text(obj))
