"""MA-MuJoCo joint partitions and joint graphs (de Witt et al. 2020), by joint name.

The partitions and the (hyper)edges of each robot's joint graph are the published MA-MuJoCo
factorisations, as maintained in Gymnasium-Robotics' MaMuJoCo (``obsk.get_parts_and_edges``).
They are written here with the joint names of brax's MJCF assets, which are the names of the
Gymnasium models; ``env.py`` maps every name to qpos / qvel / actuator indices through the
MuJoCo model, so no index is written down in this file.

A hyperedge connects every pair of its joints (MA-MuJoCo uses them where several joints meet at one
body, e.g. the ant's four hips at the torso). Graph distance is the number of edges on the
shortest path.

Pure Python, no brax import: the tables can be read and checked without the optional extra.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Iterable, List, Sequence, Tuple

Names = Tuple[str, ...]


@dataclass(frozen=True)
class TaskSpec:
    #: brax.envs name of the single-agent environment
    brax_env: str
    #: one tuple of joint names per agent; the order inside a tuple is the agent's action order
    partition: Tuple[Names, ...]
    #: hyperedges of the joint graph
    edges: Tuple[Names, ...]


_CHEETAH_EDGES = (("bfoot", "bshin"), ("bshin", "bthigh"), ("bthigh", "fthigh"),
                  ("fthigh", "fshin"), ("fshin", "ffoot"))
_ANT_EDGES = (("ankle_4", "hip_4"), ("ankle_1", "hip_1"), ("ankle_2", "hip_2"), ("ankle_3", "hip_3"),
              ("hip_4", "hip_1", "hip_2", "hip_3"))
_HOPPER_EDGES = (("foot_joint", "leg_joint"), ("leg_joint", "thigh_joint"))
_WALKER_EDGES = (("foot_joint", "leg_joint"), ("leg_joint", "thigh_joint"),
                 ("foot_left_joint", "leg_left_joint"), ("leg_left_joint", "thigh_left_joint"),
                 ("thigh_joint", "thigh_left_joint"))
_ABDOMEN = ("abdomen_x", "abdomen_y", "abdomen_z")
_R_HIP = ("right_hip_x", "right_hip_y", "right_hip_z")
_L_HIP = ("left_hip_x", "left_hip_y", "left_hip_z")
_HUMANOID_EDGES = (
    _ABDOMEN, _R_HIP, _L_HIP,
    ("left_elbow", "left_shoulder1", "left_shoulder2"),
    ("right_elbow", "right_shoulder1", "right_shoulder2"),
    ("left_knee",) + _L_HIP,
    ("right_knee",) + _R_HIP,
    ("left_shoulder1", "left_shoulder2") + _ABDOMEN,
    ("right_shoulder1", "right_shoulder2") + _ABDOMEN,
    _ABDOMEN + _L_HIP,
    _ABDOMEN + _R_HIP,
)

TASKS: Dict[str, TaskSpec] = {
    "halfcheetah_6x1": TaskSpec("halfcheetah", (("bthigh",), ("bshin",), ("bfoot",), ("fthigh",),
                                                ("fshin",), ("ffoot",)), _CHEETAH_EDGES),
    "halfcheetah_2x3": TaskSpec("halfcheetah", (("bthigh", "bshin", "bfoot"), ("fthigh", "fshin", "ffoot")),
                                _CHEETAH_EDGES),
    # hip_1/ankle_1 is the front left leg, then front right, back left, back right
    "ant_4x2": TaskSpec("ant", (("hip_1", "ankle_1"), ("hip_2", "ankle_2"), ("hip_3", "ankle_3"),
                                ("hip_4", "ankle_4")), _ANT_EDGES),
    "walker2d_2x3": TaskSpec("walker2d", (("foot_joint", "leg_joint", "thigh_joint"),
                                          ("foot_left_joint", "leg_left_joint", "thigh_left_joint")),
                             _WALKER_EDGES),
    "hopper_3x1": TaskSpec("hopper", (("thigh_joint",), ("leg_joint",), ("foot_joint",)), _HOPPER_EDGES),
    # upper body (abdomen and arms) | lower body (legs)
    "humanoid_9|8": TaskSpec("humanoid", (
        _ABDOMEN + ("right_shoulder1", "right_shoulder2", "right_elbow",
                    "left_shoulder1", "left_shoulder2", "left_elbow"),
        _R_HIP + ("right_knee",) + _L_HIP + ("left_knee",)), _HUMANOID_EDGES),
}


def neighbours(edges: Iterable[Sequence[str]]) -> Dict[str, set]:
    """Adjacency sets of the graph whose hyperedges are ``edges``."""
    adj: Dict[str, set] = {}
    for edge in edges:
        for a in edge:
            adj.setdefault(a, set()).update(b for b in edge if b != a)
    return adj


def joints_by_distance(own: Sequence[str], edges: Iterable[Sequence[str]], k: int) -> List[Names]:
    """``[own, joints at distance 1, ..., joints at distance k]`` from the set ``own`` (breadth-first).

    Level 0 keeps the order of ``own``; later levels are sorted by name, for a fixed layout."""
    adj = neighbours(edges)
    seen = set(own)
    levels: List[Names] = [tuple(own)]
    frontier = set(own)
    for _ in range(k):
        frontier = {b for a in frontier for b in adj.get(a, ())} - seen
        seen |= frontier
        levels.append(tuple(sorted(frontier)))
    return levels
