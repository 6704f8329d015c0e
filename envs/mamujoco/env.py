"""Multi-agent MuJoCo (MA-MuJoCo-style) tasks over brax's single-agent environments.

Each agent drives the actuators of its joints (``partitions.TASKS``). One step scatters the
agents' actions into brax's joint action vector, steps brax once and hands every agent brax's
reward. Observation of agent i, for ``k`` = graph distance (default 1)::

    for d = 0..k, for each joint j at distance d from agent i's joints:  qpos[j], qvel[j]
        (d = 0: the agent's own joints in its action order; d > 0: sorted by joint name;
         with neighbour_velocities=False, joints at d > 0 give qpos[j] only, MaMuJoCo's default)
    torso: the root joints' qpos without the horizontal position (as brax's own observation
           drops it), then the root joints' qvel

Sizes differ per agent (zero-padded to the largest, see ``obs_mask``). ``global_state`` is brax's
full single-agent observation. Every index comes from the MuJoCo model brax loaded
(``jnt_qposadr``, ``jnt_dofadr``, ``actuator_trnid``, joint and body names); none is hard-coded.

Flags: ``terminated`` is brax's ``done`` (the unhealthy-state test of hopper, walker2d, ant,
humanoid; never for halfcheetah); ``truncated`` is step count == ``max_steps`` when not terminated,
the repo-wide convention (an episode that falls on its last step is terminal, so the trainer does
not bootstrap it).

brax is an optional extra: this module imports it only when an environment is built.
"""
from __future__ import annotations

import contextlib
import io
import warnings
from typing import Any, List, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import MultiAgentEnv
from envs.mamujoco.partitions import TASKS, joints_by_distance

BACKENDS = ("generalized", "positional", "spring", "mjx")
INSTALL_HINT = "pip install -e '.[brax]'"


def _import_brax():
    try:
        # mujoco.mjx prints "Failed to import warp ..." on import when the optional NVIDIA Warp
        # backend is absent (it never is on CPU): that line is noise here, so import quietly
        with contextlib.redirect_stdout(io.StringIO()):
            import brax.envs  # noqa: F401  (heavy; only when a task is built)
    except ImportError as e:  # ImportError keeps test_env_fuzz's optional-dependency skip working
        raise ImportError(f"the MA-MuJoCo tasks need brax, which is not installed: {INSTALL_HINT}") from e
    return brax.envs


@struct.dataclass
class MaMuJoCoState:
    #: brax's ``State`` (pipeline state, observation, reward, done, metrics)
    brax: Any
    #: steps taken in this episode
    step: jax.Array


class JointLayout:
    """Static numpy index tables of one MuJoCo model: per joint name its qpos / qvel indices,
    per actuator its joint, and the root (torso) joints."""

    def __init__(self, mj_model):
        import mujoco  # installed with brax

        m = mj_model
        self.joint_names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt))
        self.nq, self.nv = int(m.nq), int(m.nv)
        widths = {int(mujoco.mjtJoint.mjJNT_FREE): (7, 6), int(mujoco.mjtJoint.mjJNT_BALL): (4, 3),
                  int(mujoco.mjtJoint.mjJNT_SLIDE): (1, 1), int(mujoco.mjtJoint.mjJNT_HINGE): (1, 1)}
        self.qpos: dict = {}
        self.qvel: dict = {}
        for j, jn in enumerate(self.joint_names):
            nq, nv = widths[int(m.jnt_type[j])]
            self.qpos[jn] = tuple(range(int(m.jnt_qposadr[j]), int(m.jnt_qposadr[j]) + nq))
            self.qvel[jn] = tuple(range(int(m.jnt_dofadr[j]), int(m.jnt_dofadr[j]) + nv))
        if np.any(m.actuator_trntype != int(mujoco.mjtTrn.mjTRN_JOINT)):
            raise ValueError("mamujoco: every actuator must drive a joint (actuator_trntype == mjTRN_JOINT)")
        #: joint name driven by actuator a, in brax's action order
        self.actuator_joint = tuple(self.joint_names[int(t)] for t in m.actuator_trnid[:, 0])
        # the torso: joints of bodies hanging from the world body, i.e. the robot's root
        root_bodies = {b for b in range(m.nbody) if b > 0 and int(m.body_parentid[b]) == 0}
        self.root_joints = tuple(jn for j, jn in enumerate(self.joint_names) if int(m.jnt_bodyid[j]) in root_bodies)
        # horizontal position of the root: x, y of a free joint; slide joints along a horizontal axis
        drop = set()
        for j, jn in enumerate(self.joint_names):
            if jn not in self.root_joints:
                continue
            if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE):
                drop.update(self.qpos[jn][:2])
            elif int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_SLIDE) and abs(float(m.jnt_axis[j][2])) < 1e-9:
                drop.update(self.qpos[jn])
        self.torso_qpos = tuple(i for jn in self.root_joints for i in self.qpos[jn] if i not in drop)
        self.torso_qvel = tuple(i for jn in self.root_joints for i in self.qvel[jn])


