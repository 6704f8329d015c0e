"""The progress bar of a training run, fed by the per-iteration device callbacks.

Only display: results never depend on it (the callbacks go through ``jax.debug.callback``).
"""
from __future__ import annotations

import math
import sys
import threading
import time
from typing import Any, Dict, Optional

import numpy as np

from pemjax.config import Config


class Progress:
    """tqdm bar over iterations; an iteration counts once every run (seed x sweep point) has
    reported it. Shows env steps/s (all runs), the mean training return of the iteration and the
    last evaluation."""

    def __init__(self, cfg: Config, steps_per_iteration: int, initial: int = 0):
        from tqdm.auto import tqdm
        self.cfg, self.steps_per_iteration = cfg, steps_per_iteration
        self.counts: Dict[int, int] = {}
        self.returns: Dict[int, list] = {}
        self.lock = threading.Lock()
        self.start = time.perf_counter()
        self.initial = initial
        self.last_eval: Optional[float] = None
        self.bar = tqdm(total=cfg.num_iterations, initial=initial, unit="it", dynamic_ncols=True, file=sys.stderr,
                        desc=f"{cfg.env}/{cfg.algo} x{cfg.num_runs}")

    def __call__(self, kind: str, seed, metrics: Dict[str, Any]) -> None:
        if kind != "iter":
            return
        it = int(np.asarray(metrics["iteration"]))
        ret = float(np.asarray(metrics["train_return"])) if "train_return" in metrics else math.nan
        with self.lock:
            self.counts[it] = self.counts.get(it, 0) + 1
            if math.isfinite(ret):
                self.returns.setdefault(it, []).append(ret)
            if self.counts[it] < self.cfg.num_runs:
                return
            del self.counts[it]
            rets = self.returns.pop(it, [])
            elapsed = max(time.perf_counter() - self.start, 1e-9)
            rate = (it - self.initial) * self.steps_per_iteration * self.cfg.num_runs / elapsed
            post = {"steps/s": f"{rate:,.0f}"}
            if rets:
                post["return"] = f"{np.mean(rets):.2f}"
            if self.last_eval is not None:
                post["eval"] = f"{self.last_eval:.2f}"
            self.bar.set_postfix(post, refresh=False)
            self.bar.update(1)

    def close(self) -> None:
        self.bar.close()
