"""Evaluate a policy trained by pemjax inside PettingZoo's own MPE (``mpe2``), beside our simulator.

    python -m pemjax train --env spread --steps 2e5            # any spread run on mpe2's v3 task
    python examples/evaluate_in_mpe2.py runs/<time>_spread_pem_happo [--seed 0] [--episodes 20]

``pemjax.load_policy`` gives the run's deterministic policy and environment. Each episode starts
from one ``mpe2`` reset, copied into our simulator (``envs.mpe.from_pettingzoo``); then each
simulator runs the same policy on its own observations for the whole episode. It prints the mean
team return (the sum over agents and steps) in both, and the largest per-episode difference:
the policy scores the same in PettingZoo as in pemjax.
"""
from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

import pemjax
from envs.mpe import from_pettingzoo
from pemjax.config import ConfigError


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="evaluate_in_mpe2", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", help="a finished `pemjax train` run directory on env spread (v3)")
    p.add_argument("--seed", type=int, default=0, help="which of the run's seeds (default 0)")
    p.add_argument("--episodes", type=int, default=20, help="episodes in each simulator (default 20)")
    a = p.parse_args(argv)
    try:
        act, env = pemjax.load_policy(a.run_dir, seed=a.seed, what="evaluate_in_mpe2")
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 2
    version = getattr(env, "version", "v3")
    if type(env).__name__ != "SimpleSpread" or version != "v3":
        print(f"evaluate_in_mpe2: the run trained on {type(env).__name__} {version}; mpe2 has simple_spread_v3 "
              f"only (train with --env spread and the default env_kwargs.version v3)", file=sys.stderr)
        return 2
    if a.episodes < 1:
        print(f"evaluate_in_mpe2: --episodes {a.episodes} must be >= 1", file=sys.stderr)
        return 2
    from mpe2 import simple_spread_v3

    pz = simple_spread_v3.parallel_env(N=env.num_agents, max_cycles=env.max_steps, local_ratio=env.local_ratio,
                                       continuous_actions=env.continuous)
    names = pz.possible_agents
    step = jax.jit(env.step)
    ours, theirs = [], []
    for ep in range(a.episodes):
        obs_pz, _ = pz.reset(seed=ep)
        state = from_pettingzoo(pz)
        obs = np.stack([obs_pz[n] for n in names])
        obs_ours = obs.astype(np.float32)          # the same observations (the copied state)
        r_ours = r_pz = 0.0
        for _ in range(env.max_steps):
            # mpe2 takes actions in its own space: Box(0, 1) / Discrete, as our env clips them
            a_pz = np.asarray(act(obs))
            a_pz = np.clip(a_pz, 0.0, 1.0).astype(np.float32) if env.continuous else a_pz.astype(np.int64)
            obs_pz, rew, term, trunc, _ = pz.step({n: a_pz[i] for i, n in enumerate(names)})
            r_pz += sum(rew.values())
            obs_ours, state, reward, *_ = step(jax.random.PRNGKey(0), state, act(obs_ours))
            r_ours += float(np.sum(reward))
            if not obs_pz:
                break
            obs = np.stack([obs_pz[n] for n in names])
        ours.append(r_ours)
        theirs.append(r_pz)
    ours, theirs = np.array(ours), np.array(theirs)
    print(f"team return over {a.episodes} episodes: pemjax {ours.mean():.2f}, PettingZoo mpe2 {theirs.mean():.2f} "
          f"(largest per-episode difference {np.abs(ours - theirs).max():.3g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
