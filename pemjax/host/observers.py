"""Observers: the one way host code looks at a training run (``pemjax.host.runner.run_training``):
the run's own (the NaN guard, ``metrics.jsonl``, the progress bar) and the caller's (dashboards,
``pemjax.host.loggers.Dashboard``; the reliability tests' faults)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from pemjax.config import Config
from pemjax.host import checkpoint as ckpt
from pemjax.host import guard
from pemjax.host.metrics_log import MetricsLog
from pemjax.host.progress import Progress


@dataclass(frozen=True)
class RunInfo:
    """What an observer is told before the first chunk."""
    #: the run directory (None for a run without one, ``out_root=None``)
    run_dir: Optional[Path]
    cfg: Config
    #: the iteration the run starts from (the checkpoint's on resume, else 0)
    start_iteration: int
    #: env steps per iteration and seed
    steps_per_iteration: int
    #: this is process 0 (the one that writes the run directory; always true in a single process)
    main: bool

    @property
    def start_env_steps(self) -> int:
        return self.start_iteration * self.steps_per_iteration


class Observer:
    """The one way to look at a run from the host: ``start(run)`` once the run directory exists
    (``RunInfo``), ``chunk(c, met, ev)`` after every chunk once its metrics are on the host
    (``[runs, ...]`` numpy; chunks count from 1 in each process), ``checkpoint(c)`` once that
    chunk's checkpoint is saved, ``close()`` at the end, whatever happened. The run's own observers
    come first, in this order: the NaN guard (a bad chunk stops the run before anything of it is
    written), ``metrics.jsonl``, then the caller's (``run_training(observers=...)``: dashboards,
    ``pemjax.host.loggers``; the reliability tests' SIGKILLs), then the progress bar. Every process
    of a distributed run calls its observers; ``run.main`` says which one writes files."""

    def start(self, run: RunInfo) -> None:
        pass

    def chunk(self, c: int, met: Dict[str, np.ndarray], ev: Dict[str, np.ndarray]) -> None:
        pass

    def checkpoint(self, c: int) -> None:
        pass

    def close(self) -> None:
        pass


class NanGuard(Observer):
    """Stops the run (``NonFiniteError``) at a chunk's first non-finite loss, gradient norm or
    parameter, before anything of that chunk is written; the message names the newest checkpoint."""

    def __init__(self, guarded, ckpt_dir, checkpointing, describe):
        self.guarded, self.ckpt_dir, self.checkpointing, self.describe = guarded, ckpt_dir, checkpointing, describe

    def chunk(self, c, met, ev):
        guard.check(met, self.guarded, ckpt.latest(self.ckpt_dir) if self.checkpointing else None, self.ckpt_dir,
                    self.describe)


class MetricsFile(Observer):
    """``metrics.jsonl`` (process 0 writes it) and every chunk's metrics kept for the result."""

    def __init__(self, log: MetricsLog):
        self.log, self.chunks = log, []

    def chunk(self, c, met, ev):
        self.log.append(met, ev)
        self.chunks.append(met)


class ProgressBar(Observer):
    """The progress bar: fed per iteration by the chunks' device callbacks, or per chunk from the
    gathered metrics in a distributed run (whose chunks carry no callback)."""

    def __init__(self, bar: Progress, log: MetricsLog, per_chunk: bool):
        self.bar, self.log, self.per_chunk = bar, log, per_chunk
        bar.last_eval = log.last_eval_return

    def chunk(self, c, met, ev):
        self.bar.last_eval = self.log.last_eval_return
        if self.per_chunk:
            self.bar.chunk(met)

    def close(self):
        self.bar.close()
