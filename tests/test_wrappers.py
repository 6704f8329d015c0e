"""AutoResetWrapper / EpisodeStatsWrapper against a manual rollout of the unwrapped env.

The toy env below (also imported by the adapter / render tests) has heterogeneous agents, a
custom global state, terminates at a random step drawn at reset and is truncated at
``max_steps`` otherwise, so both kinds of episode end happen in a short rollout.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs.core import MultiAgentEnv
from envs.wrappers import AutoResetWrapper, EpisodeStatsWrapper, wrap_for_training


@struct.dataclass
class ToyState:
    p_pos: jax.Array  # [N, 2]
    count: jax.Array  # steps taken
    terminate_at: jax.Array  # step at which the episode terminates (may exceed max_steps)


class ToyEnv(MultiAgentEnv):
    """Two agents drifting on a plane; agent 0 sees 3 numbers, agent 1 sees 2."""

    name = "toy"

    def __init__(self, continuous: bool = True, max_steps: int = 6):
        self.num_agents = 2
        self.obs_dims = (3, 2)
        self.action_dims = (2, 1) if continuous else (3, 2)
        self.continuous = continuous
        self.max_steps = max_steps
        self.action_low, self.action_high = -1.0, 1.0
        self.agent_names = ("alpha", "beta")
        self.extra_attribute = "toy-only"

    def reset(self, key):
        k_pos, k_term = jax.random.split(key)
        state = ToyState(p_pos=jax.random.uniform(k_pos, (2, 2), minval=-1.0, maxval=1.0),
                         count=jnp.zeros((), jnp.int32),
                         terminate_at=jax.random.randint(k_term, (), 2, self.max_steps + 3))
        return self.observe(state), state

    def step(self, key, state, actions):
        actions = self.check_actions(actions)
        if self.continuous:
            move = jnp.stack([actions[0, :2], jnp.stack([actions[1, 0], -actions[1, 0]])])
        else:
            move = jnp.stack([actions.astype(jnp.float32), -actions.astype(jnp.float32)], axis=1) * 0.5
        noise = 0.01 * jax.random.normal(key, (2, 2))
        p_pos = state.p_pos + 0.1 * move + noise
        count = state.count + 1
        state = ToyState(p_pos=p_pos, count=count, terminate_at=state.terminate_at)
        reward = -jnp.linalg.norm(p_pos, axis=1) + 0.1 * count
        terminated = jnp.full((2,), count >= state.terminate_at)
        truncated = jnp.full((2,), count >= self.max_steps) & ~terminated
        info = {"normalized_return": count / self.max_steps, "toy_flag": count % 2 == 0}
        return self.observe(state), state, reward, terminated, truncated, info

    def observe(self, state):
        c = state.count.astype(jnp.float32)
        return self.pad_obs([jnp.concatenate([state.p_pos[0], c[None]]), state.p_pos[1]])

    # A critic input that is *not* the concatenated observations, to catch wrappers that
    # fall back to the base-class default.
    @property
    def global_state_dim(self) -> int:
        return 5

    def global_state(self, state):
        return jnp.concatenate([state.p_pos.reshape(-1), state.count[None].astype(jnp.float32)])


B, T = 3, 30


def make_wrapped_rollout(base: MultiAgentEnv, num_envs: int, steps: int):
    """One jit of a scan over ``steps`` vmapped wrapped steps; returns a function of the seed."""
    env = wrap_for_training(base)

    @jax.jit
    def rollout(seed):
        key = jax.random.PRNGKey(seed)
        k_reset, k_steps, k_act = jax.random.split(key, 3)
        obs0, state0 = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))

        def body(state, keys):
            k_step, k_a = keys
            actions = jax.vmap(env.sample_actions)(jax.random.split(k_a, num_envs))
            obs, state, reward, term, trunc, info = jax.vmap(env.step)(
                jax.random.split(k_step, num_envs), state, actions)
            gs = jax.vmap(env.global_state)(state)
            return state, (actions, obs, gs, reward, term, trunc, info)

        keys = (jax.random.split(k_steps, steps), jax.random.split(k_act, steps))
        _, traj = jax.lax.scan(body, state0, keys)
        return obs0, traj, (k_reset, k_steps)

    return rollout


@pytest.fixture(scope="module")
def toy():
    return ToyEnv()


@pytest.fixture(scope="module")
def wrapped_rollout(toy):
    return make_wrapped_rollout(toy, B, T)


def manual_reference(env: MultiAgentEnv, actions: np.ndarray, k_reset, k_steps):
    """The unwrapped env stepped in a Python loop, resetting by hand with the same key split the
    wrapper documents, and numpy bookkeeping of the episode statistics."""
    steps, num_envs = actions.shape[:2]
    step, reset, global_state = jax.jit(env.step), jax.jit(env.reset), jax.jit(env.global_state)
    reset_keys = jax.random.split(k_reset, num_envs)
    # per (t, env): the key the wrapper receives, then its (step, reset) halves
    per_env = jax.vmap(lambda k: jax.random.split(k, num_envs))(jax.random.split(k_steps, steps))
    halves = jax.vmap(jax.vmap(jax.random.split))(per_env)
    n, d, g = env.num_agents, env.obs_dim, env.global_state_dim
    ref = {k: np.zeros((steps, num_envs) + s) for k, s in [
        ("obs", (n, d)), ("final_obs", (n, d)), ("final_gs", (g,)), ("gs", (g,)), ("reward", (n,)),
        ("term", (n,)), ("trunc", (n,)), ("done", ()), ("ret", ()), ("len", ()), ("norm", ()), ("flag", ())]}
    obs0 = []
    for b in range(num_envs):
        obs, state = reset(reset_keys[b])
        obs0.append(np.asarray(obs))
        ret, length = 0.0, 0
        for t in range(steps):
            k_step, k_next_reset = halves[t, b]
            obs, state, reward, term, trunc, info = step(k_step, state, actions[t, b])
            ref["final_obs"][t, b] = obs
            ref["final_gs"][t, b] = global_state(state)
            ref["reward"][t, b], ref["term"][t, b], ref["trunc"][t, b] = reward, term, trunc
            ref["flag"][t, b] = info.get("toy_flag", 0)
            ret += float(np.sum(np.asarray(reward, np.float64)))
            length += 1
            if bool(np.any(term) or np.any(trunc)):
                ref["done"][t, b], ref["ret"][t, b], ref["len"][t, b] = True, ret, length
                ref["norm"][t, b] = info.get("normalized_return", 0)
                ret, length = 0.0, 0
                obs, state = reset(k_next_reset)
            ref["obs"][t, b] = obs
            ref["gs"][t, b] = global_state(state)
    return np.stack(obs0), ref


def assert_matches_reference(env, out):
    obs0, (actions, obs, gs, reward, term, trunc, info), (k_reset, k_steps) = out
    ref_obs0, ref = manual_reference(env, np.asarray(actions), k_reset, k_steps)
    np.testing.assert_allclose(obs0, ref_obs0, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(obs, ref["obs"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(gs, ref["gs"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(info["final_obs"], ref["final_obs"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(info["final_global_state"], ref["final_gs"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(reward, ref["reward"], rtol=1e-5, atol=1e-5)
    # termination and truncation reach the trainer separately, from the finished step
    np.testing.assert_array_equal(term, ref["term"].astype(bool))
    np.testing.assert_array_equal(trunc, ref["trunc"].astype(bool))
    np.testing.assert_array_equal(info["episode_done"], ref["done"].astype(bool))
    np.testing.assert_allclose(info["episode_team_return"], ref["ret"], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(info["episode_agent_return_mean"], ref["ret"] / env.num_agents, rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(info["episode_length"], ref["len"])
    return ref, info


def test_matches_manual_rollout(toy, wrapped_rollout):
    ref, info = assert_matches_reference(toy, wrapped_rollout(0))
    # the rollout must contain both kinds of episode end, or the test proves little
    assert ref["term"][..., 0].sum() >= 2 and ref["trunc"][..., 0].sum() >= 2
    assert ref["done"].sum() >= 2 * B
    np.testing.assert_allclose(info["episode_normalized_return"], ref["norm"], rtol=1e-6)
    # inner info entries pass through untouched
    np.testing.assert_array_equal(info["toy_flag"], ref["flag"].astype(bool))


def test_spread_episodes_are_truncated_at_25_steps():
    import envs

    spread = envs.make("spread", continuous=False)
    ref, info = assert_matches_reference(spread, make_wrapped_rollout(spread, 2, 55)(0))
    # episodes end at t = 25, 50 (1-based) by truncation only
    ends = np.flatnonzero(ref["done"][:, 0]) + 1
    np.testing.assert_array_equal(ends, [25, 50])
    assert not ref["term"].any()
    np.testing.assert_array_equal(np.asarray(info["episode_length"])[ends - 1], 25)
    assert "episode_normalized_return" not in info


def test_final_obs_differs_from_returned_obs_exactly_at_episode_ends(wrapped_rollout):
    _, (_, obs, _, _, term, trunc, info), _ = wrapped_rollout(1)
    done = np.asarray(info["episode_done"])
    same = np.all(np.asarray(info["final_obs"]) == np.asarray(obs), axis=(-2, -1))
    np.testing.assert_array_equal(done, np.any(np.asarray(term) | np.asarray(trunc), axis=-1))
    np.testing.assert_array_equal(same, ~done)
    # outside episode ends all statistics are zero
    for k in ("episode_team_return", "episode_length", "episode_normalized_return"):
        assert np.all(np.asarray(info[k])[~done] == 0), k


def test_deterministic_in_the_key(wrapped_rollout):
    a = jax.tree.leaves(wrapped_rollout(3))
    b = jax.tree.leaves(wrapped_rollout(3))
    c = jax.tree.leaves(wrapped_rollout(4))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_metadata_and_global_state_are_the_inner_envs(toy):
    env = wrap_for_training(toy)
    for attr in ("name", "num_agents", "obs_dims", "action_dims", "continuous", "max_steps", "action_low",
                 "action_high", "agent_names", "obs_dim", "action_dim", "heterogeneous", "global_state_dim"):
        assert getattr(env, attr) == getattr(toy, attr), attr
    np.testing.assert_array_equal(env.obs_mask, toy.obs_mask)
    np.testing.assert_array_equal(env.action_mask, toy.action_mask)
    assert env.extra_attribute == "toy-only"
    assert env.unwrapped is toy
    obs, state = env.reset(jax.random.PRNGKey(0))
    obs_ref, state_ref = toy.reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(env.global_state(state), toy.global_state(state_ref))
    assert env.global_state(state).shape == (env.global_state_dim,)
    np.testing.assert_array_equal(env.observe(state), obs_ref)
    inner = env.unwrap_state(state)
    assert isinstance(inner, ToyState)
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(inner), jax.tree.leaves(state_ref)))
    key = jax.random.PRNGKey(1)
    np.testing.assert_array_equal(env.sample_actions(key), toy.sample_actions(key))
    with pytest.raises(ValueError, match="shape"):
        env.check_actions(jnp.zeros((3, 2)))


def test_discrete_env_and_stats_without_autoreset():
    # Stats alone (no auto-reset) still restart their counters at each episode end.
    toy = ToyEnv(continuous=False, max_steps=3)
    env = EpisodeStatsWrapper(toy)
    step = jax.jit(env.step)
    _, state = env.reset(jax.random.PRNGKey(0))
    rewards = []
    for t in range(3):
        _, state, r, term, trunc, info = step(jax.random.PRNGKey(t), state, jnp.array([2, 1]))
        rewards.append(np.asarray(r, np.float64))
        if bool(info["episode_done"]):
            break
    assert bool(info["episode_done"])
    assert int(info["episode_length"]) == len(rewards)
    np.testing.assert_allclose(float(info["episode_team_return"]), np.sum(rewards), rtol=1e-5)
    assert int(state.length) == 0 and float(state.team_return) == 0.0


def test_env_without_normalized_return_gets_no_such_key():
    class Plain(ToyEnv):
        def step(self, key, state, actions):
            out = super().step(key, state, actions)
            return out[:5] + ({},)

    env = wrap_for_training(Plain())
    _, state = env.reset(jax.random.PRNGKey(0))
    *_, info = env.step(jax.random.PRNGKey(1), state, env.sample_actions(jax.random.PRNGKey(2)))
    assert "episode_normalized_return" not in info
    assert {"final_obs", "final_global_state", "episode_done", "episode_length"} <= set(info)


def test_wrapping_a_non_env_is_a_clear_error():
    with pytest.raises(TypeError, match="envs.make"):
        AutoResetWrapper(object())
