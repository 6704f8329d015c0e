"""Our JAX MPE tasks against PettingZoo's mpe2, the independent reference.

Each episode: reset mpe2, copy its state once with ``from_pettingzoo``, then both simulators run
freely on the same random actions for a whole episode; observations, rewards and flags are
compared at every step. Two precisions:

* float64 (``jax.enable_x64``): our step must be the very same function as mpe2's, so the
  trajectories agree to 1e-9 (observed ~1e-13).
* float32 (what training uses): 1e-4. Float32 cannot be held to float64's 1e-13: while two spread
  agents overlap, the explicit contact integration amplifies any perturbation by about
  sqrt(1 + 200 dt^2 + ...) ~ 1.66 per step (mpe2 behaves the same in float64, from 1e-16), so
  float32 rounding (~3e-8) can grow by 10^2..10^3 in episodes with long contacts.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mpe2 = pytest.importorskip("mpe2")
from mpe2 import simple_reference_v3, simple_spread_v3, simple_v3  # noqa: E402

from envs.mpe import env_like, from_pettingzoo  # noqa: E402

# (task module, continuous, mpe2 kwargs); two use a local_ratio other than 0.5, where swapping the
# global/local weights would go unnoticed
CONFIGS = [
    pytest.param(simple_spread_v3, True, {"N": 3}, id="spread3-cont"),
    pytest.param(simple_spread_v3, False, {"N": 3}, id="spread3-disc"),
    pytest.param(simple_spread_v3, True, {"N": 4}, id="spread4-cont"),
    pytest.param(simple_spread_v3, False, {"N": 4, "local_ratio": 0.25}, id="spread4-disc-lr0.25"),
    pytest.param(simple_reference_v3, True, {}, id="reference-cont"),
    pytest.param(simple_reference_v3, False, {"local_ratio": 0.8}, id="reference-disc-lr0.8"),
]
STEPS = 25
KEY0 = jax.random.PRNGKey(0)  # the dynamics are deterministic; step ignores its key


@functools.lru_cache(maxsize=None)
def _setup(module, continuous: bool, kw: tuple):
    """(mpe2 parallel env, our matching env, jitted batched episode) for one configuration.

    Cached so each configuration is compiled once per precision (jit retraces under x64)."""
    pz = module.parallel_env(max_cycles=STEPS, continuous_actions=continuous, **dict(kw))
    pz.reset(seed=0)
    env = env_like(pz)

    def episode(state, actions):
        def one(s, a):
            obs, s, _, term, trunc, _ = env.step(jax.random.PRNGKey(0), s, a)
            # env.reward keeps the state's dtype (step's output is float32 by API)
            return s, (obs, env.reward(s), term, trunc)

        return jax.lax.scan(one, state, actions)[1]

    return pz, env, jax.jit(jax.vmap(episode))


def _run(module, continuous: bool, kw: dict, episodes: int, seed0: int, float64: bool):
    """Play ``episodes`` mpe2 episodes and ours from the same start/actions; return max errors."""
    pz, env, rollout = _setup(module, continuous, tuple(sorted(kw.items())))
    names = pz.possible_agents
    raw = pz.unwrapped
    rng = np.random.default_rng(seed0)
    dtype = np.float64 if float64 else np.float32
    starts, acts, ref_obs0, ref_obs, ref_rew, ref_term, ref_trunc = [], [], [], [], [], [], []
    for ep in range(episodes):
        obs0, _ = pz.reset(seed=seed0 + ep)
        starts.append(from_pettingzoo(pz, dtype))
        ref_obs0.append(np.stack([obs0[n] for n in names]))
        if continuous:
            a = rng.uniform(0.0, 1.0, (STEPS, env.num_agents, env.action_dim)).astype(np.float32)
        else:
            a = rng.integers(0, env.action_dim, (STEPS, env.num_agents)).astype(np.int32)
        acts.append(a)
        eo, er, et, eu = [], [], [], []
        for t in range(STEPS):
            assert pz.agents == list(names), "mpe2 ended the episode early"
            o, r, term, trunc, _ = pz.step({n: (a[t, i] if continuous else int(a[t, i]))
                                            for i, n in enumerate(names)})
            if float64:  # mpe2's own float64 observation, before its float32 cast
                o = {ag.name: raw.scenario.observation(ag, raw.world) for ag in raw.world.agents}
            eo.append(np.stack([o[n] for n in names]))
            er.append([r[n] for n in names])
            et.append([term[n] for n in names])
            eu.append([trunc[n] for n in names])
        assert pz.agents == [], "mpe2 did not end the episode after max_cycles steps"
        ref_obs.append(eo), ref_rew.append(er), ref_term.append(et), ref_trunc.append(eu)

    batch = jax.tree.map(lambda *x: jnp.stack(x), *starts)
    obs0 = jax.vmap(env.observe)(batch)
    obs, rew, term, trunc = rollout(batch, jnp.asarray(np.stack(acts)))
    assert obs.dtype == dtype and rew.dtype == dtype
    np.testing.assert_array_equal(np.asarray(term), np.array(ref_term))
    np.testing.assert_array_equal(np.asarray(trunc), np.array(ref_trunc))
    per_episode = lambda x, y: np.abs(np.asarray(x) - np.array(y)).reshape(episodes, -1).max(axis=1)
    return per_episode(obs0, ref_obs0), per_episode(obs, ref_obs), per_episode(rew, ref_rew)


def _errors(module, continuous, kw, episodes, seed0, float64):
    """Per-episode max |ours - mpe2| of (reset observation, step observations, rewards)."""
    with jax.enable_x64(float64):
        err0, err_obs, err_rew = _run(module, continuous, kw, episodes, seed0, float64)
    # mpe2's reset observation is a float32 cast of float64 positions: 1e-6 bounds that rounding
    assert err0.max() <= 1e-6, f"reset observation differs by {err0.max():.3g}"
    return np.maximum(err_obs, err_rew)


def _assert_all_within(err: np.ndarray, tol: float) -> None:
    worst = int(np.argmax(err))
    assert err[worst] <= tol, f"episode {worst} differs from mpe2 by {err[worst]:.3g} (tolerance {tol})"


@pytest.mark.parametrize("module,continuous,kw", CONFIGS)
def test_float32_free_rollouts_match_mpe2(module, continuous, kw):
    _assert_all_within(_errors(module, continuous, kw, episodes=24, seed0=0, float64=False), 1e-4)


@pytest.mark.parametrize("module,continuous,kw", CONFIGS)
def test_float64_port_is_mpe2(module, continuous, kw):
    _assert_all_within(_errors(module, continuous, kw, episodes=8, seed0=1000, float64=True), 1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("module,continuous,kw", CONFIGS)
def test_float64_port_is_mpe2_many_episodes(module, continuous, kw):
    _assert_all_within(_errors(module, continuous, kw, episodes=500, seed0=10_000, float64=True), 1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("module,continuous,kw", [c for c in CONFIGS if c.values[0] is simple_reference_v3])
def test_float32_free_rollouts_match_mpe2_many_episodes(module, continuous, kw):
    """Strict 1e-4 on every one of 500 float32 episodes. Only for reference: in spread, long
    agent-agent contacts amplify rounding ~1.66x per step in mpe2's own dynamics, so over 500
    episodes float32 (not the port: float64 agrees to 1e-9 above) drifts past 1e-4 in 0-2 episodes.
    Spread's 500-episode parity claim is therefore carried by the float64 test, at 1e-9."""
    _assert_all_within(_errors(module, continuous, kw, episodes=500, seed0=20_000, float64=False), 1e-4)


