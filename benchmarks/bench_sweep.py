"""What a vmapped sweep costs against separate runs: one hyperparameter's values x seeds.

Sweep: one ``jax.jit(jax.vmap(train))`` over every (value, seed) pair, the value traced (the
engine's ``hparams()``), compiled once. Separate: one run per value with the value baked into its
config, each compiled on its own, run one after another. Both start from the same seed keys, so
they train the same runs up to floating-point rounding: the batched and unbatched programs may sum
in another order, and over many iterations those last-bit differences grow as they do between any
two builds of a training run, so the largest difference of the final eval returns is printed
(tests/test_train.py checks the per-iteration agreement on a short run). Reported for each:
compile seconds (``lower().compile()``), run seconds (one call, after compile,
``block_until_ready``), their sum and the number of compiles.

    python benchmarks/bench_sweep.py [--env spread] [--algo pem_happo] [--key pem.beta]
        [--values 0,0.5,0.9,0.99] [--seeds 8] [--steps 1e5] [--out bench_results/bench_sweep.json]

The default is issue 13's case: a beta sweep of 4 points x 8 seeds of PEM+HAPPO on spread.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

ROOT = Path(__file__).resolve().parents[1]
EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"
if __name__ == "__main__" and "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    # the same guard as bench_train.py (see its note): single-threaded Eigen, set before jax starts
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + EIGEN_FLAG).strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from pemjax.host.atomic import write_json  # noqa: E402
from pemjax.cli.util import OneLineParser, failer  # noqa: E402
from pemjax.config import SWEEPABLE, ConfigError, load_config  # noqa: E402
from pemjax.train import make_train  # noqa: E402

_fail = failer("bench_sweep")


def _timed_run(train, args) -> Dict[str, Any]:
    t0 = time.perf_counter()
    compiled = jax.jit(jax.vmap(train)).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return {"compile_s": compile_s, "run_s": time.perf_counter() - t0,
            "final_eval": np.asarray(out["eval"]["eval_return"])[:, -1]}


def measure(env: str, algo: str, key: str, values: List[float], seeds: int, steps: int,
            overrides: Dict[str, Any] = None) -> Dict[str, Any]:
    base = {**(overrides or {}), "seeds": seeds, "total_steps": steps, "checkpoint_every": 0}
    cfg = load_config(env, algo, {**base, "sweep": {key: values}})
    seed_keys = jax.random.split(jax.random.PRNGKey(cfg.seed), seeds)
    points = cfg.sweep_points()
    train = make_train(cfg)
    runs = len(points) * seeds
    sweep = _timed_run(train, (jnp.tile(seed_keys, (len(points), 1)), jnp.arange(runs), train.engine.hparams()))
    separate = []
    for point in points:
        one = make_train(cfg.at_point(point))
        separate.append(_timed_run(one, (seed_keys, jnp.arange(seeds))))
    sep_final = np.concatenate([s["final_eval"] for s in separate])
    steps_total = cfg.num_iterations * cfg.iteration_steps * runs
    row = lambda compile_s, run_s, compiles: {"compile_s": compile_s, "run_s": run_s, "total_s": compile_s + run_s,
                                              "compiles": compiles, "env_steps_per_s": steps_total / run_s}
    return {"env": env, "algo": algo, "key": key, "values": values, "seeds": seeds,
            "steps_per_run": cfg.num_iterations * cfg.iteration_steps, "runs": runs,
            "sweep": row(sweep["compile_s"], sweep["run_s"], 1),
            "separate": row(sum(s["compile_s"] for s in separate), sum(s["run_s"] for s in separate), len(points)),
            "max_abs_final_diff": float(np.max(np.abs(sweep["final_eval"] - sep_final)))}


def table(r: Dict[str, Any]) -> str:
    lines = ["| how | compiles | compile s | run s | total s | env-steps/s |", "|---|---:|---:|---:|---:|---:|"]
    for how in ("sweep", "separate"):
        x = r[how]
        lines.append(f"| {how} | {x['compiles']} | {x['compile_s']:.1f} | {x['run_s']:.1f} | {x['total_s']:.1f} | "
                     f"{x['env_steps_per_s']:,.0f} |")
    return "\n".join(lines)


def parse_args(argv=None):
    p = OneLineParser(prog="bench_sweep", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="spread", help="environment (default spread)")
    p.add_argument("--algo", default="pem_happo", help="algorithm (default pem_happo)")
    p.add_argument("--key", default="pem.beta", help="the swept key, from: " + ", ".join(SWEEPABLE))
    p.add_argument("--values", default="0,0.5,0.9,0.99", help="comma-separated values (default 0,0.5,0.9,0.99)")
    p.add_argument("--seeds", type=int, default=8, help="seeds per value (default 8)")
    p.add_argument("--steps", type=float, default=1e5, help="env steps per run (default 1e5)")
    p.add_argument("--out", default=str(ROOT / "bench_results" / "bench_sweep.json"), help="JSON output path")
    a = p.parse_args(argv)
    try:
        a.values = [float(v) for v in a.values.split(",") if v.strip()]
    except ValueError:
        _fail(f"--values {a.values!r} must be comma-separated numbers, e.g. 0,0.5,0.9")
    if len(a.values) < 2:
        _fail("--values needs at least two values to sweep")
    if a.seeds < 1:
        _fail(f"--seeds {a.seeds} must be a positive integer")
    if not (a.steps >= 1 and float(a.steps).is_integer()):
        _fail(f"--steps {a.steps} must be a whole number of env steps >= 1 (e.g. 1e5)")
    a.steps = int(a.steps)
    try:
        load_config(a.env, a.algo, {"sweep": {a.key: a.values}})
    except (ConfigError, KeyError) as e:
        _fail(str(e).strip("'\""))
    return a


def main(argv=None, overrides: Dict[str, Any] = None) -> int:
    a = parse_args(argv)
    load = [round(v, 2) for v in os.getloadavg()]
    print(f"# bench_sweep — {a.env}/{a.algo}, {a.key} in {a.values} x {a.seeds} seeds, {a.steps:,} steps per run; "
          f"jax {jax.__version__} ({jax.default_backend()}), {os.cpu_count()} CPUs, load average at start {load}",
          flush=True)
    r = measure(a.env, a.algo, a.key, a.values, a.seeds, a.steps, overrides)
    r["load_average_start"], r["load_average_end"] = load, [round(v, 2) for v in os.getloadavg()]
    print(table(r))
    print(f"\nsweep / separate wall time (compile + run): {r['sweep']['total_s'] / r['separate']['total_s']:.2f}; "
          f"largest |final eval return difference| sweep vs separate: {r['max_abs_final_diff']:.2g}; "
          f"load average at end {r['load_average_end']}")
    write_json(Path(a.out), r)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
