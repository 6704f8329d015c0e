"""Environment fuzzing: hypothesis-chosen keys and adversarial actions over long vmapped rollouts.

Every environment in ``envs.registered()`` (and both action types where ``continuous`` is a
keyword) is rolled out for about 2.5 episodes in 8 parallel copies under ``AutoResetWrapper``,
with actions mixing in-range values, NaN, +-inf, huge and subnormal floats, or out-of-range ints.
The rollout is compiled once per env: every hypothesis example has the same shapes.

What must hold (envs/core.py, the env modules, docs/SAR.md "The task", invariants):

- all observations, rewards, global states and float info entries finite; flags bool and shared
  by the team; observation padding zero; ``obs == observe(state)`` (to rounding);
- no episode outlives ``max_steps``, and truncation happens exactly there (unless terminated);
- ``check_actions`` semantics: a rollout on raw adversarial actions is bitwise the rollout on the
  same actions sanitised by hand (continuous: non-finite -> 0, then clip to the bounds;
  discrete: clip each agent's index to its range);
- per task: MPE episodes last ``max_steps`` and are never terminated, rewards <= 0; SAR speeds,
  walls, obstacles, persistent victim flags, the normalized return, termination and the team
  reward rebuilt from the state changes the global state shows;
- wrong shapes and dtypes: converted where core.py says so, otherwise a one-line trace-time error
  naming the expected shape.

test_env_api.py / test_sar.py cover the clean-input API and a scripted hostile rollout; this file
adds the adversarial, hypothesis-driven side for every registered env.
"""
from __future__ import annotations

import functools
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import envs
from envs.mpe.reference import SimpleReference
from envs.mpe.spread import SimpleSpread
from envs.registry import valid_kwargs
from envs.sar import SearchAndRescue
from envs.wrappers import AutoResetWrapper

# long rollouts: their time is spent running, not compiling (tests/conftest.py)
pytestmark = pytest.mark.optimized

B = 8  # parallel environments per rollout
# variants whose rollout compiles and runs in a few seconds (about 4 s for MPE, 9 s for SAR, CPU
# time); the rest run under `make test-slow`: sar_swarm (sar's code at swarm size), the
# StarCraft-like maps (20 s each; their rules, masks and illegal actions are in test_smac_rules.py)
# and any env not listed, e.g. the brax MA-MuJoCo tasks (minutes of compile each)
FAST = {"spread-cont", "spread-disc", "reference-cont", "reference-disc", "sar", "sar_discrete",
        "spread-cont-v2", "reference-disc-v2"}
# fast envs whose episodes are cut to SLOW_MAX_STEPS too (a StarCraft-like step costs 4 combat
# sub-steps; 2.5 episodes of 40 steps still end and auto-reset every copy twice)
SHORT = {"terran_5v5"}
# hypothesis examples per env (each runs two rollouts), sized for a few seconds after the compile
EXAMPLES = {"sar_swarm": 3, "protoss_5v5": 2, "terran_5v5": 2}
DEFAULT_EXAMPLES, SLOW_EXAMPLES = 10, 3
# the slow envs' episodes (1000 brax steps for MA-MuJoCo) are cut to this many steps where the env
# takes ``max_steps``, so that 2.5 episodes, resets included, stay affordable
SLOW_MAX_STEPS = 40

F32 = np.finfo(np.float32)
# adversarial floats: non-finite, huge, float32 extremes, subnormals, signed zero
FLOAT_SPECIALS = (np.nan, np.inf, -np.inf, 1e30, -1e30, 3e38, -3e38, float(F32.max), -float(F32.max),
                  1e-45, -1e-45, 1e-40, 0.0, -0.0)
# adversarial ints (int32 is the documented dtype); PAST_END stands for "agent's n_actions"
PAST_END = "past_end"
INT_SPECIALS = (-1, -2 ** 31, 2 ** 31 - 1, 10 ** 6, -10 ** 6, 2 ** 30, PAST_END)


