"""The host loop of a training run: chunks of the engine, and after each one the observers that
look at its metrics (NaN guard, metrics log, dashboards, progress, the caller's events), then its
checkpoint; at the end the summary, parameters and curve. Every file is written atomically
(``pemjax.host.atomic``). The runs are the config's seeds, times its sweep points (``pemjax.host.devices``).
What differs in a distributed run (``pemjax.host.distributed``) sits behind its ``Host``: every process
runs this loop on its share of the runs, each chunk's metrics are gathered to all of them, and
process 0 alone writes the run directory (checkpoints: every process its shards). The run
directory's naming, resume checks and final files are ``pemjax.host.rundir``'s."""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Sequence

import jax
import numpy as np

from pemjax.host import checkpoint as ckpt
from pemjax.host import report, rundir
from pemjax.config import Config
from pemjax.host.devices import check_memory, run_ids, run_sharding, seed_keys
from pemjax.host.distributed import Host
from pemjax.host.guard import NonFiniteError
from pemjax.host.metrics_log import MetricsLog
from pemjax.host.observers import MetricsFile, NanGuard, Observer, ProgressBar, RunInfo
from pemjax.host.progress import Progress
from pemjax.host.rundir import new_run_dir
from pemjax.train import CompiledChunks, Engine, Step, chunk_plan

__all__ = ["NonFiniteError", "Observer", "RunInfo", "new_run_dir", "run_training"]


def run_training(cfg: Config, out_root: Optional[Path] = Path("runs"), progress: bool = True,
                 plot: bool = True, resume: Optional[Path] = None, observers: Sequence[Observer] = (),
                 wrap_step: Optional[Callable[[Step], Step]] = None,
                 family: Optional[Callable] = None) -> Dict[str, Any]:
    """Train all runs (``cfg.seeds`` seeds x the sweep points) at once, chunk by chunk
    (``cfg.chunk_iterations``), writing the run directory (under ``out_root``, or ``resume``) and a
    checkpoint after every chunk.

    ``resume``: an existing run directory to continue from its newest valid checkpoint (``cfg``
    must be that run's config; the CLI checks). ``observers``: ``Observer``s told of every chunk
    after the run's own (dashboards: ``pemjax.host.loggers.Dashboard``). ``wrap_step`` and
    ``family``: passed to ``Engine`` (``wrap_step`` changes the compiled step itself: the tests'
    NaN injection). Raises
    ``NonFiniteError`` when a loss, gradient or parameter stops being finite (nothing of that chunk
    is saved) and ``CheckpointError`` for a damaged run directory.

    Returns ``{"summary", "run_dir", "output": {"state", "metrics", "eval"}}``."""
    _cpu_callbacks_safe()
    t_start, host = time.perf_counter(), Host()
    run_dir = Path(resume) if resume is not None else None
    start = rundir.resume_point(run_dir, host)
    bar: Optional[Progress] = None   # opened once the run directory exists; the callback reads it then
    per_iteration = progress and not host.distributed   # a distributed chunk carries no host callback
    engine = Engine(cfg, callback=(lambda *a: bar(*a)) if per_iteration else None, wrap_step=wrap_step, family=family)
    chunks = CompiledChunks(engine, run_sharding(cfg))   # env, networks, validation: fails before any file
    check_memory(cfg, jax.eval_shape(chunks.init, seed_keys(cfg)), host.processes)
    if host.main:
        for line in getattr(engine.algo, "notes", ()):   # e.g. what entropy_measure does to the bonus
            print(line, file=sys.stderr)
    run_dir = run_dir or rundir.create(out_root, cfg, host)
    ckpt_dir = run_dir / "checkpoints" if run_dir else None
    checkpointing = run_dir is not None and cfg.chunk_iterations > 0
    keys, ids, steps = seed_keys(cfg), run_ids(cfg), engine.algo.steps_per_iteration
    state, meta = rundir.restore(chunks, ckpt_dir, start, keys, run_sharding(cfg)) if start else (chunks.init(keys), {})
    log = _metrics_log(run_dir, cfg, start, host)
    logged = MetricsFile(log)
    observers = [NanGuard(engine.algo.guarded, ckpt_dir, checkpointing, log.describe), logged, *observers]
    if progress and host.main:
        bar = Progress(cfg, steps, initial=start)
        observers.append(ProgressBar(bar, log, per_chunk=host.distributed))
    info = RunInfo(run_dir, cfg, start, steps, host.main)
    for o in observers:
        o.start(info)
    plan = chunk_plan(cfg, start)
    run_s, n_done = 0.0, 0
    try:
        for c, (n_blocks, rem) in enumerate(plan, 1):
            fn = chunks.compiled(state, ids, n_blocks, rem)   # compiles once per chunk shape
            t0 = time.perf_counter()
            state, met, ev = jax.block_until_ready(fn(state, ids))
            met, ev = host.fetch((met, ev), state.iteration, run_dir)   # every process's runs
            run_s += time.perf_counter() - t0
            n_done += int(np.asarray(met["iteration"]).shape[1])
            for o in observers:
                o.chunk(c, met, ev)
            if checkpointing:
                it = int(np.asarray(met["iteration"])[0, -1])
                with host.collective(f"checkpoint {it}", run_dir):
                    ckpt.save(ckpt_dir, it, state, {"run_time_s": meta.get("run_time_s", 0.0) + run_s,
                                                    "compile_time_s": meta.get("compile_time_s", 0.0)
                                                    + chunks.compile_time_s})
                for o in observers:
                    o.checkpoint(c)
    finally:
        for o in observers:
            o.close()
    ev = log.eval_arrays()
    summary = report.summary(
        cfg, ev, steps, wall_time_s=time.perf_counter() - t_start, compile_time_s=chunks.compile_time_s,
        run_time_s=run_s, steps_per_second=n_done * steps * cfg.num_runs / run_s if run_s > 0 else None,
        resumed_from_iteration=start, chunks=len(plan), devices=jax.device_count(), processes=host.processes,
        platform=jax.default_backend())   # steps_per_second None: a resumed run had nothing left to do
    if run_dir:
        rundir.write_final(run_dir, host, jax.vmap(engine.algo.export)(state), summary, ev, cfg, plot)
    metrics = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *logged.chunks) if logged.chunks else {}
    return {"summary": summary, "run_dir": run_dir, "output": {"state": state, "metrics": metrics, "eval": ev}}


def _cpu_callbacks_safe() -> None:
    """Host callbacks from inside a long CPU computation can hang with the CPU client's async
    dispatch (jax-ml/jax#25861); chunks are long compiled calls, so it is turned off."""
    jax.config.update("jax_cpu_enable_async_dispatch", False)


def _metrics_log(run_dir: Optional[Path], cfg: Config, start: int, host: Host) -> MetricsLog:
    """``metrics.jsonl``: process 0 cuts it back to the checkpoint on resume; the others read it
    afterwards."""
    path = run_dir / "metrics.jsonl" if run_dir else None
    points = len(cfg.sweep_points())
    log = MetricsLog(path, cfg.seeds, start, points) if host.main else None
    with host.collective("start-up", run_dir):
        host.barrier("metrics log")
    return log if log is not None else MetricsLog(path, cfg.seeds, start, points, write=False)
