"""Free rollouts of PettingZoo 1.22.3's ``simple_spread_v2`` / ``simple_reference_v2``, for the v2
parity test (tests/test_mpe_v2_parity.py).

Runs under the interpreter of ``.venv-pz122`` (PettingZoo 1.22.3, gymnasium 0.28, numpy < 2; no
jax, no pemjax): ``python pz122_rollouts.py IN.npz OUT.npz`` (or ``--random-return N``, below). ``IN`` holds, per configuration
``k``, ``k/task`` ("spread" or "reference"), ``k/continuous``, ``k/kwargs`` (JSON), ``k/seeds``
``[E]`` and ``k/actions`` ``[E, T, N, ...]``. For every episode it resets with the seed, records
the world state (positions and velocities of agents then landmarks, communication states, each
reference agent's goal landmark), plays the actions and records PettingZoo's float32
observations, its float64 observations (``scenario.observation`` before the cast), rewards and
flags. Writes them to ``OUT`` under the same prefix.
"""
import json
import sys

import numpy as np
from pettingzoo.mpe import simple_reference_v2, simple_spread_v2

MODULES = {"spread": simple_spread_v2, "reference": simple_reference_v2}


def episode(pz, seed, actions, continuous):
    raw = pz.unwrapped
    names = pz.possible_agents
    obs0 = pz.reset(seed=int(seed))
    world = raw.world
    entities = list(world.agents) + list(world.landmarks)
    start = {"p_pos": np.stack([e.state.p_pos for e in entities]),
             "p_vel": np.stack([e.state.p_vel for e in entities]),
             "c": np.stack([a.state.c for a in world.agents])}
    goals = getattr(world.agents[0], "goal_b", None)
    start["goal"] = (np.array([list(world.landmarks).index(a.goal_b) for a in world.agents])
                     if goals is not None else np.zeros(len(names), int))
    out = {"obs0": np.stack([obs0[n] for n in names]), "obs": [], "obs64": [], "rew": [], "term": [], "trunc": []}
    for t in range(actions.shape[0]):
        if pz.agents != list(names):
            raise RuntimeError(f"PettingZoo ended the episode early, at step {t}")
        act = {n: (actions[t, i] if continuous else int(actions[t, i])) for i, n in enumerate(names)}
        o, r, term, trunc, _ = pz.step(act)
        out["obs"].append(np.stack([o[n] for n in names]))
        out["obs64"].append(np.stack([raw.scenario.observation(a, world) for a in world.agents]))
        out["rew"].append([r[n] for n in names])
        out["term"].append([term[n] for n in names])
        out["trunc"].append([trunc[n] for n in names])
    if pz.agents:
        raise RuntimeError("PettingZoo did not end the episode after max_cycles steps")
    return start, {k: np.asarray(v) for k, v in out.items()}


def main(src, dst):
    data = np.load(src)
    keys = sorted({k.split("/")[0] for k in data.files})
    result = {}
    for k in keys:
        task, continuous = str(data[f"{k}/task"]), bool(data[f"{k}/continuous"])
        kwargs = json.loads(str(data[f"{k}/kwargs"]))
        actions = data[f"{k}/actions"]
        pz = MODULES[task].parallel_env(continuous_actions=continuous, **kwargs)
        rows = [episode(pz, s, a, continuous) for s, a in zip(data[f"{k}/seeds"], actions)]
        for part, name in ((0, "start"), (1, "ref")):
            for field in rows[0][part]:
                result[f"{k}/{name}/{field}"] = np.stack([r[part][field] for r in rows])
    np.savez(dst, **result)


def random_return(episodes, seed=0):
    """Mean team return (and its standard error) of uniformly random continuous actions on
    simple_spread_v2, in PettingZoo 1.22.3's own simulator: ``python pz122_rollouts.py --random-return N``."""
    pz = simple_spread_v2.parallel_env(continuous_actions=True, max_cycles=25)
    rng = np.random.default_rng(seed)
    totals = []
    for ep in range(episodes):
        pz.reset(seed=10_000 + ep)
        total = 0.0
        while pz.agents:
            _, r, _, _, _ = pz.step({n: rng.uniform(0, 1, 5).astype(np.float32) for n in pz.agents})
            total += sum(r.values())
        totals.append(total)
    totals = np.asarray(totals)
    print(f"simple_spread_v2 (PettingZoo 1.22.3), random continuous actions, {episodes} episodes: "
          f"team return {totals.mean():.2f} (standard error {totals.std(ddof=1) / np.sqrt(episodes):.2f})")


if __name__ == "__main__":
    if sys.argv[1] == "--random-return":
        random_return(int(sys.argv[2]))
    else:
        main(*sys.argv[1:3])
