"""``metrics.jsonl``: one JSON line per (iteration, seed), the evaluation merged into the lines of
evaluation iterations, keys sorted, non-finite numbers written as null."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np

from pemjax.atomic import atomic_append, atomic_write
from pemjax.checkpoint import CheckpointError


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

    Rewritten atomically after every chunk (copy + append + rename), so a crash leaves the previous
    or the new file, never a torn one. On resume (``start`` > 0) it is cut back to the checkpoint's
    iteration (a crash after a chunk's metrics but before its checkpoint) after checking that every
    (iteration, seed) up to it is there exactly once; a damaged file is a ``CheckpointError``."""

    def __init__(self, path: Optional[Path], seeds: int, start: int = 0):
        self.path, self.seeds = path, seeds
        self.evals: Dict[int, Dict[int, Dict[str, Any]]] = {}    # iteration -> seed -> eval row
        if path is None or not path.exists():
            if start and path is not None:
                raise CheckpointError(f"{path} is missing but the checkpoint is at iteration {start}; "
                                      f"cannot resume without the metrics of iterations 1..{start}")
            if path is not None:
                atomic_write(path, "")
            return
        kept, seen = [], set()
        for n, line in enumerate(path.read_text().splitlines(), 1):
            try:
                row = json.loads(line)
                key = (int(row["iteration"]), int(row["seed"]))
            except (ValueError, KeyError, TypeError):
                raise CheckpointError(f"{path} line {n} is unreadable; the run directory is damaged") from None
            if key[0] > start:
                continue   # written after the checkpoint we resume from: that chunk runs again
            if key in seen:
                raise CheckpointError(f"{path} has iteration {key[0]} seed {key[1]} twice; the run directory is damaged")
            seen.add(key)
            kept.append(line)
            if "eval_return" in row:
                self.evals.setdefault(key[0], {})[key[1]] = {k: v for k, v in row.items() if _is_eval_key(k)}
        expected = {(i, s) for i in range(1, start + 1) for s in range(seeds)}
        if seen != expected:
            missing = sorted(expected - seen)[:1]
            raise CheckpointError(f"{path} does not hold every (iteration, seed) up to the checkpoint's iteration "
                                  f"{start} (first missing: {missing}); the run directory is damaged")
        atomic_write(path, "".join(line + "\n" for line in kept))

    def append(self, met: Dict[str, np.ndarray], ev: Dict[str, np.ndarray]) -> None:
        """One chunk's metrics ``[seeds, iters, ...]`` and evaluations ``[seeds, evals, ...]``."""
        its = np.asarray(met["iteration"])            # [seeds, iters]
        ev_its = np.asarray(ev["eval_iteration"])     # [seeds, evals]
        lines = []
        for j in range(its.shape[1]):
            for s in range(its.shape[0]):
                row = {k: jsonable(v[s, j]) for k, v in met.items()}
                it = int(its[s, j])
                hit = np.nonzero(ev_its[s] == it)[0]
                if hit.size:
                    erow = {k: jsonable(v[s, hit[0]]) for k, v in ev.items()}
                    row.update(erow)
                    self.evals.setdefault(it, {})[s] = erow
                row["seed"] = s
                lines.append(json.dumps(row, sort_keys=True) + "\n")
        if self.path is not None:
            atomic_append(self.path, lines)

    @property
    def last_eval_return(self) -> Optional[float]:
        """Mean over seeds of the newest evaluation's return (None before the first)."""
        if not self.evals:
            return None
        return float(np.mean([r["eval_return"] for r in self.evals[max(self.evals)].values()]))

    def eval_arrays(self) -> Dict[str, np.ndarray]:
        """Every evaluation so far as ``[seeds, evals]`` arrays (eval_return, env_steps, ...)."""
        its = sorted(self.evals)
        keys = self.evals[its[0]][0].keys() if its else ()
        return {k: np.array([[_num(self.evals[i][s].get(k)) for i in its] for s in range(self.seeds)])
                for k in keys}
