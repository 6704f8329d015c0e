"""Optional dashboards for a training run, fed by the host loop after every chunk (the same
numbers as ``metrics.jsonl``): TensorBoard event files and Weights & Biases. Each goes into
``run_training(observers=[Dashboard(TensorBoardLogger)])`` as an observer.

- ``tensorboard`` (extra ``[tensorboard]``, written with tensorboardX): one TensorBoard run per
  training run under ``RUN_DIR/tensorboard/<seed_s | point_p_seed_s>/``, so the seeds overlay as
  separate runs; one scalar per metric, per-agent metrics as ``<name>/agent_<i>``, the x axis the
  run's environment steps. On resume, events after the checkpoint are purged (``purge_step``), so
  chunks that run again are not drawn twice.
- ``wandb`` (extra ``[wandb]``): one W&B run for the whole training, offline unless asked
  otherwise; every metric as its mean, min and max over the runs (``<name>/mean`` ...), per-agent
  metrics per agent (mean over runs), the step the environment steps per seed.
"""
from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np

from pemjax.config import Config, ConfigError
from pemjax.host.observers import Observer, RunInfo

LOGGERS = ("tensorboard", "wandb")
_MODULE = {"tensorboard": "tensorboardX", "wandb": "wandb"}


def check_available(name: str) -> None:
    """A one-line ``ConfigError`` when logger ``name`` is unknown or its extra is not installed."""
    if name not in LOGGERS:
        raise ConfigError(f"--log {name!r} is unknown; valid: {', '.join(LOGGERS)}")
    if importlib.util.find_spec(_MODULE[name]) is None:
        raise ConfigError(f"--log {name} needs the [{name}] extra, which is not installed: "
                          f"pip install -e '.[{name}]'")


class Dashboard(Observer):
    """A dashboard as an observer: ``make(run_dir, cfg, start_env_steps)`` (``TensorBoardLogger``,
    ``WandbLogger`` or any class with ``log_chunk(met, ev)`` and ``close()``) is built when the run
    starts, in process 0 of a run that has a run directory, and fed every chunk's metrics."""

    def __init__(self, make):
        self.make, self.board = make, None

    def start(self, run: RunInfo) -> None:
        if run.main and run.run_dir is not None:
            self.board = self.make(run.run_dir, run.cfg, run.start_env_steps)

    def chunk(self, c, met, ev) -> None:
        if self.board is not None:
            self.board.log_chunk(met, ev)

    def close(self) -> None:
        if self.board is not None:
            self.board.close()


def _rows(met: Dict[str, np.ndarray], ev: Dict[str, np.ndarray], run: int):
    """``(env_steps, {tag: value})`` per logged iteration of one run, evaluations merged in."""
    its, ev_its = np.asarray(met["iteration"])[run], np.asarray(ev["eval_iteration"])[run]
    for j, it in enumerate(its):
        values = {k: np.asarray(v)[run, j] for k, v in met.items() if k not in ("iteration", "env_steps")}
        hit = np.nonzero(ev_its == it)[0]
        if hit.size:
            values.update({k: np.asarray(v)[run, hit[0]] for k, v in ev.items()
                           if k not in ("eval_iteration", "env_steps")})
        yield int(np.asarray(met["env_steps"])[run, j]), values


def _scalars(values: Dict[str, np.ndarray]) -> Dict[str, float]:
    """Scalars as they are, vectors (per-agent metrics) as ``<name>/agent_<i>``."""
    out = {}
    for k, v in values.items():
        v = np.asarray(v, np.float64)
        if v.ndim == 0:
            out[k] = float(v)
        else:
            out.update({f"{k}/agent_{i}": float(x) for i, x in enumerate(v.ravel())})
    return out


class TensorBoardLogger:
    def __init__(self, run_dir: Path, cfg: Config, start_env_steps: int = 0):
        from tensorboardX import SummaryWriter

        points = len(cfg.sweep_points())
        self.writers = []
        for run in range(cfg.num_runs):
            p, s = divmod(run, cfg.seeds)
            name = f"point_{p}_seed_{s}" if points > 1 else f"seed_{s}"
            self.writers.append(SummaryWriter(logdir=str(Path(run_dir) / "tensorboard" / name),
                                              purge_step=start_env_steps or None))

    def log_chunk(self, met: Dict[str, np.ndarray], ev: Dict[str, np.ndarray]) -> None:
        for run, writer in enumerate(self.writers):
            for step, values in _rows(met, ev, run):
                for tag, value in _scalars(values).items():
                    writer.add_scalar(tag, value, global_step=step)
            writer.flush()

    def close(self) -> None:
        for w in self.writers:
            w.close()


class WandbLogger:
    def __init__(self, run_dir: Path, cfg: Config, project: str = "pemjax", entity: Optional[str] = None,
                 name: Optional[str] = None, mode: str = "offline"):
        import wandb

        self.run = wandb.init(project=project, entity=entity, name=name or Path(run_dir).name, mode=mode,
                              dir=str(run_dir), config=cfg.to_dict(), reinit="create_new")
        self.runs = cfg.num_runs

    def log_chunk(self, met: Dict[str, np.ndarray], ev: Dict[str, np.ndarray]) -> None:
        per_run = [list(_rows(met, ev, r)) for r in range(self.runs)]
        for j, (step, _) in enumerate(per_run[0]):
            scal = [_scalars(per_run[r][j][1]) for r in range(self.runs)]
            row: Dict[str, Any] = {}
            for tag in scal[0]:
                vals = np.array([s[tag] for s in scal])
                with warnings.catch_warnings():   # all-NaN (no episode ended yet): NaN, quietly
                    warnings.simplefilter("ignore", RuntimeWarning)
                    if "/agent_" in tag:
                        row[tag] = float(np.nanmean(vals))
                    else:
                        row.update({f"{tag}/mean": float(np.nanmean(vals)), f"{tag}/min": float(np.nanmin(vals)),
                                    f"{tag}/max": float(np.nanmax(vals))})
            self.run.log(row, step=step)

    def close(self) -> None:
        self.run.finish()