@pytest.mark.parametrize("module,continuous,kw", CONFIGS)
def test_spaces_match_mpe2(module, continuous, kw):
    pz, env, _ = _setup(module, continuous, tuple(sorted(kw.items())))
    assert env.agent_names == tuple(pz.possible_agents)
    for i, name in enumerate(pz.possible_agents):
        assert env.obs_dims[i] == pz.observation_space(name).shape[0]
        space = pz.action_space(name)
        if continuous:
            assert env.action_dims[i] == space.shape[0]
            assert (env.action_low, env.action_high) == (float(space.low.min()), float(space.high.max()))
        else:
            assert env.action_dims[i] == space.n
    assert env.global_state_dim == pz.state_space.shape[0]


def test_from_pettingzoo_rejects_unsupported():
    with pytest.raises(ValueError, match="expected an mpe2"):
        from_pettingzoo(simple_v3.parallel_env())
    pz = simple_spread_v3.parallel_env(num_agent_neighbors=1)
    pz.reset(seed=0)
    with pytest.raises(ValueError, match="standard simple_spread_v3"):
        from_pettingzoo(pz)


@pytest.mark.parametrize("module,continuous,kw", [CONFIGS[0], CONFIGS[5]])
def test_conversion_mid_episode_keeps_the_step_count(module, continuous, kw):
    """Copy mpe2 after 10 steps: our copy must truncate exactly when mpe2 does (its step 25)."""
    pz, env, _ = _setup(module, continuous, tuple(sorted(kw.items())))
    names = pz.possible_agents
    rng = np.random.default_rng(7)
    pz.reset(seed=7)
    act = lambda: (rng.uniform(0, 1, (env.num_agents, env.action_dim)).astype(np.float32) if continuous
                   else rng.integers(0, env.action_dim, env.num_agents).astype(np.int32))
    for _ in range(10):
        a = act()
        pz.step({n: (a[i] if continuous else int(a[i])) for i, n in enumerate(names)})
    state = from_pettingzoo(pz)
    assert int(state.step) == 10
    step = jax.jit(env.step)
    for t in range(10, STEPS):
        a = act()
        o, r, term, trunc, _ = pz.step({n: (a[i] if continuous else int(a[i])) for i, n in enumerate(names)})
        obs, state, rew, our_term, our_trunc, _ = step(KEY0, state, jnp.asarray(a))
        np.testing.assert_allclose(np.asarray(obs), np.stack([o[n] for n in names]), atol=1e-4)
        np.testing.assert_allclose(np.asarray(rew), [r[n] for n in names], atol=1e-4)
        assert np.asarray(our_trunc).tolist() == [trunc[n] for n in names] == [t == STEPS - 1] * len(names)
        assert not np.asarray(our_term).any() and not any(term.values())

