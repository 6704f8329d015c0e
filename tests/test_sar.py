"""Swarm search and rescue (envs/sar) against its contract (docs/SAR.md, "The task": the rules and
the invariants) and a numpy reference.

The reference step below is written from the contract's rules with plain loops, independently of the
vectorised JAX code; hand-built states make every rule fire at least once.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.render import render_frame
from envs.sar import SARState, SearchAndRescue, scripted_policy
from envs.wrappers import AutoResetWrapper, EpisodeStatsState, EpisodeStatsWrapper

KEY = jax.random.PRNGKey(0)


@functools.lru_cache(maxsize=None)
def _jit_step(env):
    return jax.jit(env.step)


# ---- metadata ------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw", [{}, dict(n_scouts=3, n_rescuers=1, n_victims=5, coverage_grid=3),
                                dict(n_scouts=1, n_rescuers=4, n_victims=2, n_obstacles=0)])
def test_observation_sizes_follow_the_spec(kw):
    env = SearchAndRescue(**kw)
    s, r, v, g = (kw.get("n_scouts", 2), kw.get("n_rescuers", 2), kw.get("n_victims", 6),
                  kw.get("coverage_grid", 4))
    n = s + r
    # spec: common 7, others 2(N-1), 4 per victim (+1 progress for rescuers), scouts G^2 coverage
    scout, rescuer = 7 + 2 * (n - 1) + 4 * v + g * g, 7 + 2 * (n - 1) + 5 * v
    assert env.obs_dims == (scout,) * s + (rescuer,) * r
    assert env.action_dims == (2,) * s + (3,) * r and (env.action_low, env.action_high) == (-1.0, 1.0)
    assert SearchAndRescue(continuous=False, **kw).action_dims == (5,) * s + (6,) * r
    obs, state = jax.jit(env.reset)(KEY)
    assert obs.shape == (n, max(scout, rescuer))
    assert np.all(np.asarray(obs)[~env.obs_mask] == 0.0)  # padding is zero
    assert env.global_state(state).shape == (env.global_state_dim,)
    assert env.agent_names[0] == "scout_0" and env.agent_names[-1] == f"rescuer_{r - 1}"


def test_defaults_and_presets():
    sar = envs.make("sar")
    assert sar.obs_dims == (53, 53, 43, 43) and sar.continuous and sar.max_steps == 200
    disc = envs.make("sar_discrete")
    assert not disc.continuous and disc.action_dims == (5, 5, 6, 6) and disc.name == "sar_discrete"
    sw = envs.make("sar_swarm")
    assert (sw.n_scouts, sw.n_rescuers, sw.n_victims, sw.arena, sw.max_steps) == (8, 8, 24, 2.0, 400)
    assert sw.obs_dims == (7 + 30 + 96 + 16,) * 8 + (7 + 30 + 120,) * 8 and sw.name == "sar_swarm"
    assert envs.make("sar_swarm", continuous=False, n_victims=10).n_victims == 10
    assert SearchAndRescue(global_state_kind="obs").global_state_dim == 4 * 53
    # the spec's role table
    np.testing.assert_allclose(sar.max_speed, [1.0, 1.0, 0.5, 0.5])
    np.testing.assert_allclose(sar.accel, [4.0, 4.0, 3.0, 3.0])
    np.testing.assert_allclose(sar.sensor, [0.4, 0.4, 0.15, 0.15])


@pytest.mark.parametrize("kw,word", [(dict(n_victims=0), "n_victims"), (dict(rescue_steps=1.5), "rescue_steps"),
                                     (dict(damping=1.0), "damping"), (dict(n_obstacles=16), "n_obstacles"),
                                     (dict(global_state_kind="x"), "global_state_kind"),
                                     (dict(obstacle_radius_min=0.3), "obstacle_radius_min"),
                                     (dict(shape_gamma=0.0), "shape_gamma"), (dict(shape_gamma=1.5), "shape_gamma"),
                                     (dict(shape_approach=-1.0), "shape_approach"),
                                     (dict(shape_radius=0.0), "shape_radius"),
                                     (dict(victim_order="random"), "victim_order")])
def test_bad_arguments_give_one_line_errors(kw, word):
    with pytest.raises(ValueError) as e:
        envs.make("sar", **kw)
    assert word in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValueError, match="n_victim"):
        envs.make("sar_swarm", n_victim=3)


# ---- a numpy reference step ----------------------------------------------------------------------
def _hand_state(env: SearchAndRescue) -> SARState:
    """Scout 0 hits the right wall above max speed; scout 1 flies into obstacle 0; rescuer 0
    completes a rescue; rescuer 1 overlaps rescuer 0 and sits on a hidden victim; scout 0
    detects victim 4."""
    f = env.coverage_grid * env.coverage_subcells
    visited = np.zeros((f, f), bool)
    visited[0, :5] = True
    progress = np.zeros((2, 6), np.int32)
    progress[0, 0], progress[1, 0], progress[0, 2] = 2, 1, 1
    return SARState(
        pos=jnp.array([[0.97, 0.0], [0.0, 0.52], [-0.5, -0.49], [-0.45, -0.49]], jnp.float32),
        vel=jnp.array([[0.8, 0.0], [0.0, -0.5], [0.0, 0.0], [0.1, 0.05]], jnp.float32),
        obstacle_pos=jnp.array([[0.0, 0.3], [0.5, -0.3]], jnp.float32),
        obstacle_radius=jnp.array([0.2, 0.15], jnp.float32),
        victim_pos=jnp.array([[-0.5, -0.5], [-0.40, -0.49], [-0.8, 0.8], [0.5, -0.8], [0.7, 0.1], [0.9, 0.9]],
                             jnp.float32),
        detected=jnp.array([True, False, True, True, False, False]),
        rescued=jnp.array([False, False, False, True, False, False]),
        progress=jnp.asarray(progress), visited=jnp.asarray(visited), step=jnp.array(17, jnp.int32),
        reached=jnp.array([True, False, False, True, False, False]), collisions=jnp.array(4, jnp.int32),
        obstacle_hits=jnp.array(2, jnp.int32), task_return=jnp.array(0.5, jnp.float32))


HAND_ACTIONS = np.array([[1.0, 0.5, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-0.2, 0.0, 0.7]], np.float32)


def _reference_step(env: SearchAndRescue, st: SARState, actions: np.ndarray):
    """The spec's rules, one agent / victim at a time, in float64."""
    s = jax.tree.map(lambda x: np.array(x, np.float64) if np.issubdtype(np.asarray(x).dtype, np.floating)
                     else np.array(x), st)
    n, a = env.num_agents, env.arena
    pos, vel = s.pos.copy(), s.vel.copy()
    inside_count = 0
    for i in range(n):
        rescuer = i >= env.n_scouts
        accel, vmax, rad = (3.0, 0.5, 0.05) if rescuer else (4.0, 1.0, 0.05)
        u = np.clip(actions[i, :2], -1, 1)
        pos[i] = pos[i] + vel[i] * 0.1
        vel[i] = vel[i] * (1 - 0.25) + accel * u * 0.1
        sp = np.hypot(*vel[i])
        if sp > vmax:
            vel[i] *= vmax / sp
        for k in range(2):
            lo, hi = -a + rad, a - rad
            if pos[i, k] <= lo:
                pos[i, k] = lo
                vel[i, k] = max(vel[i, k], 0.0)
            if pos[i, k] >= hi:
                pos[i, k] = hi
                vel[i, k] = min(vel[i, k], 0.0)
        for c, r in zip(s.obstacle_pos, s.obstacle_radius):
            d = np.hypot(*(pos[i] - c))
            if d < r:
                nrm = (pos[i] - c) / d
                pos[i] = c + nrm * (r + 1e-4)  # just outside the boundary (the env's documented PUSH_EPS)
                vel[i] = vel[i] - min(vel[i] @ nrm, 0.0) * nrm
                inside_count += 1
    sensors = [0.4] * env.n_scouts + [0.15] * env.n_rescuers
    detected = s.detected.copy()
    for j, vp in enumerate(s.victim_pos):
        if any(np.hypot(*(pos[i] - vp)) <= sensors[i] for i in range(n)):
            detected[j] = True
    f = env.coverage_grid * env.coverage_subcells
    visited = s.visited.copy()
    for yi in range(f):
        for xi in range(f):
            c = np.array([-a + (xi + 0.5) * 2 * a / f, -a + (yi + 0.5) * 2 * a / f])
            if any(np.hypot(*(pos[i] - c)) <= sensors[i] for i in range(n)):
                visited[yi, xi] = True
    progress, rescued = s.progress.copy(), s.rescued.copy()
    for ri in range(env.n_rescuers):
        i = env.n_scouts + ri
        for j, vp in enumerate(s.victim_pos):
            ok = (np.hypot(*(pos[i] - vp)) <= 0.08 and actions[i, 2] > 0 and detected[j] and not s.rescued[j])
            progress[ri, j] = progress[ri, j] + 1 if ok else 0
    for j in range(env.n_victims):
        if progress[:, j].max() >= 3:
            rescued[j] = True
        if rescued[j]:
            progress[:, j] = 0
    pairs = sum(np.hypot(*(pos[i] - pos[k])) < 0.1 for i in range(n) for k in range(i + 1, n))
    reward = (1.0 * (rescued & ~s.rescued).sum() + 0.1 * (detected & ~s.detected).sum()
              - 0.05 * pairs - 0.05 * inside_count)
    return dict(pos=pos, vel=vel, detected=detected, rescued=rescued, progress=progress, visited=visited,
                reward=reward)