# ---- which environments ------------------------------------------------------------------------
def _variants():
    params = []
    for name in envs.registered():
        try:
            kwargs = valid_kwargs(name)  # imports the env's module
        except ImportError as e:
            params.append(pytest.param((name, None), id=name, marks=pytest.mark.skip(
                reason=f"{name}: optional dependency not installed ({e})")))
            continue
        flavours = (True, False) if "continuous" in kwargs else (None,)
        versions = (None, "v2") if "version" in kwargs else (None,)   # MPE: the default v3, and v2
        for version in versions:
            for c in flavours:
                tag = name if c is None else f"{name}-{'cont' if c else 'disc'}"
                tag += f"-{version}" if version else ""
                marks = () if tag in FAST else (pytest.mark.slow,)
                params.append(pytest.param((name, c, version), id=tag, marks=marks))
    return params


class Case(NamedTuple):
    env: Any  # the bare env
    steps: int  # T
    rollout: Any  # jitted (keys [B, 2], actions [T, B, *action_shape]) -> (outputs, last state)
    examples: int


@functools.lru_cache(maxsize=None)
def _case(name: str, continuous: Optional[bool], version: Optional[str] = None) -> Case:
    kwargs = {} if continuous is None else {"continuous": continuous}
    if version is not None:
        kwargs["version"] = version
    fast = name in {tag.split("-")[0] for tag in FAST}
    if (not fast or name in SHORT) and "max_steps" in valid_kwargs(name):
        kwargs["max_steps"] = SLOW_MAX_STEPS
    try:
        env = envs.make(name, **kwargs)
    except ImportError as e:
        pytest.skip(f"{name}: optional dependency not installed ({e})")
    # 2.5 episodes: every copy ends (and auto-resets) at least twice
    steps = 2 * env.max_steps + max(env.max_steps // 2, 3)
    examples = EXAMPLES.get(name, DEFAULT_EXAMPLES if fast else SLOW_EXAMPLES)
    return Case(env, steps, _rollout(env), examples)


@pytest.fixture(scope="module", params=_variants())
def case(request) -> Case:
    return _case(*request.param)


def _action_shape(env):
    return (env.num_agents, env.action_dim) if env.continuous else (env.num_agents,)


# ---- the rollout -----------------------------------------------------------------------------------
def _rollout(env):
    """``jax.vmap(env.reset)`` then a scan of ``jax.vmap(wrapped.step)`` over the given actions.

    Returns per-step outputs ``[T, B, ...]``: the raw rewards and flags, the episode length
    reached by the step, the global state before the step (``gs_prev``) and after it, before any
    reset (``final_gs``), float info entries, a fingerprint of the observations, and in-graph
    verdicts (finiteness, padding, ``obs == observe(state)``) so that large observations never
    leave the device."""
    wrapped = AutoResetWrapper(env)
    mask = jnp.asarray(env.obs_mask)
    weights = jnp.arange(1, env.num_agents + 1, dtype=jnp.float32)  # tells agents apart in the sum
    v_step, v_observe, v_gs = (jax.vmap(f) for f in (wrapped.step, wrapped.observe, wrapped.global_state))

    def fingerprint(obs):
        return jnp.einsum("bno,n->bo", obs, weights)

    def run(keys, actions):
        split = jax.vmap(jax.random.split)(keys)  # [B, 2, 2]
        obs0, state = jax.vmap(wrapped.reset)(split[:, 0])
        step_keys = jax.vmap(lambda k: jax.random.split(k, actions.shape[0]))(split[:, 1])  # [B, T, 2]

        def body(carry, xs):
            state, length = carry
            k, a = xs
            gs_prev = v_gs(state)
            obs, nstate, reward, term, trunc, info = v_step(k, state, a)
            length = length + 1
            done = jnp.any(term | trunc, axis=1)
            final_obs, final_gs = info["final_obs"], info["final_global_state"]
            scalars = {key: info[key] for key in sorted(info)  # sorted: the order of the verdicts below
                       if key not in ("final_obs", "final_global_state")
                       and jnp.issubdtype(info[key].dtype, jnp.floating)}
            gs = v_gs(nstate)
            floats = [obs, final_obs, final_gs, gs, reward] + list(scalars.values())
            out = dict(
                finite=jnp.stack([jnp.all(jnp.isfinite(x.reshape(B, -1)), axis=1) for x in floats], 1),
                padding_zero=jnp.all(jnp.where(mask, True, (obs == 0) & (final_obs == 0)), axis=(1, 2)),
                # a few ulp: XLA may recompute an expression in two fusions, one with FMA contraction
                obs_is_observe=jnp.all(jnp.abs(obs - v_observe(nstate)) <= 1e-6 * (1 + jnp.abs(obs)), axis=(1, 2)),
                reward=reward, term=term, trunc=trunc, length=length,
                gs_prev=gs_prev, final_gs=final_gs, obs_fp=fingerprint(obs), final_obs_fp=fingerprint(final_obs),
                info=scalars)
            return (nstate, jnp.where(done, 0, length)), out

        (last, _), out = jax.lax.scan(body, (state, jnp.zeros((B,), jnp.int32)),
                                      (jnp.swapaxes(step_keys, 0, 1), actions))
        out["obs0_fp"] = fingerprint(obs0)
        return out, last

    return jax.jit(run)


# ---- inputs --------------------------------------------------------------------------------------
def _specials(env) -> np.ndarray:
    """``[K, *action_shape]`` the adversarial values, per agent where they depend on it."""
    shape = _action_shape(env)
    if env.continuous:
        lo, hi = float(env.action_low), float(env.action_high)
        vals = FLOAT_SPECIALS + (lo, hi, lo - 1.0, hi + 1.0, np.nextafter(np.float32(hi), np.float32(np.inf)))
        return np.stack([np.full(shape, v, np.float32) for v in vals])
    n_actions = np.asarray(env.action_dims)
    return np.stack([n_actions if v == PAST_END else np.full(shape, v) for v in INT_SPECIALS]).astype(np.int32)


@st.composite
def fuzz_inputs(draw, env, steps):
    """(keys [B, 2] uint32, actions [T, B, *action_shape]) in the env's documented dtype.

    In-range uniform actions from a drawn seed, overwritten by specials in two ways: densely
    (all specials, or a drawn subset, at a drawn rate of 2%, 30% or every entry) and sparsely
    (a hypothesis array of special codes, which shrinks to the few entries that matter)."""
    keys = draw(hnp.arrays(np.uint32, (B, 2)))
    shape = (steps, B) + _action_shape(env)
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    if env.continuous:
        base = rng.uniform(env.action_low, env.action_high, shape).astype(np.float32)
    else:
        base = rng.integers(0, np.asarray(env.action_dims), shape).astype(np.int32)
    specials = _specials(env)
    k = specials.shape[0]
    rate = draw(st.sampled_from([0.02, 0.3, 1.0]))
    every = list(range(1, k + 1))  # first, so that hypothesis shrinks towards the full palette
    palette = np.asarray(draw(st.one_of(st.just(every), st.lists(st.sampled_from(every), min_size=1, unique=True))))
    code = np.where(rng.random(shape) < rate, rng.choice(palette, shape), 0)
    sparse = draw(hnp.arrays(np.int8, shape, elements=st.integers(0, k), fill=st.just(0)))
    code = np.where(sparse > 0, sparse, code)
    actions = base
    for j, value in enumerate(specials, start=1):  # value [*action_shape] broadcasts over [T, B]
        actions = np.where(code == j, value, actions)
    return keys, actions


def _sanitise(env, actions: np.ndarray) -> np.ndarray:
    """What core.py's check_actions documents it does, written in numpy."""
    if env.continuous:
        a = np.where(np.isfinite(actions), actions, np.float32(0.0))
        return np.clip(a, np.float32(env.action_low), np.float32(env.action_high)).astype(np.float32)
    return np.clip(actions, 0, np.asarray(env.action_dims) - 1).astype(np.int32)


# ---- what must hold ------------------------------------------------------------------------------
def _check_generic(env, out, steps):
    labels = ["obs", "final_obs", "final_global_state", "global_state", "reward"] + sorted(out["info"])
    bad = [lab for lab, ok in zip(labels, out["finite"].all(axis=(0, 1))) if not ok]
    assert not bad, f"{env.name}: NaN/inf in {', '.join(bad)}"
    assert out["padding_zero"].all(), f"{env.name}: non-zero observation padding"
    assert out["obs_is_observe"].all(), f"{env.name}: returned obs differs from observe(state) by more than rounding"
    n = env.num_agents
    assert out["reward"].shape == (steps, B, n) and out["reward"].dtype == np.float32
    assert out["term"].dtype == np.bool_ and out["trunc"].dtype == np.bool_
    assert out["term"].shape == out["trunc"].shape == (steps, B, n)
    for flag in ("term", "trunc"):  # team tasks: one flag for all agents
        assert (out[flag] == out[flag][..., :1]).all(), f"{env.name}: agents disagree on {flag}"
    term, trunc, length = out["term"][..., 0], out["trunc"][..., 0], out["length"]
    assert length.max() <= env.max_steps, f"{env.name}: an episode outlived max_steps"
    assert (length[trunc] == env.max_steps).all(), f"{env.name}: truncated before max_steps"
    assert (term | trunc)[length == env.max_steps].all(), f"{env.name}: max_steps reached without an end"
    assert ((term | trunc).sum(axis=0) >= 2).all(), "rollout too short to see two resets"


def _check_mpe(env, out):
    trunc = out["trunc"][..., 0]
    assert not out["term"].any(), f"{env.name}: MPE episodes are never terminated"
    np.testing.assert_array_equal(trunc, out["length"] == env.max_steps)
    assert (out["reward"] <= 0).all(), f"{env.name}: distance rewards are never positive"


def _sar_parts(env, gs):
    """The team global state's documented layout (envs/sar/env.py), as named arrays."""
    n, v, g2, o = env.num_agents, env.n_victims, env.coverage_grid ** 2, env.n_obstacles
    lead = gs.shape[:-1]
    cuts = np.cumsum([2 * n, 2 * n, 1, 5 * v, g2, 3 * o])
    assert cuts[-1] == gs.shape[-1] == env.global_state_dim
    pos, vel, time, vic, cov, obst, _ = np.split(gs, cuts, axis=-1)
    vic, obst = vic.reshape(lead + (v, 5)), obst.reshape(lead + (o, 3))
    return dict(pos=pos.reshape(lead + (n, 2)), vel=vel.reshape(lead + (n, 2)), time=time[..., 0],
                victim_pos=vic[..., :2], detected=vic[..., 2], rescued=vic[..., 3], progress=vic[..., 4],
                coverage=cov, obstacle_pos=obst[..., :2], obstacle_radius=obst[..., 2])


def _check_sar(env, out):
    assert env.global_state_kind == "team"
    now, before = _sar_parts(env, out["final_gs"]), _sar_parts(env, out["gs_prev"])
    term, trunc, length = out["term"][..., 0], out["trunc"][..., 0], out["length"]
    # UAV kinematics (the state that each step produced, also on the steps that ended episodes)
    speed = np.linalg.norm(now["vel"].astype(np.float64), axis=-1)
    assert (speed <= env.max_speed + 1e-6).all(), f"{env.name}: a UAV exceeded its role's max speed"
    lim = np.float32(env.arena) - env.radius
    assert (np.abs(now["pos"]) <= lim[:, None]).all(), f"{env.name}: a UAV left the arena"
    gap = np.linalg.norm(now["pos"][..., :, None, :].astype(np.float64) - now["obstacle_pos"][..., None, :, :], axis=-1)
    assert (gap >= now["obstacle_radius"][..., None, :]).all(), f"{env.name}: a UAV ended a step inside an obstacle"
    # the layout never moves within a step
    for key in ("victim_pos", "obstacle_pos", "obstacle_radius"):
        np.testing.assert_array_equal(now[key], before[key], err_msg=f"{env.name}: {key} moved")
    # victim flags are 0/1, persistent, rescued implies detected; progress below rescue_steps
    for key in ("detected", "rescued"):
        assert np.isin(now[key], (0.0, 1.0)).all()
        assert (now[key] >= before[key]).all(), f"{env.name}: a victim lost its {key} flag within an episode"
    assert (now["rescued"] <= now["detected"]).all(), f"{env.name}: rescued an undetected victim"
    ticks = now["progress"] * env.rescue_steps
    assert (ticks >= 0).all() and (ticks < env.rescue_steps).all() and np.allclose(ticks, np.round(ticks), atol=1e-5)
    assert ((now["coverage"] >= before["coverage"]) & (now["coverage"] <= 1)).all()
    np.testing.assert_allclose(now["time"], 1.0 - length / env.max_steps, atol=1e-6)
    # metric and episode ends
    ratio = now["rescued"].mean(axis=-1)
    np.testing.assert_allclose(out["info"]["normalized_return"], ratio, atol=1e-6)
    np.testing.assert_array_equal(term, ratio == 1.0)
    np.testing.assert_array_equal(trunc, (length == env.max_steps) & ~term)
    # a step that ended an episode hands over a fresh one
    fresh = _sar_parts(env, out["gs_prev"][1:][(term | trunc)[:-1]])
    assert (fresh["rescued"] == 0).all() and (fresh["progress"] == 0).all() and (fresh["time"] == 1).all()
    # team reward rebuilt from what changed: rescues, detections, overlaps; the rest must be a
    # whole number (0..N) of obstacle penalties
    reward = out["reward"]
    assert (reward == reward[..., :1]).all(), f"{env.name}: team reward differs between agents"
    d_res = (now["rescued"] - before["rescued"]).sum(-1)
    d_det = (now["detected"] - before["detected"]).sum(-1)
    pos = now["pos"]
    dist = np.sqrt(np.sum(np.square(pos[..., :, None, :] - pos[..., None, :, :]), axis=-1))
    overlap = dist < env.radius[:, None] + env.radius[None, :]
    pairs = np.triu(overlap, k=1).sum(axis=(-1, -2))
    explained = env.rescue_reward * d_res + env.detect_reward * d_det - env.collision_penalty * pairs
    if env.obstacle_penalty > 0:
        k = (explained - reward[..., 0]) / env.obstacle_penalty
        assert np.allclose(k, np.round(k), atol=1e-3), f"{env.name}: reward not explained by the state changes"
        assert (np.round(k) >= 0).all() and (np.round(k) <= env.num_agents).all()
    else:
        np.testing.assert_allclose(reward[..., 0], explained, atol=1e-5)


def _check(env, out, steps):
    _check_generic(env, out, steps)
    if isinstance(env, (SimpleSpread, SimpleReference)):
        _check_mpe(env, out)
    if isinstance(env, SearchAndRescue):
        _check_sar(env, out)


def _assert_same(a, b, what):
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y, err_msg=f"{what}: {jax.tree_util.keystr(path)} differs")


