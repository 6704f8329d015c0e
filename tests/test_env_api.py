"""The environment API contract, checked on the MPE tasks (spread, reference)."""
from __future__ import annotations

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

KEY = jax.random.PRNGKey(0)
# every (task, action type) the registry can build; the API must hold for each
VARIANTS = [("spread", True), ("spread", False), ("reference", True), ("reference", False)]


@pytest.fixture(scope="module", params=VARIANTS, ids=lambda v: f"{v[0]}-{'cont' if v[1] else 'disc'}")
def env(request):
    name, continuous = request.param
    return envs.make(name, continuous=continuous)


def _episode(env, key, steps=None):
    """Run one episode with the env's uniform random actions; returns per-step outputs."""
    return _episode_fn(env, steps or env.max_steps)(key)


@functools.lru_cache(maxsize=None)
def _episode_fn(env, steps):
    """Jitted episode runner, compiled once per (env object, length)."""
    def run(key):
        k_reset, k_run = jax.random.split(key)
        obs0, state = env.reset(k_reset)

        def one(state, k):
            k_act, k_step = jax.random.split(k)
            obs, state, rew, term, trunc, _ = env.step(k_step, state, env.sample_actions(k_act))
            return state, (obs, rew, term, trunc)

        return obs0, jax.lax.scan(one, state, jax.random.split(k_run, steps))[1]

    return jax.jit(run)


def test_registered_names():
    assert {"spread", "reference"} <= set(envs.registered())


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError) as e:
        envs.make("sprad")
    msg = str(e.value)
    assert "sprad" in msg and "spread" in msg and "reference" in msg and "\n" not in msg


@pytest.mark.parametrize("name,valid", [("spread", {"num_agents", "continuous", "local_ratio", "max_steps"}),
                                        ("reference", {"continuous", "local_ratio", "max_steps"})])
def test_unknown_keyword_lists_valid_keywords(name, valid):
    with pytest.raises(ValueError) as e:
        envs.make(name, num_agent=3)
    msg = str(e.value)
    assert "num_agent" in msg and "\n" not in msg
    assert all(k in msg for k in valid)


def test_metadata():
    s = envs.make("spread")
    assert s.continuous and s.num_agents == 3 and s.obs_dims == (18,) * 3 and s.action_dims == (5,) * 3
    assert s.max_steps == 25 and s.agent_names == ("agent_0", "agent_1", "agent_2")
    assert (s.action_low, s.action_high) == (0.0, 1.0)
    s5 = envs.make("spread", num_agents=5, continuous=False)
    assert s5.obs_dims == (4 + 10 + 16,) * 5 and s5.action_dims == (5,) * 5
    r = envs.make("reference")
    assert r.continuous and r.num_agents == 2 and r.obs_dims == (21, 21) and r.action_dims == (15, 15)
    assert envs.make("reference", continuous=False).action_dims == (50, 50)
    with pytest.raises(ValueError, match="local_ratio"):
        envs.make("spread", local_ratio=1.5)
    with pytest.raises(ValueError, match="num_agents"):
        envs.make("spread", num_agents=1)


def test_wrong_action_shape_fails_at_trace_time(env):
    _, state = env.reset(KEY)
    good = env.sample_actions(KEY)
    bad = jnp.concatenate([good, good[:1]])  # one agent too many
    expected = str((env.num_agents, env.action_dim) if env.continuous else (env.num_agents,))
    with pytest.raises(ValueError, match=re.escape(expected)):
        jax.jit(env.step).lower(KEY, state, bad)  # tracing alone must raise


def test_wrong_action_dtype_fails_at_trace_time(env):
    _, state = env.reset(KEY)
    good = env.sample_actions(KEY)
    bad = good.astype(jnp.int32) if env.continuous else good.astype(jnp.float32)
    with pytest.raises(TypeError, match="int" if env.continuous else "float"):
        jax.jit(env.step).lower(KEY, state, bad)


def test_extreme_actions_give_finite_outputs(env):
    _, state = env.reset(KEY)
    if env.continuous:
        values = jnp.array([jnp.nan, jnp.inf, -jnp.inf, 1e30, -1e30, 0.5])
        shape = (env.num_agents, env.action_dim)
        batch = [jnp.full(shape, v) for v in values]
        batch.append(jax.random.choice(KEY, values, shape))
    else:
        big = jnp.iinfo(jnp.int32).max
        batch = [jnp.full((env.num_agents,), v, jnp.int32) for v in (-big, -1, 10**6, big)]
    step = jax.jit(env.step)
    for actions in batch:
        s = state
        for _ in range(env.max_steps):
            obs, s, rew, *_ = step(KEY, s, actions)
            assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(rew)).all()
    if env.continuous:  # NaN/inf are documented to act as 0, huge values as the bound
        nan_out = step(KEY, state, jnp.full(shape, jnp.nan))[0]
        zero_out = step(KEY, state, jnp.zeros(shape))[0]
        np.testing.assert_array_equal(np.asarray(nan_out), np.asarray(zero_out))
        huge_out = step(KEY, state, jnp.full(shape, 1e30))[0]
        one_out = step(KEY, state, jnp.ones(shape))[0]
        np.testing.assert_array_equal(np.asarray(huge_out), np.asarray(one_out))


