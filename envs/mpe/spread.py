"""Cooperative navigation in JAX: mpe2's ``simple_spread_v3`` (``version="v3"``, the default) or
PettingZoo 1.22's ``simple_spread_v2`` (``version="v2"``, what HARL and the paper ran), each
step-for-step equal to its original.

N agents (radius 0.15, colliding, silent) and N landmarks (non-colliding, fixed). Reward of agent
i after each step::

    global = -sum_landmarks min_agents |p_agent - p_landmark|
    local_i = -#{j != i : |p_i - p_j| < 0.3}        (v2: j = i counts too, see below)
    r_i = (1 - local_ratio) * global + local_ratio * local_i

v2 differs from v3 in three places, and nowhere else: (1) its collision count loops over all
agents *including i itself*, which is always within 0.3 of itself, so every agent pays one
collision every step (-local_ratio per agent per step: -37.5 team return over a 25-step episode of
3 agents); (2) it integrates velocity first and moves with the new one (``envs.mpe.core``);
(3) its continuous actions push the other way (``u = 5 * (a[1] - a[2], a[3] - a[4])``).

Observation of agent i (size 4 + 2N + 4(N-1), 18 for N=3)::

    [vel_i, pos_i, landmark_j - pos_i (j=0..N-1), pos_k - pos_i (k != i), c_k (k != i)]

where ``c_k`` is the (always zero, agents are silent) 2-dim communication state mpe2 still
includes. Actions: Discrete(5) ``[no_op, left, right, down, up]`` or Box(0,1)^5 read as
``u = 5 * (a[2] - a[1], a[4] - a[3])`` (v2: the opposite signs). Episodes last exactly
``max_steps`` steps and end truncated, never terminated (both versions).
"""
from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import MultiAgentEnv
from envs.mpe import core

AGENT_SIZE = 0.15
LANDMARK_SIZE = 0.05  # mpe2's Entity default; only used for rendering
DIM_C = 2


@struct.dataclass
class SpreadState:
    #: ``[2N, 2]`` positions, agents then landmarks
    p_pos: jax.Array
    #: ``[2N, 2]`` velocities (landmark rows stay zero)
    p_vel: jax.Array
    #: ``[N, 2]`` communication states (zero: spread's agents are silent)
    c: jax.Array
    #: steps taken in this episode
    step: jax.Array


class SimpleSpread(MultiAgentEnv):
    """mpe2 ``simple_spread_v3`` (or PettingZoo 1.22's ``simple_spread_v2`` with
    ``version="v2"``) with ``N = num_agents`` agents and landmarks.

    ``step`` validates actions with ``check_actions``: wrong shape/dtype raise at trace time;
    continuous NaN/inf entries become 0 and everything is clipped to [0, 1] (mpe2 clips too);
    discrete indices are clipped to 0..4 (mpe2 asserts instead)."""

    def __init__(self, num_agents: int = 3, continuous: bool = True, local_ratio: float = 0.5,
                 max_steps: int = 25, version: str = "v3"):
        if not isinstance(num_agents, int) or num_agents < 2:
            raise ValueError(f"spread: num_agents must be an int >= 2; got {num_agents!r}")
        if not 0.0 <= float(local_ratio) <= 1.0:
            raise ValueError(f"spread: local_ratio must lie in [0, 1]; got {local_ratio!r}")
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"spread: max_steps must be a positive int; got {max_steps!r}")
        self.version = core.check_version("spread", version)
        n = num_agents
        self.name = "spread"
        self.num_agents = n
        self.num_landmarks = n
        self.continuous = bool(continuous)
        self.local_ratio = float(local_ratio)
        self.max_steps = max_steps
        self.agent_names = tuple(f"agent_{i}" for i in range(n))
        self.obs_dims = (4 + 2 * n + 4 * (n - 1),) * n
        self.action_dims = (5,) * n
        self.action_low, self.action_high = 0.0, 1.0
        self.spec = core.WorldSpec(
            num_agents=n, num_landmarks=n,
            size=(AGENT_SIZE,) * n + (LANDMARK_SIZE,) * n,
            collide=(True,) * n + (False,) * n,
            movable=(True,) * n + (False,) * n,
            velocity_first=self.version == "v2",
        )
        self._others = core.others_index(n)

    def reset(self, key: jax.Array) -> Tuple[jax.Array, SpreadState]:
        p_pos, p_vel = core.reset_positions(key, self.spec)
        state = SpreadState(p_pos=p_pos, p_vel=p_vel, c=jnp.zeros((self.num_agents, DIM_C), jnp.float32),
                            step=jnp.zeros((), jnp.int32))
        return self.observe(state), state

    def step(self, key: jax.Array, state: SpreadState, actions: jax.Array):
        del key  # the dynamics are deterministic (no motor/communication noise in spread)
        actions = self.check_actions(actions)
        dtype, sens = state.p_pos.dtype, self.spec.sensitivity
        if self.continuous:
            u = core.movement_continuous(actions, sens, dtype, self.version)
        else:
            u = core.movement_discrete(actions, sens, dtype)
        p_pos, p_vel = core.physics_step(self.spec, state.p_pos, state.p_vel, u)
        state = SpreadState(p_pos=p_pos, p_vel=p_vel, c=jnp.zeros_like(state.c), step=state.step + 1)
        reward = self.reward(state).astype(jnp.float32)
        done = jnp.full((self.num_agents,), state.step >= self.max_steps)
        terminated = jnp.zeros((self.num_agents,), bool)
        return self.observe(state), state, reward, terminated, done, {}

    def reward(self, state: SpreadState) -> jax.Array:
        """``[N]`` rewards of the state just reached, in the state's dtype."""
        n = self.num_agents
        agents, landmarks = state.p_pos[:n], state.p_pos[n:]
        global_r = -jnp.sum(jnp.min(core.pairwise_dist(agents, landmarks), axis=0))
        d = core.pairwise_dist(agents, agents)
        hit = d < 2 * AGENT_SIZE
        if self.version == "v3":   # v2 counts each agent's collision with itself (d_ii = 0)
            hit = hit & ~jnp.eye(n, dtype=bool)
        local_r = -jnp.sum(hit, axis=1).astype(d.dtype)
        lr = self.local_ratio
        return global_r * (1.0 - lr) + local_r * lr

    def observe(self, state: SpreadState) -> jax.Array:
        n = self.num_agents
        pos, vel = state.p_pos[:n], state.p_vel[:n]
        rel_landmarks = state.p_pos[None, n:, :] - pos[:, None, :]               # [N, N, 2]
        rel_others = pos[self._others] - pos[:, None, :]                          # [N, N-1, 2]
        comm = state.c[self._others]                                              # [N, N-1, 2]
        return jnp.concatenate([vel, pos, rel_landmarks.reshape(n, -1), rel_others.reshape(n, -1),
                                comm.reshape(n, -1)], axis=1)