# ---- the fuzz test -------------------------------------------------------------------------------
def test_adversarial_rollouts_keep_every_invariant(case):
    env, steps = case.env, case.steps

    @settings(max_examples=case.examples, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(fuzz_inputs(env, steps))
    def fuzz(inputs):
        keys, actions = inputs
        out, last = jax.device_get(case.rollout(keys, actions))
        _check(env, out, steps)
        # documented action handling: the raw rollout is bitwise the hand-sanitised one
        clean, clean_last = jax.device_get(case.rollout(keys, _sanitise(env, actions)))
        _assert_same((out, last), (clean, clean_last), f"{env.name}: raw vs sanitised actions")

    fuzz()


def _fixed_inputs(env, steps, seed):
    """A dense adversarial input without hypothesis (every special at a 30% rate)."""
    rng = np.random.default_rng(seed)
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(seed), B))
    shape = (steps, B) + _action_shape(env)
    specials = _specials(env)
    if env.continuous:
        actions = rng.uniform(env.action_low, env.action_high, shape).astype(np.float32)
    else:
        actions = rng.integers(0, np.asarray(env.action_dims), shape).astype(np.int32)
    code = np.where(rng.random(shape) < 0.3, rng.integers(1, len(specials) + 1, shape), 0)
    for j, value in enumerate(specials, start=1):
        actions = np.where(code == j, value, actions)
    return keys, actions


