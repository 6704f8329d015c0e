"""``version="v2"`` of spread and reference against PettingZoo 1.22.3's own simple_spread_v2 /
simple_reference_v2 (what HARL and the paper ran), the independent reference.

PettingZoo 1.22.3 needs gymnasium 0.28 and numpy < 2, so it lives in its own venv
(``.venv-pz122``, built by ``make test``); it plays the episodes in a subprocess
(tests/pz122_rollouts.py) from the seeds and actions drawn here, and hands back its start states,
observations, rewards and flags. Our environment starts from the same states, plays the same
actions freely for the whole 25-step episode, and every observation and reward is compared: to
1e-4 in float32 (what training uses) and to 1e-9 in float64 (the same function as PettingZoo's,
up to rounding). Both action types, two agent counts and a local_ratio other than 0.5.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.mpe import ReferenceState, SimpleReference, SimpleSpread, SpreadState

ROOT = Path(__file__).resolve().parents[1]
PZ122_PYTHON = Path(os.environ.get("PEMJAX_PZ122_PYTHON", ROOT / ".venv-pz122" / "bin" / "python"))
STEPS = 25
#: name -> (task, continuous, constructor keywords shared by PettingZoo's and ours)
CONFIGS = {
    "spread3-cont": ("spread", True, {"N": 3}),
    "spread3-disc": ("spread", False, {"N": 3}),
    "spread4-disc-lr0.25": ("spread", False, {"N": 4, "local_ratio": 0.25}),
    "reference-cont": ("reference", True, {}),
    "reference-disc-lr0.8": ("reference", False, {"local_ratio": 0.8}),
}
EPISODES = {False: 16, True: 6}   # float64 runs fewer episodes: the port is exact, not statistical


def _ours(task, continuous, kw):
    kw = dict(kw)
    n = kw.pop("N", None)
    common = dict(continuous=continuous, max_steps=STEPS, version="v2", **kw)
    return SimpleSpread(num_agents=n, **common) if task == "spread" else SimpleReference(**common)


@pytest.fixture(scope="module")
def pz122(tmp_path_factory):
    """PettingZoo 1.22.3's rollouts of every configuration, or a skip saying why there are none."""
    how = ("`make test` builds it (needs the package index once), or point PEMJAX_PZ122_PYTHON at an "
           "interpreter that has it")
    if not PZ122_PYTHON.exists():
        pytest.skip(f"PettingZoo 1.22.3 venv not found ({PZ122_PYTHON}); {how}")
    probe = subprocess.run([str(PZ122_PYTHON), "-c", "import pettingzoo; print(pettingzoo.__version__)"],
                           capture_output=True, text=True, timeout=120)
    if probe.returncode != 0 or probe.stdout.strip() != "1.22.3":
        pytest.skip(f"{PZ122_PYTHON} has no PettingZoo 1.22.3 ({(probe.stdout or probe.stderr).strip()[-200:]}); {how}")
    rng = np.random.default_rng(2026)
    inputs = {}
    for k, (task, continuous, kw) in CONFIGS.items():
        env = _ours(task, continuous, kw)
        for f64 in (False, True):
            e = EPISODES[f64]
            if continuous:
                a = rng.uniform(0.0, 1.0, (e, STEPS, env.num_agents, env.action_dim)).astype(np.float32)
            else:
                a = rng.integers(0, env.action_dim, (e, STEPS, env.num_agents)).astype(np.int64)
            key = f"{k}-{'f64' if f64 else 'f32'}"
            inputs.update({f"{key}/task": task, f"{key}/continuous": continuous,
                           f"{key}/kwargs": json.dumps({"max_cycles": STEPS, **kw}),
                           f"{key}/seeds": np.arange(e) + (1000 if f64 else 0), f"{key}/actions": a})
    tmp = tmp_path_factory.mktemp("pz122")
    np.savez(tmp / "in.npz", **inputs)
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "PYTHONWARNINGS": "ignore"}
    p = subprocess.run([str(PZ122_PYTHON), str(ROOT / "tests" / "pz122_rollouts.py"), str(tmp / "in.npz"),
                        str(tmp / "out.npz")], capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    out = np.load(tmp / "out.npz")
    return inputs, {k: out[k] for k in out.files}


def _state(task, start, dtype):
    f = lambda x: jnp.asarray(np.asarray(x, np.float64).astype(dtype))
    step = jnp.zeros((len(start["p_pos"]),), jnp.int32)
    if task == "spread":
        return SpreadState(p_pos=f(start["p_pos"]), p_vel=f(start["p_vel"]), c=f(start["c"]), step=step)
    return ReferenceState(p_pos=f(start["p_pos"]), p_vel=f(start["p_vel"]), c=f(start["c"]),
                          goal=jnp.asarray(start["goal"], jnp.int32), step=step)


def _errors(pz122, name, float64):
    inputs, out = pz122
    task, continuous, kw = CONFIGS[name]
    key = f"{name}-{'f64' if float64 else 'f32'}"
    env = _ours(task, continuous, kw)
    dtype = np.float64 if float64 else np.float32
    start = {f: out[f"{key}/start/{f}"] for f in ("p_pos", "p_vel", "c", "goal")}
    ref = {f: out[f"{key}/ref/{f}"] for f in ("obs0", "obs", "obs64", "rew", "term", "trunc")}

    def episode(state, actions):   # one episode, played freely from PettingZoo's start state
        def one(s, a):
            obs, s, _, term, trunc, _ = env.step(jax.random.PRNGKey(0), s, a)
            return s, (obs, env.reward(s), term, trunc)   # env.reward keeps the state's dtype
        return env.observe(state), *jax.lax.scan(one, state, actions)[1]

    with jax.enable_x64(float64):
        actions = inputs[f"{key}/actions"]
        actions = jnp.asarray(actions if continuous else actions.astype(np.int32))
        obs0, obs, rew, term, trunc = jax.jit(jax.vmap(episode))(_state(task, start, dtype), actions)
        obs0, obs, rew = (np.asarray(x) for x in (obs0, obs, rew))
    assert obs.dtype == dtype and rew.dtype == dtype
    np.testing.assert_array_equal(np.asarray(term), ref["term"])
    np.testing.assert_array_equal(np.asarray(trunc), ref["trunc"])
    np.testing.assert_array_equal(ref["trunc"][:, -1], True)   # 25-step episodes, ended by truncation
    # PettingZoo's reset observation is a float32 cast of its float64 world: 1e-6 bounds that rounding
    assert np.abs(obs0 - ref["obs0"]).max() <= 1e-6
    ref_obs = ref["obs64"] if float64 else ref["obs"]
    per_episode = lambda x, y: np.abs(x - y).reshape(len(x), -1).max(axis=1)
    return np.maximum(per_episode(obs, ref_obs), per_episode(rew, ref["rew"]))


@pytest.mark.parametrize("name", CONFIGS)
@pytest.mark.parametrize("float64,tol", [(False, 1e-4), (True, 1e-9)], ids=["float32", "float64"])
def test_v2_free_rollouts_match_pettingzoo_1_22(pz122, name, float64, tol):
    err = _errors(pz122, name, float64)
    worst = int(np.argmax(err))
    assert err[worst] <= tol, f"{name}: episode {worst} differs from PettingZoo 1.22.3 by {err[worst]:.3g}"


def test_v2_spread_charges_the_self_collision():
    """What tells v2 from v3 on spread, in closed form: agents far apart (no real collision) and
    at rest, no action: v2's reward is v3's minus local_ratio (each agent 'collides' with itself)."""
    p = jnp.array([[-0.9, -0.9], [0.9, -0.9], [0.0, 0.9], [0.1, 0.1], [0.2, 0.3], [-0.4, 0.5]])
    s = SpreadState(p_pos=p, p_vel=jnp.zeros_like(p), c=jnp.zeros((3, 2)), step=jnp.zeros((), jnp.int32))
    r = {v: np.asarray(SimpleSpread(version=v, local_ratio=0.3).reward(s)) for v in ("v2", "v3")}
    np.testing.assert_allclose(r["v2"], r["v3"] - 0.3, rtol=0, atol=1e-6)


def test_v2_moves_with_the_new_velocity_and_flips_continuous_signs():
    """One step from rest with "right" pushed (a[2] = 1): v3 does not move yet (old velocity 0)
    and accelerates to +x; v2 moves at once, by the new velocity times dt, and to -x."""
    p = jnp.array([[0.0, 0.0], [0.9, 0.9], [0.5, 0.5], [0.6, 0.6], [0.7, 0.7]])
    s = ReferenceState(p_pos=p, p_vel=jnp.zeros_like(p), c=jnp.zeros((2, 10)), goal=jnp.zeros((2,), jnp.int32),
                       step=jnp.zeros((), jnp.int32))
    a = jnp.zeros((2, 15)).at[0, 2].set(1.0)
    for version, dx in (("v3", 0.0), ("v2", -0.05)):   # |v| = 5 (sensitivity) * dt = 0.5; dx = v * dt
        _, s2, *_ = SimpleReference(version=version).step(jax.random.PRNGKey(0), s, a)
        np.testing.assert_allclose(np.asarray(s2.p_vel[0]), [0.5 if version == "v3" else -0.5, 0.0], atol=1e-6)
        np.testing.assert_allclose(np.asarray(s2.p_pos[0]), [dx, 0.0], atol=1e-6)
