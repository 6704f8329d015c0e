"""Random, scripted and optimal MPE baselines: the policies and the evaluation of their team returns.

``team_returns(env, policy, key, episodes)`` plays fresh episodes of ``policy(key, obs)``;
``SCRIPTED`` holds the scripted policies (``envs.mpe.scripted``: spread's greedy landmark
assignment, reference's talking policy). On continuous reference ``optimal_plan_returns`` /
``reference_optimal_returns`` compute, on the same episodes, the *optimal* force plans:
``privileged`` knows every goal from step 0 (the best team return any policy can reach on those
episodes); ``talking`` learns its goal from the partner's word, as every policy must (the best
expected return of such a policy); ``first_word`` brakes at step 0 and plays the optimal plan from
step 1 on, a return a talking policy that knows the time step can reach.

The table of them on both MPE versions is ``experiments/mpe_baselines.py``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs.mpe import core
from envs.mpe.reference import DIM_C, NUM_AGENTS, NUM_LANDMARKS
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


OPTIMUM_MODES = ("privileged", "talking", "first_word")


def reference_optimal_returns(env, key: jax.Array, episodes: int, mode: str = "privileged", iters: int = 3000,
                              lr: float = 0.1) -> np.ndarray:
    """Per-episode team return of the best force plans on continuous ``reference``, on the episodes
    ``team_returns(env, ., key, episodes)`` plays (the same start states and goals); see
    ``optimal_plan_returns`` for ``mode``, ``iters`` and ``lr``."""
    states = jax.vmap(lambda k: env.reset(jax.random.split(k)[0])[1])(jax.random.split(key, episodes))
    return optimal_plan_returns(env, states, mode, iters, lr)


def optimal_plan_returns(env, states, mode: str = "privileged", iters: int = 3000, lr: float = 0.1) -> np.ndarray:
    """Team return of the best open-loop force plans from each of the batched reference ``states``.

    Reference's agents do not collide and have no speed limit, so positions are affine in the
    forces, and the return ``-sum_t sum_i |partner position - goal landmark|`` is concave in them
    over the box ``|u| <= sensitivity`` of each axis and splits into one term per agent: projected
    Adam (learning rate ``lr`` decayed to 0 by a cosine schedule over ``iters`` steps) on a smoothed
    return (``sqrt(d^2 + 1e-10)``, whose gradient exists at d = 0) climbs to the global optimum, and
    the plan is scored by the environment's own ``step``: each return is that of a feasible plan, at
    most the optimum, and below it by what the optimiser has not converged (on 500 episodes, 3000
    steps against 10,000: at most 0.01 in the mean). ``mode``:

    - ``privileged``: each agent knows its landmark from step 0. The environment is deterministic,
      so no policy, however informed, scores more on an episode.
    - ``talking``: nothing an agent sees at step 0 tells its landmark (its partner's goal, which it
      sees, is drawn independently; the word sent at step 0 arrives at step 1), so its step-0 force
      is one plan for all three landmarks, chosen for their mean return; from step 1 it plays its
      landmark's own optimal plan. The mean over episodes estimates the best expected return of any
      policy that learns its goal from its partner (an upper bound, up to that estimate's CI).
    - ``first_word``: the step-0 force is 0, then the optimal plan: a return a talking policy that
      knows the time step reaches on every episode (the scripted one brakes at step 0 too)."""
    if not env.continuous or env.name != "reference":
        raise ValueError("optimal_plan_returns: needs the continuous reference env")
    if mode not in OPTIMUM_MODES:
        raise ValueError(f"optimal_plan_returns: mode must be one of {OPTIMUM_MODES}; got {mode!r}")
    if iters < 1:
        raise ValueError(f"optimal_plan_returns: iters must be >= 1; got {iters}")
    steps, partner = env.max_steps, jnp.asarray(core.others_index(NUM_AGENTS)[:, 0])
    landmarks = NUM_LANDMARKS if mode == "talking" else 1  # plans per agent, one per landmark it may have

    def play(state, u, exact: bool):  # u: [steps, agents, 2] forces in units of the sensitivity
        def body(s, u_t):
            a = jnp.concatenate([core.force_to_continuous(u_t, env.version),
                                 jnp.zeros((NUM_AGENTS, DIM_C), jnp.float32)], axis=1)
            _, s, r, *_ = env.step(jax.random.PRNGKey(0), s, a)  # reference ignores the key
            d2 = jnp.sum(jnp.square(s.p_pos[partner] - s.p_pos[NUM_AGENTS + s.goal]), axis=-1)
            return s, jnp.sum(r) if exact else -jnp.sum(jnp.sqrt(d2 + 1e-10))

        return jnp.sum(jax.lax.scan(body, state, u)[1])

    def plans(p):  # [landmarks, steps, agents, 2], the step-0 force tied as the mode says
        first, rest = p
        if mode == "privileged":
            return rest
        return rest.at[:, 0].set(first if mode == "talking" else jnp.zeros_like(first))

    def solve(state):
        # agent j's landmark is goal[partner(j)]; the candidates: the true one, or each of the three
        own = state.goal[partner]
        cand = own[None] if mode != "talking" else jnp.repeat(jnp.arange(NUM_LANDMARKS)[:, None], NUM_AGENTS, 1)
        cand_states = jax.vmap(lambda c: state.replace(goal=c[partner]))(cand)

        def objective(p):
            return -jnp.mean(jax.vmap(lambda s, u: play(s, u, exact=False))(cand_states, plans(p)))

        opt = optax.adam(optax.cosine_decay_schedule(lr, iters))

        def it(carry, _):
            p, opt_state = carry
            upd, opt_state = opt.update(jax.grad(objective)(p), opt_state, p)
            return (jax.tree.map(lambda x: jnp.clip(x, -1.0, 1.0), optax.apply_updates(p, upd)), opt_state), None

        p0 = (jnp.zeros((NUM_AGENTS, 2), jnp.float32), jnp.zeros((landmarks, steps, NUM_AGENTS, 2), jnp.float32))
        (p, _), _ = jax.lax.scan(it, (p0, opt.init(p0)), None, iters)
        pick = jnp.argmax(cand == own[None], axis=0)  # [agents]: the candidate that is agent j's true landmark
        u = plans(p)[pick, :, jnp.arange(NUM_AGENTS)]  # [agents, steps, 2]
        return play(state, jnp.swapaxes(u, 0, 1), exact=True)

    return np.asarray(jax.device_get(jax.jit(jax.vmap(solve))(states)), np.float64)