def test_same_keys_and_actions_give_bitwise_the_same_rollout(case):
    env, steps = case.env, case.steps
    keys, actions = _fixed_inputs(env, steps, seed=3)
    first = jax.device_get(case.rollout(keys, actions))
    again = jax.device_get(case.rollout(keys, actions.copy()))
    _assert_same(first, again, f"{env.name}: rerun")
    # ... and the keys matter (so the comparison above could fail)
    other = jax.device_get(case.rollout(keys ^ np.uint32(1), actions))
    assert not np.array_equal(first[0]["obs0_fp"], other[0]["obs0_fp"])


# ---- dtypes and shapes ---------------------------------------------------------------------------
KEY = jax.random.PRNGKey(0)
# jnp.asarray turns these into the 32-bit type (same compiled step as the reference)
WIDE = {True: ("float64", "list"), False: ("int64", "list")}
# narrower types check_actions keeps (core.py accepts floats / integers of any width)
NARROW = {True: ("float16", "bfloat16"), False: ("int16", "int8", "uint8")}
# rejected with a TypeError (core.py: continuous needs floats, discrete integers)
REJECTED = {True: ("int32", "bool", "complex64"), False: ("float32", "float64", "bool")}


def _cast(actions: np.ndarray, dtype: str):
    return actions.tolist() if dtype == "list" else np.asarray(actions).astype(jnp.dtype(dtype))