def _reference_obs(env: SearchAndRescue, st: SARState) -> list:
    """Per-agent observation vectors, built field by field from the spec's list."""
    n, g, k = env.num_agents, env.coverage_grid, env.coverage_subcells
    pos, vel = np.asarray(st.pos, float), np.asarray(st.vel, float)
    cov = np.asarray(st.visited, float).reshape(g, k, g, k).mean(axis=(1, 3)).ravel()
    out = []
    for i in range(n):
        rescuer = i >= env.n_scouts
        o = list(pos[i]) + list(vel[i]) + ([0.0, 1.0] if rescuer else [1.0, 0.0])
        o.append(1.0 - int(st.step) / env.max_steps)
        for j in range(n):
            if j != i:
                o += list(pos[j] - pos[i])
        for v in range(env.n_victims):
            det = bool(st.detected[v])
            o += list(np.asarray(st.victim_pos[v], float) - pos[i]) if det else [0.0, 0.0]
            o += [float(det), float(st.rescued[v])]
            if rescuer:
                o.append(float(st.progress[i - env.n_scouts, v]) / env.rescue_steps)
        if not rescuer:
            o += list(cov)
        out.append(np.array(o))
    return out


def test_one_step_matches_the_numpy_reference():
    env = envs.make("sar")
    st = _hand_state(env)
    obs, nxt, reward, term, trunc, info = _jit_step(env)(KEY, st, jnp.asarray(HAND_ACTIONS))
    ref = _reference_step(env, st, HAND_ACTIONS)
    np.testing.assert_allclose(nxt.pos, ref["pos"], atol=1e-6)
    np.testing.assert_allclose(nxt.vel, ref["vel"], atol=1e-6)
    for name in ("detected", "rescued", "progress", "visited"):
        np.testing.assert_array_equal(np.asarray(getattr(nxt, name)), ref[name], err_msg=name)
    np.testing.assert_allclose(reward, np.full(4, ref["reward"]), rtol=1e-6)
    # the scene was built so that: +1 rescue, +0.1 x 2 detections, -0.05 collision, -0.05 obstacle
    assert ref["reward"] == pytest.approx(1.1) and ref["rescued"][0] and ref["detected"][[1, 4]].all()
    assert ref["pos"][0, 0] == pytest.approx(0.95) and ref["vel"][0, 0] == 0.0   # wall
    assert ref["progress"][1, 1] == 1 and ref["progress"][0, 2] == 0             # not winching here
    assert int(nxt.step) == 18 and not term.any() and not trunc.any()
    assert float(info["normalized_return"]) == pytest.approx(2 / 6)
    # diagnostics: victim 1 is detected with rescuer 0 within reach; one more collision and push-out
    np.testing.assert_array_equal(np.asarray(nxt.reached), [True, True, False, True, False, False])
    assert float(info["detected_fraction"]) == pytest.approx(5 / 6)
    assert float(info["reached_fraction"]) == pytest.approx(3 / 6)
    assert int(info["collisions"]) == 5 and int(info["obstacle_hits"]) == 3
    assert float(info["task_return"]) == pytest.approx(0.5 + 1.1)
    for i, o in enumerate(_reference_obs(env, nxt)):
        np.testing.assert_allclose(obs[i, :o.size], o, atol=1e-6, err_msg=f"agent {i}")
        assert np.all(np.asarray(obs[i, o.size:]) == 0.0)
    # the compact critic state holds the same facts
    gs = np.asarray(env.global_state(nxt))
    assert gs.shape == (69,)
    np.testing.assert_allclose(gs[:8], np.asarray(nxt.pos).ravel())


