"""Compare brax backends for one MA-MuJoCo task: compile time and env steps/s on this machine.

    python -m envs.mamujoco.bench_backends [--task halfcheetah_6x1] [--backends generalized,positional,spring]
        [--sizes 1,64] [--steps 100] [--reps 3]

Measured like benchmarks/bench_env.py: ``jit`` of a ``lax.scan`` over ``--steps`` steps of the
vmapped, auto-resetting wrapper with random actions drawn inside the scan; steady state is the
median of ``--reps`` timed calls after a warm-up. Compile time is given as wall seconds and as
this process's CPU seconds (``time.process_time``), and throughput per wall second and per CPU
second of this process (all threads): on a shared machine the CPU figures are the ones that do not
depend on what else runs. Prints one line per (backend, size).
"""
from __future__ import annotations

import argparse
import statistics
import time
from typing import Dict, List, Optional

import jax
import jax.numpy as jnp


def measure(task: str, backend: str, num_envs: int, steps: int, reps: int) -> Dict[str, float]:
    import envs
    from envs.wrappers import AutoResetWrapper

    env = AutoResetWrapper(envs.make(task, backend=backend))

    def run(key, states):
        def body(carry, k):
            states, total = carry
            keys = jax.random.split(k, (num_envs, 2))
            actions = jax.vmap(env.sample_actions)(keys[:, 0])
            _, states, reward, *_ = jax.vmap(env.step)(keys[:, 1], states, actions)
            return (states, total + jnp.sum(reward)), None

        return jax.lax.scan(body, (states, jnp.zeros((), jnp.float32)), jax.random.split(key, steps))[0]

    key = jax.random.PRNGKey(0)
    states = jax.block_until_ready(jax.jit(jax.vmap(lambda k: env.reset(k)[1]))(jax.random.split(key, num_envs)))
    w0, c0 = time.perf_counter(), time.process_time()
    compiled = jax.jit(run).lower(key, states).compile()
    compile_wall, compile_cpu = time.perf_counter() - w0, time.process_time() - c0
    states, total = jax.block_until_ready(compiled(jax.random.fold_in(key, 0), states))
    times, cpu = [], []
    for r in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        states, total = jax.block_until_ready(compiled(jax.random.fold_in(key, r + 1), states))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    if not bool(jnp.isfinite(total)):
        raise RuntimeError(f"{task}/{backend}: non-finite rewards during the benchmark rollout")
    return {"compile_wall_s": compile_wall, "compile_cpu_s": compile_cpu,
            "steps_per_s": num_envs * steps / statistics.median(times),
            "steps_per_cpu_s": num_envs * steps / statistics.median(cpu)}


def main(argv: Optional[List[str]] = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="halfcheetah_6x1")
    p.add_argument("--backends", default="generalized,positional,spring")
    p.add_argument("--sizes", default="1,64")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--reps", type=int, default=3)
    args = p.parse_args(argv)
    for backend in args.backends.split(","):
        for n in (int(s) for s in args.sizes.split(",")):
            r = measure(args.task, backend, n, args.steps, args.reps)
            print(f"{args.task} backend={backend:11s} envs={n:4d} compile={r['compile_wall_s']:6.1f}s wall "
                  f"{r['compile_cpu_s']:6.1f}s cpu  steps/s={r['steps_per_s']:8.0f} wall "
                  f"{r['steps_per_cpu_s']:8.0f} per cpu-s", flush=True)


if __name__ == "__main__":
    main()