def _abstract_state(env):
    return jax.eval_shape(env.reset, KEY)[1]


def _out_types(env, actions):
    """dtypes and shapes of one traced step (no compile, no run)."""
    out = jax.eval_shape(env.step, KEY, _abstract_state(env), actions)
    return [(x.shape, x.dtype) for x in jax.tree.leaves(out)]


def test_other_widths_are_converted_to_the_same_actions(case):
    env = case.env
    rng = np.random.default_rng(0)
    shape = _action_shape(env)
    if env.continuous:
        # values every accepted float type holds exactly, out-of-range and non-finite ones included
        lo, hi = env.action_low, env.action_high
        values = np.array([lo, hi, 0.0, 0.25, 0.5, 0.5 * (lo + hi), 1000.0, -1000.0, np.nan, np.inf, -np.inf])
        reference = rng.choice(values, shape).astype(np.float32)
    else:  # non-negative, so that uint8 holds them too; 100 is out of range for every agent
        reference = np.where(rng.random(shape) < 0.3, 100, rng.integers(0, np.asarray(env.action_dims), shape))
        reference = reference.astype(np.int32)
    expected = np.asarray(env.check_actions(reference))
    for dtype in WIDE[env.continuous] + NARROW[env.continuous]:
        got = env.check_actions(_cast(reference, dtype))
        if dtype in WIDE[env.continuous]:  # the very array the reference gives: the same step follows
            assert got.dtype == expected.dtype, f"{env.name}: {dtype} became {got.dtype}"
        np.testing.assert_array_equal(np.asarray(got).astype(expected.dtype), expected, err_msg=f"{env.name}: {dtype}")