def test_discrete_actions_move_along_axes_and_winch_holds():
    env = envs.make("sar_discrete")
    st = _hand_state(env)
    st = st.replace(vel=st.vel.at[2].set(jnp.array([0.3, 0.3])))
    obs, nxt, *_ = _jit_step(env)(KEY, st, jnp.array([2, 3, 5, 1], jnp.int32))
    p0, v0 = np.asarray(st.pos, float), np.asarray(st.vel, float)
    # scout 1: -y force of accel 4; rescuer 1: -x force of accel 3 (no wall or obstacle involved)
    np.testing.assert_allclose(nxt.vel[3], v0[3] * 0.75 + np.array([-0.3, 0.0]), atol=1e-6)
    np.testing.assert_allclose(nxt.pos[3], p0[3] + v0[3] * 0.1, atol=1e-6)
    # rescuer 0 winches and holds: no motion, and victim 0 gets rescued as in the continuous case
    np.testing.assert_allclose(nxt.pos[2], p0[2], atol=0)
    np.testing.assert_allclose(nxt.vel[2], 0.0, atol=0)
    assert bool(nxt.rescued[0])


# ---- episode ends and the metric -----------------------------------------------------------------
def _last_rescue_state(env: SearchAndRescue, step: int) -> SARState:
    st = _hand_state(env)
    return st.replace(rescued=jnp.array([False, True, True, True, True, True]), detected=jnp.ones(6, bool),
                      progress=jnp.zeros((2, 6), jnp.int32).at[0, 0].set(2), step=jnp.array(step, jnp.int32))


