"""Compare brax backends for one MA-MuJoCo task: compile time and env steps/s on this machine.

    python benchmarks/bench_brax_backends.py [--task halfcheetah_6x1] [--backends generalized,positional,spring]
        [--sizes 1,64] [--steps 100] [--reps 3]

The measurement is ``bench_env.py``'s (``measure_scan``): ``jit`` of a ``lax.scan`` over
``--steps`` steps of the vmapped, auto-resetting wrapper with random actions drawn inside the scan;
steady state is the median of ``--reps`` timed calls after a warm-up. Compile time is given as wall
seconds and as this process's CPU seconds (``time.process_time``), throughput per wall second and
per CPU second of this process (all threads): on a shared machine the CPU figures are the ones
that do not depend on what else runs. Prints one line per (backend, size); needs the ``[brax]``
extra. This is how docs/MAMUJOCO.md chose the default backend.
"""
from __future__ import annotations

from typing import List, Optional

from bench_env import ours  # the sibling script (this script's directory is first on sys.path)

from pemjax.cli.util import OneLineParser


def main(argv: Optional[List[str]] = None) -> List[dict]:
    p = OneLineParser(prog="bench_brax_backends", description=__doc__.split("\n")[0])
    p.add_argument("--task", default="halfcheetah_6x1", help="an MA-MuJoCo task (default halfcheetah_6x1)")
    p.add_argument("--backends", default="generalized,positional,spring",
                   help="comma-separated brax backends (generalized, positional, spring, mjx)")
    p.add_argument("--sizes", default="1,64", help="comma-separated numbers of vmapped envs (default 1,64)")
    p.add_argument("--steps", type=int, default=100, help="scan length per call (default 100)")
    p.add_argument("--reps", type=int, default=3, help="timed calls per size (default 3)")
    args = p.parse_args(argv)
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
    except ValueError:
        p.error(f"--sizes must be comma-separated integers; got {args.sizes!r}")
    if any(n < 1 for n in sizes) or args.steps < 1 or args.reps < 1:
        p.error("--sizes, --steps and --reps must be positive")
    import importlib.util

    from envs.mamujoco.env import BACKENDS
    from envs.mamujoco.partitions import TASKS

    if args.task not in TASKS:
        p.error(f"unknown task {args.task!r}; valid: {', '.join(TASKS)}")
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    bad = [b for b in backends if b not in BACKENDS]
    if bad or not backends:
        p.error(f"unknown backend {(bad[0] if bad else args.backends)!r}; valid: {', '.join(BACKENDS)}")
    if importlib.util.find_spec("brax") is None:
        p.error("the MA-MuJoCo tasks need brax, which is not installed: pip install -e '.[brax]' (or make setup-brax)")
    rows = []
    for backend in backends:
        for n in sizes:
            r = ours(args.task, False, n, args.steps, args.reps, backend=backend)
            rows.append({"backend": backend, "num_envs": n, **r})
            print(f"{args.task} backend={backend:11s} envs={n:4d} compile={r['compile_s']:6.1f}s wall "
                  f"{r['compile_cpu_s']:6.1f}s cpu  steps/s={r['steps_per_s']:8.0f} wall "
                  f"{r['steps_per_cpu_s']:8.0f} per cpu-s", flush=True)
    return rows


if __name__ == "__main__":
    main()
