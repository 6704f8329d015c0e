"""Multi-agent MuJoCo on brax: ``MaMuJoCo`` (rules in envs/mamujoco/env.py, partitions in
envs/mamujoco/partitions.py, notes in docs/MAMUJOCO.md).

Registry names: ``halfcheetah_6x1``, ``halfcheetah_2x3``, ``ant_4x2``, ``walker2d_2x3``,
``hopper_3x1``, ``humanoid_9|8``. Importing this package does not import brax; building a task
without brax raises a one-line ``ImportError`` naming ``pip install -e '.[brax]'``.
"""
from envs.mamujoco.env import BACKENDS, JointLayout, MaMuJoCo, MaMuJoCoState, observation_indices
from envs.mamujoco.partitions import TASKS, TaskSpec, joints_by_distance, neighbours

__all__ = ["BACKENDS", "JointLayout", "MaMuJoCo", "MaMuJoCoState", "TASKS", "TaskSpec",
           "joints_by_distance", "neighbours", "observation_indices"]