def test_termination_truncation_and_normalized_return():
    env = envs.make("sar")
    step = _jit_step(env)
    still = jnp.zeros((4, 3)).at[2, 2].set(1.0)  # only rescuer 0 winches
    idle = jnp.zeros((4, 3))
    # the last victim rescued: terminated everywhere, not truncated, metric 1
    _, _, r, term, trunc, info = step(KEY, _last_rescue_state(env, 5), still)
    assert term.all() and not trunc.any() and float(info["normalized_return"]) == 1.0
    # +1 rescue; the hand scene's rescuer overlap and scout-in-obstacle still cost 0.05 each
    assert np.all(np.asarray(r) == r[0]) and float(r[0]) == pytest.approx(1.0 - 0.05 - 0.05)
    # ... also on the very last step: termination wins, no truncation flag
    _, _, _, term, trunc, _ = step(KEY, _last_rescue_state(env, env.max_steps - 1), still)
    assert term.all() and not trunc.any()
    # time runs out with a victim left: truncated, not terminated, metric 5/6
    _, _, _, term, trunc, info = step(KEY, _last_rescue_state(env, env.max_steps - 1), idle)
    assert trunc.all() and not term.any() and float(info["normalized_return"]) == pytest.approx(5 / 6)
    _, _, _, term, trunc, _ = step(KEY, _last_rescue_state(env, env.max_steps - 2), idle)
    assert not term.any() and not trunc.any()
    # the episode statistics wrapper reports the metric at the episode end
    wrapped = EpisodeStatsWrapper(AutoResetWrapper(env))
    ws = EpisodeStatsState(env_state=_last_rescue_state(env, 5), team_return=jnp.float32(0.0),
                           length=jnp.int32(5))
    info = jax.jit(wrapped.step)(KEY, ws, still)[-1]
    assert bool(info["episode_done"]) and float(info["episode_normalized_return"]) == 1.0