def test_coincident_agents_stay_finite():
    env = envs.make("spread")
    _, state = env.reset(KEY)
    state = state.replace(p_pos=state.p_pos.at[1].set(state.p_pos[0]))
    obs, *_ = jax.jit(env.step)(KEY, state, env.sample_actions(KEY))
    assert np.isfinite(np.asarray(obs)).all()


def test_episode_is_max_steps_and_truncated(env):
    obs0, (obs, rew, term, trunc) = _episode(env, KEY, steps=env.max_steps + 1)
    assert env.max_steps == 25
    assert obs0.shape == (env.num_agents, env.obs_dim) and obs0.dtype == jnp.float32
    assert obs.shape == (26, env.num_agents, env.obs_dim) and obs.dtype == jnp.float32
    assert rew.shape == (26, env.num_agents) and rew.dtype == jnp.float32
    assert term.dtype == jnp.bool_ and trunc.dtype == jnp.bool_
    trunc, term = np.asarray(trunc), np.asarray(term)
    assert not term.any()
    assert not trunc[:24].any() and trunc[24].all()  # the 25th step ends the episode


def test_max_steps_keyword():
    env = envs.make("spread", max_steps=7)
    _, (_, _, term, trunc) = _episode(env, KEY)
    assert np.asarray(trunc)[:, 0].tolist() == [False] * 6 + [True] and not np.asarray(term).any()


def test_reset_distribution(env):
    keys = jax.random.split(KEY, 4096)
    obs, state = jax.jit(jax.vmap(env.reset))(keys)
    n, e = env.num_agents, env.num_agents + env.num_landmarks
    assert state.p_pos.shape == (4096, e, 2) and state.p_vel.shape == (4096, e, 2)
    assert state.p_pos.dtype == jnp.float32 and state.step.dtype == jnp.int32
    assert state.c.shape[:2] == (4096, n) and not np.asarray(state.c).any()
    assert not np.asarray(state.p_vel).any() and not np.asarray(state.step).any()
    pos = np.asarray(state.p_pos)
    assert pos.min() >= -1.0 and pos.max() < 1.0
    # uniform on [-1, 1): mean 0, variance 1/3, and every coordinate independent of the others
    flat = pos.reshape(4096, -1)
    se = np.sqrt(1 / 3 / 4096)
    assert np.abs(flat.mean(0)).max() < 5 * se
    assert np.abs(flat.var(0) - 1 / 3).max() < 5 * np.sqrt(4 / 45 / 4096)
    corr = np.corrcoef(flat.T) - np.eye(flat.shape[1])
    assert np.abs(corr).max() < 5 / np.sqrt(4096)
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(jax.vmap(env.observe)(state)))
    if env.name == "reference":  # each goal landmark uniform over the 3 landmarks
        goal = np.asarray(state.goal)
        freq = np.stack([(goal == g).mean(0) for g in range(3)])
        assert np.abs(freq - 1 / 3).max() < 5 * np.sqrt(2 / 9 / 4096)


def test_jit_vmap_over_envs(env):
    keys = jax.random.split(KEY, 64)
    _, state0 = jax.jit(jax.vmap(env.reset))(keys)
    act = jax.jit(jax.vmap(env.sample_actions))(keys)
    obs, _, rew, term, trunc, info = jax.jit(jax.vmap(env.step))(keys, state0, act)
    assert obs.shape == (64, env.num_agents, env.obs_dim) and rew.shape == (64, env.num_agents)
    assert term.shape == trunc.shape == (64, env.num_agents) and isinstance(info, dict)
    # each vmapped env equals the same env stepped alone
    single = jax.jit(env.step)(keys[3], jax.tree.map(lambda x: x[3], state0), act[3])
    np.testing.assert_allclose(np.asarray(single[0]), np.asarray(obs[3]), atol=1e-6)


def test_same_key_same_trajectory(env):
    a = _episode(env, KEY)
    b = _episode(env, KEY)
    c = _episode(env, jax.random.PRNGKey(1))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.allclose(np.asarray(a[0]), np.asarray(c[0]))


def test_global_state_is_all_observations(env):
    obs, state = env.reset(KEY)
    gs = env.global_state(state)
    assert gs.shape == (env.global_state_dim,)
    np.testing.assert_array_equal(np.asarray(gs), np.asarray(obs).reshape(-1))
