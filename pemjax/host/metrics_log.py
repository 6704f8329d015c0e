"""``metrics.jsonl``: one JSON line per (iteration, run), the evaluation merged into the lines of
evaluation iterations, keys sorted, non-finite numbers written as null."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np

from pemjax.host.atomic import append_lines, atomic_write
from pemjax.host.checkpoint import CheckpointError


def jsonable(x: Any) -> Any:
    """A numpy/JAX value as plain JSON: scalars as numbers (NaN/inf as None), arrays as lists."""
    x = np.asarray(x)
    if x.ndim == 0:
        v = x.item()
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v
    return [jsonable(v) for v in x]


def _is_eval_key(k: str) -> bool:
    return k.startswith("eval_") or k == "env_steps"


def _num(v):
    return np.nan if v is None else v


class MetricsLog:
    """The run's ``metrics.jsonl`` (or only its evaluations in memory when ``path`` is None).

    One line per (iteration, run); a run is a seed (``"seed"``) and, in a sweep (``points`` > 1),
    a sweep point (``"point"``, the index into the config's ``sweep_points()``); run r is point
    r // seeds, seed r % seeds. Each chunk's lines are appended in one write after the chunk (and
    before its checkpoint); a crash in that write leaves a torn last line without its newline. On
    resume (``start`` > 0) the file is cut back to the checkpoint's iteration (dropping the lines of
    a chunk whose checkpoint was never written, a torn last line among them; rewritten atomically,
    once) after checking that every (iteration, run) up to it is there exactly once; any other
    damage is a ``CheckpointError``. ``write=False`` (the other processes of a distributed
    run) reads the file but never changes it."""

    def __init__(self, path: Optional[Path], seeds: int, start: int = 0, points: int = 1, write: bool = True):
        self.path, self.seeds, self.points = path, seeds, points
        self.write = write and path is not None
        self.evals: Dict[int, Dict[int, Dict[str, Any]]] = {}    # iteration -> run -> eval row
        if path is None or not path.exists():
            if start and path is not None:
                raise CheckpointError(f"{path} is missing but the checkpoint is at iteration {start}; "
                                      f"cannot resume without the metrics of iterations 1..{start}")
            if self.write:
                atomic_write(path, "")
            return
        kept, seen = [], set()
        text = path.read_text()
        lines = text.splitlines()
        for n, line in enumerate(lines, 1):
            try:
                row = json.loads(line)
                key = (int(row["iteration"]), int(row.get("point", 0)) * seeds + int(row["seed"]))
            except (ValueError, KeyError, TypeError):
                if n == len(lines) and not text.endswith("\n"):
                    break   # a torn last line: the append of a chunk after the checkpoint was cut short
                raise CheckpointError(f"{path} line {n} is unreadable; the run directory is damaged") from None
            if key[0] > start:
                continue   # written after the checkpoint we resume from: that chunk runs again
            if key in seen:
                raise CheckpointError(f"{path} has iteration {key[0]} {self.describe(key[1])} twice; "
                                      f"the run directory is damaged")
            seen.add(key)
            kept.append(line)
            if "eval_return" in row:
                self.evals.setdefault(key[0], {})[key[1]] = {k: v for k, v in row.items() if _is_eval_key(k)}
        expected = {(i, r) for i in range(1, start + 1) for r in range(seeds * points)}
        if seen != expected:
            it, run = min(expected - seen) if expected - seen else min(seen - expected)
            raise CheckpointError(f"{path} does not hold every (iteration, seed) up to the checkpoint's iteration "
                                  f"{start} (first missing or extra: iteration {it} {self.describe(run)}); "
                                  f"the run directory is damaged")
        if self.write and len(kept) != len(lines):
            atomic_write(path, "".join(line + "\n" for line in kept))

    def describe(self, run: int) -> str:
        """``"seed s"``, or ``"point p seed s"`` in a sweep."""
        p, s = divmod(run, self.seeds)
        return f"point {p} seed {s}" if self.points > 1 else f"seed {s}"

    def append(self, met: Dict[str, np.ndarray], ev: Dict[str, np.ndarray]) -> None:
        """One chunk's metrics ``[runs, iters, ...]`` and evaluations ``[runs, evals, ...]``."""
        its = np.asarray(met["iteration"])            # [runs, iters]
        ev_its = np.asarray(ev["eval_iteration"])     # [runs, evals]
        lines = []
        for j in range(its.shape[1]):
            for r in range(its.shape[0]):
                row = {k: jsonable(v[r, j]) for k, v in met.items()}
                it = int(its[r, j])
                hit = np.nonzero(ev_its[r] == it)[0]
                if hit.size:
                    erow = {k: jsonable(v[r, hit[0]]) for k, v in ev.items()}
                    row.update(erow)
                    self.evals.setdefault(it, {})[r] = erow
                point, row["seed"] = divmod(r, self.seeds)
                if self.points > 1:
                    row["point"] = point
                lines.append(json.dumps(row, sort_keys=True) + "\n")
        if self.write:
            append_lines(self.path, lines)

    @property
    def last_eval_return(self) -> Optional[float]:
        """Mean over seeds of the newest evaluation's return (None before the first)."""
        if not self.evals:
            return None
        return float(np.mean([r["eval_return"] for r in self.evals[max(self.evals)].values()]))

    def eval_arrays(self) -> Dict[str, np.ndarray]:
        """Every evaluation so far as ``[runs, evals]`` arrays (eval_return, env_steps, ...)."""
        its = sorted(self.evals)
        keys = self.evals[its[0]][0].keys() if its else ()
        runs = range(self.seeds * self.points)
        return {k: np.array([[_num(self.evals[i][r].get(k)) for i in its] for r in runs]) for k in keys}