def test_nearest_victim_order_sorts_each_agents_slots():
    fixed, nearest = envs.make("sar"), envs.make("sar", victim_order="nearest")
    st = _hand_state(fixed)
    o_fixed, o_near = np.asarray(fixed.observe(st)), np.asarray(nearest.observe(st))
    c = 7 + 2 * (fixed.num_agents - 1)
    np.testing.assert_array_equal(o_fixed[:, :c], o_near[:, :c])      # common part unchanged
    det, res = np.asarray(st.detected), np.asarray(st.rescued)
    for i in range(fixed.num_agents):
        w = 5 if i >= fixed.n_scouts else 4
        slots = o_fixed[i, c:c + w * 6].reshape(6, w)
        # reference: open victims by distance, then rescued, then undetected, ties in index order
        dist = np.hypot(*(np.asarray(st.victim_pos, float) - np.asarray(st.pos[i], float)).T)
        open_ = [v for v in sorted(range(6), key=lambda v: dist[v]) if det[v] and not res[v]]
        order = open_ + [v for v in range(6) if res[v]] + [v for v in range(6) if not det[v]]
        np.testing.assert_allclose(o_near[i, c:c + w * 6].reshape(6, w), slots[order], atol=1e-6, err_msg=f"agent {i}")
        np.testing.assert_array_equal(o_near[i, c + w * 6:], o_fixed[i, c + w * 6:])   # coverage, padding


# ---- potential-based shaping -------------------------------------------------------------------
SHAPING = dict(shape_approach=0.5, shape_progress=0.3, shape_coverage=0.25, shape_radius=0.8, shape_gamma=0.97)


def _reference_potential(st, n_scouts=2, rescue_steps=3, w=SHAPING) -> float:
    """phi of the docstring, one victim and one rescuer at a time (float64)."""
    total = w["shape_coverage"] * float(np.mean(np.asarray(st.visited)))
    for v in range(len(st.victim_pos)):
        if not bool(st.detected[v]) or bool(st.rescued[v]):
            continue
        close = [max(0.0, 1.0 - float(np.hypot(*(np.asarray(p, float) - np.asarray(st.victim_pos[v], float))))
                     / w["shape_radius"]) for p in st.pos[n_scouts:]]
        prog = max(int(st.progress[r, v]) for r in range(len(st.progress))) / rescue_steps
        total += w["shape_approach"] * max(close) + w["shape_progress"] * prog
    return total


@functools.lru_cache(maxsize=None)
def _scripted_episode(shaped: bool):
    """One scripted sar episode (200 steps, no auto-reset): states before each step, rewards, infos."""
    env = envs.make("sar", **(SHAPING if shaped else {}))
    policy = scripted_policy(env)

    def body(carry, k):
        obs, st = carry
        obs2, st2, r, term, trunc, info = env.step(k, st, policy(k, obs))
        return (obs2, st2), (st, st2, r[0], term[0], info)

    obs, st = env.reset(jax.random.PRNGKey(3))
    _, out = jax.lax.scan(body, (obs, st), jax.random.split(KEY, env.max_steps))
    return jax.device_get(out)


def test_shaping_is_potential_based_and_changes_nothing_else():
    before, after, r_plain, term, info = _scripted_episode(False)
    before_s, after_s, r_shaped, term_s, info_s = _scripted_episode(True)
    # the same dynamics, termination and metric; unshaped reward = task_return increments
    jax.tree.map(np.testing.assert_array_equal, (before, term, info), (before_s, term_s, info_s))
    t_end = int(np.argmax(term)) + 1 if term.any() else len(term)
    assert 20 < t_end <= len(term) and info["normalized_return"][t_end - 1] > 0.5
    task = np.diff(np.concatenate([[0.0], info["task_return"]]))
    np.testing.assert_allclose(r_plain[:t_end], task[:t_end], atol=1e-5)
    # F_t = gamma phi(s_t+1) - phi(s_t), phi(terminal) = 0, against the loop reference
    g = SHAPING["shape_gamma"]
    take = lambda tree, t: jax.tree.map(lambda x: x[t], tree)
    phi = np.array([_reference_potential(take(before, t)) for t in range(t_end)])
    phi_next = np.array([0.0 if term[t] else _reference_potential(take(after, t)) for t in range(t_end)])
    np.testing.assert_allclose(r_shaped[:t_end] - r_plain[:t_end], g * phi_next - phi, atol=2e-5)
    assert np.abs(g * phi_next - phi).max() > 0.01  # the shaping did something
    # the discounted shaping telescopes: sum_t g^t F_t = g^T phi(s_T) - phi(s_0)
    disc = g ** np.arange(t_end)
    lhs = float(np.sum(disc * (r_shaped[:t_end] - r_plain[:t_end])))
    assert lhs == pytest.approx(g ** t_end * phi_next[-1] - phi[0], abs=1e-4)