# check_actions returns float32 / int32 whatever the input width: brax computes
# metrics["reward_ctrl"] in the action's dtype, so a float16 action reaching brax would turn that
# state leaf into float16 and a scan over steps would refuse the changed carry type (the MA-MuJoCo
# tasks failed this test until check_actions cast to 32 bits)


def test_narrow_actions_leave_every_output_type_unchanged(case):
    """The state must keep its types whatever the action width, or the env cannot be scanned."""
    env = case.env
    zeros = np.zeros(_action_shape(env), np.float32 if env.continuous else np.int32)
    types = _out_types(env, zeros)
    for dtype in NARROW[env.continuous]:
        assert _out_types(env, _cast(zeros, dtype)) == types, f"{env.name}: {dtype} actions change an output type"


def _trace_step(env, actions):
    """Trace ``env.step`` (no compile, no run): shape/dtype errors must surface here."""
    return jax.eval_shape(env.step, KEY, _abstract_state(env), actions)


def _assert_one_line_naming(err, *needles):
    msg = str(err.value)
    assert "\n" not in msg, f"multi-line error: {msg!r}"
    for needle in needles:
        assert needle in msg, f"{needle!r} missing from {msg!r}"


def test_wrong_dtypes_fail_at_trace_time_naming_the_expected_shape(case):
    env = case.env
    shape = _action_shape(env)
    good = np.zeros(shape, np.float32 if env.continuous else np.int32)
    for dtype in REJECTED[env.continuous]:
        with pytest.raises(TypeError) as err:
            _trace_step(env, good.astype(dtype))
        got = str(jax.dtypes.canonicalize_dtype(dtype))  # float64 arrives as float32
        _assert_one_line_naming(err, str(shape), got, "floats" if env.continuous else "integers")


