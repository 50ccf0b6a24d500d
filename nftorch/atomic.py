"""Atomic file writes: a temporary file in the same directory, flushed and fsynced, then
``os.replace``, so a reader never sees a half-written file and an interrupted write leaves the
previous version intact. Shared by :mod:`nftorch.io` and :mod:`nftorch.plots` (neither imports the
other at module level)."""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import Any

from .errors import ConfigError

PathLike = str | os.PathLike


def _new_file_mode(path: Path) -> int:
    """Permission bits for ``path``: those of the file it replaces, else ``0o666`` less the umask
    (read from ``/proc`` without changing it; ``0o022`` assumed where that is unavailable)."""
    try:
        return path.stat().st_mode & 0o7777
    except OSError:
        pass
    umask = 0o022
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    umask = int(line.split()[1], 8)
                    break
    except (OSError, ValueError):
        pass
    return 0o666 & ~umask


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, creating parent directories; returns the path.

    The bytes go to a temporary file in the destination directory, which is flushed, fsynced and
    renamed over ``path`` with ``os.replace``; the file gets the permissions of the one it replaces,
    or the usual ones for a new file (``0o666`` less the umask). On failure the temporary file is removed and the
    ``OSError`` propagates (``path`` is then unchanged).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = _new_file_mode(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)  # mkstemp creates 0o600
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically; see :func:`atomic_write_bytes`."""
    return atomic_write_bytes(path, text.encode("utf-8"))



def savefig_atomic(fig: Any, path: PathLike, dpi: int = 120) -> Path:
    """Render a matplotlib figure to ``path`` (format from its suffix, default PNG) atomically."""
    path = Path(path)
    fmt = path.suffix[1:].lower() or "png"
    supported = fig.canvas.get_supported_filetypes()
    if fmt not in supported:
        raise ConfigError(f"{path}: unsupported image format {fmt!r} (supported: {', '.join(sorted(supported))})")
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi, bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())