def test_diagnostics_reach_the_episode_statistics():
    env = envs.make("sar")
    assert env.episode_metrics == ("detected_fraction", "reached_fraction", "collisions", "obstacle_hits",
                                   "task_return")
    wrapped = EpisodeStatsWrapper(AutoResetWrapper(env))
    ws = EpisodeStatsState(env_state=_last_rescue_state(env, 5), team_return=jnp.float32(0.0),
                           length=jnp.int32(5))
    info = jax.jit(wrapped.step)(KEY, ws, jnp.zeros((4, 3)).at[2, 2].set(1.0))[-1]
    assert bool(info["episode_done"])
    for name in env.episode_metrics:
        assert float(info[f"episode_{name}"]) == pytest.approx(float(info[name])), name
    assert float(info["episode_task_return"]) == pytest.approx(0.5 + 1.0 - 0.1)


# ---- long vmapped rollouts: invariants, determinism ----------------------------------------------
def _hostile_actions(env, key):
    """Random, extreme, NaN and infinite actions, mixed per agent."""
    k_mode, k_a, k_big = jax.random.split(key, 3)
    mode = jax.random.randint(k_mode, (env.num_agents, 1), 0, 4)
    if env.continuous:
        a = jax.random.uniform(k_a, (env.num_agents, env.action_dim), minval=-1, maxval=1)
        big = jnp.where(jax.random.bernoulli(k_big, 0.5, a.shape), 1e30, -jnp.inf) * jnp.sign(a)
        return jnp.select([mode == 0, mode == 1, mode == 2], [a, big, jnp.full_like(a, jnp.nan)], a * 1e6)
    ints = jax.random.randint(k_a, (env.num_agents,), -1000, 1000)
    extreme = jnp.where(jax.random.bernoulli(k_big, 0.5, ints.shape), jnp.iinfo(jnp.int32).max,
                        jnp.iinfo(jnp.int32).min)
    return jnp.where(mode[:, 0] == 0, env.sample_actions(k_a), jnp.where(mode[:, 0] == 1, extreme, ints))


@functools.lru_cache(maxsize=None)
def _hostile_rollout(name: str, n_envs: int, steps: int):
    base = envs.make(name)
    env = AutoResetWrapper(base)
    radius, top, a = jnp.asarray(base.radius), jnp.asarray(base.max_speed), base.arena

    def checks(obs, state, reward, gs):
        speed = jnp.linalg.norm(state.vel, axis=-1)
        wall = jnp.max(jnp.abs(state.pos) - (a - radius)[:, None])
        d_obs = jnp.linalg.norm(state.pos[:, None] - state.obstacle_pos[None], axis=-1) - state.obstacle_radius
        d_vic = jnp.linalg.norm(state.victim_pos[:, None] - state.obstacle_pos[None], axis=-1) - state.obstacle_radius
        finite = jnp.all(jnp.isfinite(obs)) & jnp.all(jnp.isfinite(reward)) & jnp.all(jnp.isfinite(gs))
        return dict(finite=finite, speed_excess=jnp.max(speed - top), wall_excess=wall,
                    obstacle_clearance=jnp.min(d_obs), victim_clearance=jnp.min(d_vic), reward=reward[0])

    def one(key):
        obs, state = env.reset(key)

        def body(carry, k):
            obs, state = carry
            k_a, k_s = jax.random.split(k)
            obs, state, reward, *_ = env.step(k_s, state, _hostile_actions(base, k_a))
            return (obs, state), checks(obs, state, reward, env.global_state(state))

        (_, last), out = jax.lax.scan(body, (obs, state), jax.random.split(key, steps))
        return out, last

    return jax.jit(jax.vmap(one))


@pytest.mark.parametrize("name,n_envs,steps", [("sar", 16, 300), ("sar_discrete", 16, 300), ("sar_swarm", 4, 120)])
def test_hostile_rollouts_keep_every_invariant(name, n_envs, steps):
    run = _hostile_rollout(name, n_envs, steps)
    keys = jax.random.split(jax.random.PRNGKey(7), n_envs)
    out, last = jax.device_get(run(keys))
    assert out["finite"].all(), "NaN/Inf in observations, rewards or global state"
    assert out["speed_excess"].max() <= 1e-5, "a UAV exceeded its role's max speed"
    assert out["wall_excess"].max() <= 1e-5, "a UAV left the arena"
    if envs.make(name).n_obstacles:
        assert out["obstacle_clearance"].min() >= 0.0, "a UAV rests inside an obstacle"
        assert out["victim_clearance"].min() > 0.0, "a victim lies inside an obstacle"
    assert np.all(np.abs(out["reward"]) < 100)
    if name != "sar_swarm":
        # identical keys give identical episodes; other keys give other ones
        again, last2 = jax.device_get(run(keys))
        jax.tree.map(np.testing.assert_array_equal, (out, last), (again, last2))
        other, _ = jax.device_get(run(jax.random.split(jax.random.PRNGKey(8), n_envs)))
        assert not np.array_equal(out["reward"], other["reward"])