def test_wrong_shapes_fail_at_trace_time_naming_the_expected_shape(case):
    env, n = case.env, case.env.num_agents
    shape = _action_shape(env)
    wrong = [(n + 1,) + shape[1:], (n - 1,) + shape[1:], (), (B,) + shape, shape + (1,)]
    if env.continuous:
        wrong += [(n, env.action_dim + 1), (n, env.action_dim - 1), (n,)]
    dtype = np.float32 if env.continuous else np.int32
    for bad in wrong:
        with pytest.raises(ValueError) as err:
            _trace_step(env, np.zeros(bad, dtype))
        _assert_one_line_naming(err, str(shape), str(bad))
    # the same error through auto-reset, vmap and scan: the whole rollout refuses to trace
    steps = case.steps
    keys = jax.ShapeDtypeStruct((B, 2), jnp.uint32)
    with pytest.raises(ValueError) as err:
        jax.eval_shape(case.rollout, keys, jax.ShapeDtypeStruct((steps, B) + wrong[0], dtype))
    _assert_one_line_naming(err, str(shape), str(wrong[0]))


# ---- wide host inputs: cleaned in their own dtype, then converted --------------------------------
# jnp.asarray alone would wrap or overflow these (uint32 2**32-1 -> -1, int64 2**32+2 -> 2, float64
# 1e39 -> inf -> 0); check_actions clips numpy inputs wider than 32 bits before converting, so they
# obey the documented "clipped to the agent's valid range" / "clipped to [action_low, action_high]".
WIDE_INTS = (("uint32", 2 ** 32 - 1), ("uint32", 2 ** 31), ("int64", 2 ** 32 + 2), ("int64", -2 ** 32 + 1))
WIDE_FLOATS = (1e39, -1e39, 1e300)


def test_wide_number_types_are_clipped_like_narrow_ones(case):
    env = case.env
    if env.continuous:
        for value in WIDE_FLOATS:
            got = np.asarray(env.check_actions(np.full(_action_shape(env), value, np.float64)))
            bound = env.action_high if value > 0 else env.action_low
            np.testing.assert_array_equal(got, np.float32(bound), err_msg=f"float64 {value}")
    else:
        top = np.asarray(env.action_dims) - 1
        for dtype, value in WIDE_INTS:
            got = np.asarray(env.check_actions(np.full((env.num_agents,), value, dtype)))
            np.testing.assert_array_equal(got, 0 if value < 0 else top, err_msg=f"{dtype} {value}")
