"""Reference returns of two policies that learn nothing, for reading the MA-MuJoCo study:

    .venv/bin/python experiments/mamujoco_baselines.py [--envs halfcheetah_6x1,ant_4x2] [--episodes 16]

``zero``: every agent sends action 0 (the robot goes limp; on ant it stands and collects brax's
healthy reward of 1 per step). ``random``: uniform actions in [-1, 1]. Each runs ``--episodes``
fresh episodes of the task (up to its ``max_steps``, 1000), all (policy, episode) pairs vmapped in
one compiled call per task. Printed per task and policy: the team return (the sum over agents of
their rewards: what the trainer's ``eval_return`` reports) and the episode return (team return /
number of agents = brax's own reward summed over the episode, since every agent gets brax's
reward: the quantity HARL and MaMuJoCo papers report), each mean ± 95% CI over episodes, and
the mean episode length. Writes ``experiments/results/mamujoco_baselines/mamujoco_baselines.json``. Needs the
``[brax]`` extra (``make setup-brax``).
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

from pemjax.host.atomic import write_json
from pemjax.cli.util import OneLineParser

POLICIES = ("zero", "random")
DEFAULT_ENVS = ("halfcheetah_6x1", "ant_4x2")


def evaluate(task: str, episodes: int, seed: int = 0) -> Dict[str, Dict[str, np.ndarray]]:
    """Per-episode team return and length of each policy on ``task`` (first episode per env)."""
    import envs
    from envs.wrappers import first_episodes

    env = envs.make(task)

    def policy(key, obs, random_policy):
        return jnp.where(random_policy, env.sample_actions(key), 0.0)

    keys = jax.random.split(jax.random.PRNGKey(seed), len(POLICIES) * episodes)
    flags = jnp.repeat(jnp.array([p == "random" for p in POLICIES]), episodes)
    r = jax.device_get(jax.jit(lambda ks, fs: first_episodes(env, policy, ks, fs))(keys, flags))
    if not r["done"].all():   # every episode ends by truncation at max_steps at the latest
        raise RuntimeError(f"{task}: {int((~r['done']).sum())} episodes did not end within {env.max_steps} steps")
    return {p: {"team_return": r["team_return"][i * episodes:(i + 1) * episodes],
                "length": r["length"][i * episodes:(i + 1) * episodes]} for i, p in enumerate(POLICIES)}


def parse_args(argv: Optional[List[str]] = None):
    """The arguments, checked (one-line errors, exit 2) before anything compiles; ``.envs`` a list."""
    from envs.mamujoco.partitions import TASKS

    p = OneLineParser(prog="mamujoco_baselines", description=__doc__.splitlines()[0])
    p.add_argument("--envs", default=",".join(DEFAULT_ENVS),
                   help=f"comma-separated, from: {', '.join(TASKS)} (default {','.join(DEFAULT_ENVS)})")
    p.add_argument("--episodes", type=int, default=16, help="episodes per policy (default 16)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "mamujoco_baselines"),
                   help="directory for mamujoco_baselines.json (default experiments/results/mamujoco_baselines)")
    a = p.parse_args(argv)
    tasks = [t.strip() for t in a.envs.split(",") if t.strip()]
    bad = [t for t in tasks if t not in TASKS]
    if bad or not tasks:
        p.error(f"unknown {(bad[0] if bad else a.envs)!r} in --envs; valid: {', '.join(TASKS)}")
    if a.episodes < 2:
        p.error(f"--episodes must be >= 2 (a CI needs two); got {a.episodes}")
    if importlib.util.find_spec("brax") is None:
        p.error("the MA-MuJoCo tasks need brax, which is not installed: make setup-brax "
                "(or pip install -e '.[brax]')")
    a.envs = tasks
    return a


def main(argv: Optional[List[str]] = None) -> int:
    from pemjax.analysis.stats import mean_ci95

    a = parse_args(argv)
    tasks = a.envs
    import envs

    rows = []
    print(f"{'task':16s} {'policy':7s} {'team return':>20s} {'episode return':>20s} {'length':>7s}")
    for task in tasks:
        n = envs.make(task).num_agents
        for policy, r in evaluate(task, a.episodes, a.seed).items():
            team = r["team_return"].astype(np.float64)
            tm, tc = map(float, mean_ci95(team))
            em, ec = map(float, mean_ci95(team / n))
            row = {"env": task, "policy": policy, "agents": n, "episodes": a.episodes,
                   "team_return_mean": tm, "team_return_ci95": tc,
                   "episode_return_mean": em, "episode_return_ci95": ec,
                   "length_mean": float(np.mean(r["length"])), "team_return_per_episode": team.tolist()}
            rows.append(row)
            print(f"{task:16s} {policy:7s} {tm:10.1f} ± {tc:7.1f} {em:10.1f} ± {ec:7.1f} {row['length_mean']:7.0f}",
                  flush=True)
    out = Path(a.out) / "mamujoco_baselines.json"
    write_json(out, {"args": {"envs": tasks, "episodes": a.episodes, "seed": a.seed}, "rows": rows})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
