"""Random and scripted MPE baselines on both versions, the scale trained returns are read on:

    python -m envs.mpe.baselines [--envs spread,reference] [--versions v2,v3]
        [--actions continuous,discrete] [--episodes 500] [--seed 0] [--out results.json]

For every (env, version, action space) it plays ``--episodes`` fresh episodes of uniformly random
actions and of the scripted policy (``envs.mpe.scripted``: spread's greedy landmark assignment,
reference's talking policy) and prints the mean team return (sum over agents and the 25 steps,
the scale of the paper's Table 1) with its 95% CI. v2 = PettingZoo 1.22's simple_*_v2 (what the
paper ran), v3 = mpe2's simple_*_v3 (this project's default).
"""
from __future__ import annotations

import sys
from typing import Dict, List, Optional

import jax
import numpy as np

import envs
from envs.mpe.scripted import reference_talking_policy, spread_greedy_policy
from envs.wrappers import first_episodes

SCRIPTED = {"spread": spread_greedy_policy, "reference": reference_talking_policy}
VERSIONS = ("v2", "v3")
ACTIONS = ("continuous", "discrete")


def team_returns(env, policy, key: jax.Array, episodes: int) -> np.ndarray:
    """Per-episode team return of ``policy(key, obs)`` over ``episodes`` fresh episodes."""
    r = jax.device_get(jax.jit(lambda ks: first_episodes(env, policy, ks))(jax.random.split(key, episodes)))
    if not r["done"].all():  # cannot happen: MPE episodes are truncated at max_steps
        raise RuntimeError(f"{int((~r['done']).sum())} episodes did not end within max_steps={env.max_steps}")
    return np.asarray(r["team_return"], np.float64)


def measure(names: List[str], versions: List[str], actions: List[str], episodes: int, seed: int) -> List[Dict]:
    from pemjax.stats import mean_ci95

    rows = []
    for name in names:
        for version in versions:
            for act in actions:
                env = envs.make(name, version=version, continuous=act == "continuous")
                for policy, fn in (("random", lambda k, obs, env=env: env.sample_actions(k)),
                                   ("scripted", SCRIPTED[name](env))):
                    x = team_returns(env, fn, jax.random.PRNGKey(seed), episodes)
                    mean, ci = mean_ci95(x)
                    rows.append({"env": name, "version": version, "actions": act, "policy": policy,
                                 "episodes": episodes, "team_return_mean": float(mean),
                                 "team_return_ci95": float(ci), "team_return_std": float(np.std(x, ddof=1))})
    return rows


def table(rows: List[Dict]) -> str:
    lines = ["| env | version | actions | policy | team return (mean ± 95% CI) | episodes |", "|---|---|---|---|---|---:|"]
    for r in rows:
        lines.append(f"| {r['env']} | {r['version']} | {r['actions']} | {r['policy']} | "
                     f"{r['team_return_mean']:.2f} ± {r['team_return_ci95']:.2f} | {r['episodes']} |")
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    from pemjax.atomic import write_json
    from pemjax.cliutil import OneLineParser, comma_list, failer

    fail = failer("mpe baselines")
    p = OneLineParser(prog="mpe baselines", description=__doc__.splitlines()[0])
    p.add_argument("--envs", default="spread,reference", help="comma-separated: spread, reference")
    p.add_argument("--versions", default="v2,v3", help="comma-separated: v2 (PettingZoo 1.22), v3 (mpe2)")
    p.add_argument("--actions", default="continuous", help="comma-separated: continuous, discrete")
    p.add_argument("--episodes", type=int, default=500, help="episodes per policy (default 500)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="also write the rows as JSON here")
    a = p.parse_args(argv)
    names = comma_list(a.envs, "--envs", tuple(SCRIPTED), fail)
    versions = comma_list(a.versions, "--versions", VERSIONS, fail)
    actions = comma_list(a.actions, "--actions", ACTIONS, fail)
    if a.episodes < 2:
        fail(f"--episodes {a.episodes} must be >= 2 (for a CI)")
    rows = measure(names, versions, actions, a.episodes, a.seed)
    print(table(rows))
    if a.out:
        write_json(a.out, {"args": {"envs": names, "versions": versions, "actions": actions,
                                    "episodes": a.episodes, "seed": a.seed}, "rows": rows})
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
