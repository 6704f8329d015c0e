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
    """Progress of a run; an iteration counts once every run (seed x sweep point) has reported it
    through the per-iteration device callbacks (``__call__``), or, in a distributed run (whose
    chunks carry no callback, so that nothing crosses processes inside a chunk), once per chunk from
    the gathered metrics (``chunk``).
    Shows env steps/s (all runs), the mean training return of the iteration and the last evaluation.

    On a terminal (``stderr`` is a tty) a tqdm bar; otherwise (a log file, CI) one line at every
    tenth of the run, so that a log holds about ten lines instead of a redraw per iteration."""

    def __init__(self, cfg: Config, steps_per_iteration: int, initial: int = 0, interactive: Optional[bool] = None):
        self.cfg, self.steps_per_iteration = cfg, steps_per_iteration
        self.counts: Dict[int, int] = {}
        self.returns: Dict[int, list] = {}
        self.lock = threading.Lock()
        self.start = time.perf_counter()
        self.initial = initial
        self.last_eval: Optional[float] = None
        self.desc = f"{cfg.env}/{cfg.algo} x{cfg.num_runs}"
        self.interactive = sys.stderr.isatty() if interactive is None else interactive
        self.next_line = 1   # non-interactive: the next tenth of the run to report
        self.bar = None
        if self.interactive:
            from tqdm.auto import tqdm
            self.bar = tqdm(total=cfg.num_iterations, initial=initial, unit="it", dynamic_ncols=True,
                            file=sys.stderr, desc=self.desc)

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
            self._report(it, self.returns.pop(it, []))

    def chunk(self, metrics: Dict[str, Any]) -> None:
        """A chunk's metrics ``[runs, iterations]`` (gathered from every process): one report per
        iteration."""
        its = np.asarray(metrics["iteration"])
        rets = np.asarray(metrics["train_return"], float) if "train_return" in metrics else None
        with self.lock:
            for j in range(its.shape[1]):
                col = [] if rets is None else [float(r) for r in rets[:, j] if math.isfinite(r)]
                self._report(int(its[0, j]), col)

    def _report(self, it: int, rets: list) -> None:
        """Iteration ``it`` is done by every run (``rets``: their finite training returns)."""
        elapsed = max(time.perf_counter() - self.start, 1e-9)
        rate = (it - self.initial) * self.steps_per_iteration * self.cfg.num_runs / elapsed
        post = {"steps/s": f"{rate:,.0f}"}
        if rets:
            post["return"] = f"{np.mean(rets):.2f}"
        if self.last_eval is not None:
            post["eval"] = f"{self.last_eval:.2f}"
        if self.bar is not None:
            self.bar.set_postfix(post, refresh=False)
            self.bar.update(1)
            return
        total = self.cfg.num_iterations
        if it * 10 >= self.next_line * total:
            self.next_line = it * 10 // total + 1
            fields = " | ".join(f"{k} {v}" for k, v in post.items())
            print(f"{self.desc}: iteration {it}/{total} ({100 * it // total}%) | {fields}", file=sys.stderr,
                  flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