def test_reset_layouts_are_valid_and_varied():
    env = envs.make("sar")
    states = jax.jit(jax.vmap(lambda k: env.reset(k)[1]))(jax.random.split(KEY, 256))
    c, r = np.asarray(states.obstacle_pos), np.asarray(states.obstacle_radius)
    assert (r >= 0.15).all() and (r <= 0.25).all()
    # obstacles apart and inside the arena (by more than a UAV radius)
    gap = np.linalg.norm(c[:, 0] - c[:, 1], axis=-1) - r.sum(1)
    assert gap.min() > 0.1 and (np.abs(c) + r[..., None]).max() < 1.0 - 0.05
    v = np.asarray(states.victim_pos)
    assert (np.abs(v) <= 1.0).all()
    assert (np.linalg.norm(v[:, :, None] - c[:, None], axis=-1) > r[:, None]).all()
    # victims are uniform-ish over the arena: every quadrant used
    assert len({(x > 0, y > 0) for x, y in v.reshape(-1, 2)}) == 4
    # UAVs start in the +-0.1 box around the base, unless moved out of an obstacle covering it
    p = np.asarray(states.pos)
    assert (np.linalg.norm(p[:, :, None] - c[:, None], axis=-1) >= r[:, None, :]).all()
    in_box = (np.abs(p + 0.9) <= 0.1 + 1e-6).all(-1)
    assert in_box.mean() > 0.9
    assert (np.asarray(states.vel) == 0).all() and not np.asarray(states.rescued).any()


# ---- the scripted policy beats random ------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _compare(name: str, n_envs: int):
    env = envs.make(name)
    scripted = scripted_policy(env)

    def episode(key, policy):
        obs, state = env.reset(key)

        def body(carry, k):
            obs, state, done = carry
            k_a, k_s = jax.random.split(k)
            obs, state, reward, term, trunc, info = env.step(k_s, state, policy(k_a, obs))
            # the unwrapped env keeps stepping after the end; only the episode's rewards count
            return (obs, state, done | term[0] | trunc[0]), (jnp.where(done, 0.0, reward[0]), info["normalized_return"])

        init = (obs, state, jnp.array(False))
        (_, last, _), (rew, metric) = jax.lax.scan(body, init, jax.random.split(key, env.max_steps))
        return jnp.mean(last.rescued.astype(jnp.float32)), metric[-1], jnp.sum(rew)

    random = lambda k, obs: env.sample_actions(k)  # noqa: E731
    both = lambda k: (episode(k, scripted), episode(k, random))  # noqa: E731
    return jax.jit(jax.vmap(both))(jax.random.split(jax.random.PRNGKey(3), n_envs))


@pytest.mark.parametrize("name", ["sar", "sar_discrete"])
def test_scripted_policy_rescues_more_than_random(name):
    (s_rescued, s_metric, s_return), (r_rescued, r_metric, r_return) = jax.device_get(_compare(name, 8))
    np.testing.assert_array_equal(s_metric, s_rescued)  # the metric read at the end = rescued fraction
    np.testing.assert_array_equal(r_metric, r_rescued)
    assert s_rescued.mean() >= 0.5, s_rescued
    assert s_rescued.mean() > r_rescued.mean() + 0.3, (s_rescued, r_rescued)
    assert s_return.mean() > r_return.mean()


def test_draw_shows_roles_and_victim_states():
    from envs.sar.draw import RESCUER_COLOR, SCOUT_COLOR, VICTIM_COLORS

    env = envs.make("sar")
    frame = render_frame(env, _hand_state(env), size_px=200).astype(float)

    def has(rgb):
        return bool(np.any(np.all(np.abs(frame - np.array(rgb) * 255) < 30, axis=-1)))

    assert has(SCOUT_COLOR) and has(RESCUER_COLOR) and has(VICTIM_COLORS[1]) and has(VICTIM_COLORS[2])
