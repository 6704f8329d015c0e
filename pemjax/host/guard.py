"""The NaN guard: after every chunk, the first non-finite loss, gradient norm or parameter stops
the run before anything of that chunk is written."""
from __future__ import annotations

from typing import Callable, Dict, Optional, Sequence, Tuple

import numpy as np


class NonFiniteError(RuntimeError):
    """Training produced a NaN/inf loss, gradient or parameter; the message names where."""


#: the engine's count of non-finite parameter entries, checked after the family's own metrics
PARAMS = "nonfinite_params"


def find_nonfinite(met: Dict[str, np.ndarray], guarded: Sequence[str]) -> Optional[Tuple[int, int, str]]:
    """The first (iteration, run, quantity) among ``guarded`` metrics (``[runs, iters, ...]``
    arrays) and the engine's ``nonfinite_params`` that is not finite. Within one iteration the
    quantity listed first wins (losses before gradients before parameters)."""
    first = None
    for name in (*guarded, PARAMS):
        if name not in met:
            continue
        v = np.asarray(met[name])
        bad = (v != 0) if name == PARAMS else ~np.isfinite(v)
        bad = bad.reshape(bad.shape[0], bad.shape[1], -1).any(axis=-1)   # [runs, iters]
        if bad.any():
            seeds, cols = np.nonzero(bad)
            j = int(cols.min())
            s = int(seeds[cols == j].min())
            it = int(np.asarray(met["iteration"])[s, j])
            if first is None or it < first[0]:
                first = (it, s, "parameters" if name == PARAMS else name)
    return first


def check(met: Dict[str, np.ndarray], guarded: Sequence[str], last_good: Optional[int], ckpt_dir,
          describe: Callable[[int], str] = lambda run: f"seed {run}") -> None:
    """Raise ``NonFiniteError`` naming the first non-finite quantity, its iteration and run
    (``describe(run)``: "seed s", in a sweep "point p seed s"), and the last good checkpoint
    (``last_good`` iteration under ``ckpt_dir``, or None)."""
    bad = find_nonfinite(met, guarded)
    if bad is None:
        return
    it, run, what = bad
    where = (f"the last good checkpoint {ckpt_dir / str(last_good)} (iteration {last_good}) is intact"
             if last_good else "no checkpoint was saved before it")
    raise NonFiniteError(f"non-finite {what} at iteration {it}, {describe(run)}: training stopped and "
                         f"nothing after iteration {last_good or 0} was saved; {where}; fix the config "
                         f"(e.g. lower actor_lr/critic_lr) and start a new run")
