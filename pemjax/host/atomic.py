"""Atomic file writes: every file pemjax, its experiments and benchmarks write goes through here.

A writer fills a temporary file next to the target, flushes it to disk and renames it over the
target (``os.replace`` is atomic on POSIX), so a crash at any moment leaves the old file or the
new one, never a torn one. The one exception is ``append_lines``, for the run's ``metrics.jsonl``:
rewriting a file that grows every chunk would cost its whole size each time, so its lines are
appended in place and a torn last line is the reader's to drop.
"""
from __future__ import annotations

import json
import os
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


def append_lines(path, lines: Iterable[str]) -> None:
    """Append ``lines`` (each ending in a newline) to ``path`` in place, in one write, flushed to disk.
    Not atomic: a crash in the middle can leave a torn last line, without its newline, which the
    reader must drop (``MetricsLog`` does: it is a line of a chunk after the newest checkpoint)."""
    with open(path, "a") as f:
        f.write("".join(lines))
        f.flush()
        os.fsync(f.fileno())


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
