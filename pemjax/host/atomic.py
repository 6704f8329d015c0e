"""Atomic file writes: every file pemjax, its experiments and benchmarks write goes through here.

A writer fills a temporary file next to the target, flushes it to disk and renames it over the
target (``os.replace`` is atomic on POSIX), so a crash at any moment leaves the old file or the
new one, never a torn one.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable, Iterable, Optional


def _tmp_for(path: Path, suffix: str = "") -> Path:
    return path.with_name(f".{path.name}.tmp{os.getpid()}{suffix}")


def atomic_write(path, data: bytes | str) -> None:
    """Write ``data`` (bytes or text) to ``path`` atomically; the parent directory must exist."""
    path = Path(path)
    tmp = _tmp_for(path)
    with open(tmp, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_append(path, lines: Iterable[str]) -> None:
    """Append ``lines`` to ``path`` atomically: copy, append to the copy, rename it over ``path``."""
    path = Path(path)
    tmp = _tmp_for(path)
    shutil.copyfile(path, tmp)
    with open(tmp, "a") as f:
        f.writelines(lines)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json(path, obj: Any, *, indent: Optional[int] = 2, sort_keys: bool = False,
               default: Optional[Callable] = None) -> None:
    """``obj`` as JSON at ``path``, atomically; creates the parent directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(obj, indent=indent, sort_keys=sort_keys, default=default))


def save_figure(fig, path) -> None:
    """Save a matplotlib figure atomically and close it; creates the parent directory."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_for(path, path.suffix)   # keep the suffix: matplotlib picks the format from it
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
