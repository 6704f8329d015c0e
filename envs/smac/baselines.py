"""Baselines of the StarCraft-like battles: return and win rate of scripted policies.

    python -m envs.smac.baselines --env terran_5v5 [--episodes 256] [--seed 0]

prints, per policy, the mean team return with a 95% CI, the win rate (with its Wilson 95%
interval) and the loss rate (every ally dead while an enemy lives; the rest are draws — both teams dead in
the same step — or ran out of time) over fresh episodes: ``random`` (uniform legal actions), ``focus_fire`` (scripted, see
envs.smac.scripted) and ``mirror`` (the built-in opponent's script playing the allies too).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Callable, Dict

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.smac.env import StarCraftLike
from envs.smac.scripted import focus_fire_policy, random_legal_policy

POLICIES = ("random", "focus_fire", "mirror")


def run_episodes(env: StarCraftLike, policy: str, keys: jax.Array) -> Dict[str, jax.Array]:
    """One episode per key; returns ``return``, ``won``, ``lost`` (every ally dead, an enemy
    alive; the rest are draws and timeouts), ``length`` and ``done`` per episode.
    Pure (jit it)."""
    fn: Callable = {"random": random_legal_policy, "focus_fire": focus_fire_policy}.get(policy)
    if fn is None and policy != "mirror":
        raise ValueError(f"unknown baseline policy {policy!r}; valid: {', '.join(POLICIES)}")

    def episode(key):
        k_reset, k_run = jax.random.split(key)
        _, state = env.reset(k_reset)

        def body(carry, k):
            state, done, ret, won, lost, length = carry
            k_act, k_env = jax.random.split(k)
            if policy == "mirror":
                _, nxt, r, term, trunc, info = env.mirror_step(k_env, state)
            else:
                _, nxt, r, term, trunc, info = env.step(k_env, state, fn(k_act, env, state))
            live = ~done
            ret = ret + jnp.where(live, r[0], 0.0)
            won = won | (live & info["won"])
            lost = lost | (live & ~jnp.any(nxt.hp[:env.n_units] > 0) & jnp.any(nxt.hp[env.n_units:] > 0))
            length = length + live.astype(jnp.int32)
            done = done | term[0] | trunc[0]
            return (jax.tree.map(lambda a, b: jnp.where(live, a, b), nxt, state), done, ret, won, lost, length), None

        init = (state, jnp.array(False), jnp.zeros(()), jnp.array(False), jnp.array(False), jnp.zeros((), jnp.int32))
        (_, done, ret, won, lost, length), _ = jax.lax.scan(body, init, jax.random.split(k_run, env.max_steps))
        return {"return": ret, "won": won, "lost": lost, "length": length, "done": done}

    return jax.vmap(episode)(keys)


def wilson(k: int, n: int, z: float = 1.96):
    """Wilson score interval of a binomial proportion k / n."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (centre - half, centre + half)


def main(argv=None) -> int:
    names = [n for n in envs.registered() if n.endswith("_5v5")]
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="terran_5v5", choices=names)
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policies", default=",".join(POLICIES), help=f"comma-separated subset of {', '.join(POLICIES)}")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1; got {args.episodes}")
    chosen = [s.strip() for s in args.policies.split(",") if s.strip()]
    bad = [s for s in chosen if s not in POLICIES]
    if bad or not chosen:
        p.error(f"--policies: unknown {', '.join(bad) or '(empty)'}; valid: {', '.join(POLICIES)}")
    env = envs.make(args.env)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
    print(f"{args.env}: {args.episodes} episodes per policy, seed {args.seed}")
    for name in chosen:
        t0 = time.time()
        out = jax.device_get(jax.jit(lambda k: run_episodes(env, name, k))(keys))
        ret, won = np.asarray(out["return"]), np.asarray(out["won"])
        half = 1.96 * ret.std(ddof=1) / math.sqrt(len(ret)) if len(ret) > 1 else float("nan")
        lo, hi = wilson(int(won.sum()), len(won))
        print(f"  {name:10s} return {ret.mean():6.2f} ± {half:.2f}   win rate {won.mean():.3f} "
              f"[{lo:.3f}, {hi:.3f}]   lost {np.mean(out['lost']):.3f}   mean length {np.mean(out['length']):.1f}   ({time.time() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