def observation_indices(layout: JointLayout, own: Tuple[str, ...], edges, k: int,
                        neighbour_velocities: bool = True) -> List[int]:
    """Indices into ``concat([qpos, qvel])`` making up one agent's observation (module docstring)."""
    nq = layout.nq
    idx: List[int] = []
    for d, joints in enumerate(joints_by_distance(own, edges, k)):
        for jn in joints:
            idx += list(layout.qpos[jn])
            if d == 0 or neighbour_velocities:
                idx += [nq + i for i in layout.qvel[jn]]
    return idx + list(layout.torso_qpos) + [nq + i for i in layout.torso_qvel]


class MaMuJoCo(MultiAgentEnv):
    """One MA-MuJoCo task (``task`` is a key of ``partitions.TASKS``) on a brax backend."""

    def __init__(self, task: str, k: int = 1, max_steps: int = 1000, backend: str = "generalized",
                 neighbour_velocities: bool = True):
        if task not in TASKS:
            raise ValueError(f"mamujoco: unknown task {task!r}; valid tasks: {', '.join(sorted(TASKS))}")
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise ValueError(f"{task}: k (graph distance of observed joints) must be an int >= 0; got {k!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"{task}: max_steps must be a positive int; got {max_steps!r}")
        if backend not in BACKENDS:
            raise ValueError(f"{task}: backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
        spec = TASKS[task]
        with warnings.catch_warnings():  # brax 0.14 warns on every model load that it is unmaintained
            warnings.filterwarnings("ignore", message="Brax System, piplines and environments", category=UserWarning)
            self._brax = _import_brax().get_environment(spec.brax_env, backend=backend)
        layout = JointLayout(self._brax.sys.mj_model)

        # action scatter: actuator a of brax reads actions[agent_of[a], slot_of[a]]
        owner = {jn: (i, s) for i, part in enumerate(spec.partition) for s, jn in enumerate(part)}
        listed = [jn for part in spec.partition for jn in part]
        driven = list(layout.actuator_joint)
        if sorted(listed) != sorted(driven) or len(set(listed)) != len(listed):
            raise ValueError(f"{task}: the partition must name every actuated joint exactly once; "
                             f"partition {listed}, actuated joints {driven}")
        self._agent_of = np.array([owner[jn][0] for jn in driven], np.int32)
        self._slot_of = np.array([owner[jn][1] for jn in driven], np.int32)

        per_agent = [observation_indices(layout, part, spec.edges, int(k), neighbour_velocities)
                     for part in spec.partition]
        self.name = task
        self.task, self.k, self.backend = task, int(k), backend
        self.neighbour_velocities = bool(neighbour_velocities)
        self.layout, self.spec = layout, spec
        self.num_agents = len(spec.partition)
        self.obs_dims = tuple(len(ix) for ix in per_agent)
        self.action_dims = tuple(len(part) for part in spec.partition)
        self.continuous = True
        self.max_steps = int(max_steps)
        self.action_low, self.action_high = -1.0, 1.0
        self.agent_names = tuple(f"agent_{i}" for i in range(self.num_agents))
        #: ``[N, obs_dim]`` gather table into concat([qpos, qvel]); padding entries read index 0
        self.obs_index = np.zeros((self.num_agents, self.obs_dim), np.int32)
        self._global_state_dim = None
        for i, ix in enumerate(per_agent):
            self.obs_index[i, :len(ix)] = ix

    @property
    def global_state_dim(self) -> int:
        # brax's observation_size runs an eager reset (minutes for humanoid on CPU); the shape of
        # an abstract reset is the same number for the cost of a trace
        if self._global_state_dim is None:
            shape = jax.eval_shape(self._brax.reset, jax.random.PRNGKey(0)).obs.shape
            self._global_state_dim = int(shape[-1])
        return self._global_state_dim

    @property
    def brax_env(self):
        """The wrapped single-agent brax environment."""
        return self._brax

    def joint_action(self, actions: jax.Array) -> jax.Array:
        """``[N, action_dim]`` agent actions -> brax's ``[act_size]`` action vector."""
        return actions[self._agent_of, self._slot_of]

    def reset(self, key: jax.Array) -> Tuple[jax.Array, MaMuJoCoState]:
        state = MaMuJoCoState(brax=self._brax.reset(key), step=jnp.zeros((), jnp.int32))
        return self.observe(state), state

    def step(self, key: jax.Array, state: MaMuJoCoState, actions: jax.Array):
        del key  # brax's dynamics are deterministic
        actions = self.check_actions(actions)
        bstate = self._brax.step(state.brax, self.joint_action(actions))
        state = MaMuJoCoState(brax=bstate, step=state.step + 1)
        n = self.num_agents
        terminated = bstate.done > 0.5
        truncated = (state.step >= self.max_steps) & ~terminated
        reward = jnp.full((n,), bstate.reward, jnp.float32)
        return (self.observe(state), state, reward, jnp.full((n,), terminated), jnp.full((n,), truncated), {})

    def observe(self, state: MaMuJoCoState) -> jax.Array:
        ps = state.brax.pipeline_state
        flat = jnp.concatenate([ps.q, ps.qd]).astype(jnp.float32)
        return jnp.where(jnp.asarray(self.obs_mask), flat[self.obs_index], 0.0)

    def global_state(self, state: MaMuJoCoState) -> jax.Array:
        return state.brax.obs.astype(jnp.float32)
