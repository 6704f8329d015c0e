"""The algorithm registry: one ``AlgoSpec`` per algorithm, from which every table of algorithm facts
is derived (the families' names, the action spaces, the defaults a config applies, the labels the
studies print, the loss the benchmarks check). Nothing here imports a family module.

Adding an algorithm = its module (or a new learner inside one) + one entry in ``SPECS``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Tuple

BOTH = ("continuous", "discrete")


@dataclass(frozen=True)
class AlgoSpec:
    #: the ``--algo`` name
    name: str
    #: the family module under ``pemjax/algorithms/`` that trains it (``onpolicy`` | ``offpolicy``)
    family: str
    #: how tables and figures name it
    label: str
    #: the algorithm it is a PEM variant of (itself when it is not one)
    base: str
    #: the action spaces it trains on
    action_spaces: Tuple[str, ...] = BOTH
    #: agents updated one after another (HAPPO, HAA2C, HATRPO, HATD3) rather than all at once
    sequential: bool = False
    #: the learner inside the family: on-policy ``clip`` (PPO's clipped objective), ``unclipped``
    #: (A2C's), ``trust_region`` (HATRPO's step); off-policy ``td3``, ``sac``, ``qlearning``
    learner: str = "clip"
    #: config values this algorithm sets (over the dataclass defaults and the env file)
    defaults: Mapping[str, Any] = field(default_factory=dict)
    #: the loss metric whose finiteness the benchmarks check
    loss_key: str = "critic_loss"

    @property
    def pem(self) -> bool:
        return self.base != self.name


def _on(name: str, label: str, learner: str, sequential: bool, **defaults) -> Tuple[AlgoSpec, AlgoSpec]:
    """An on-policy algorithm and its PEM variant (PEM's scalar mode, the paper's reading)."""
    plain = AlgoSpec(name, "onpolicy", label, name, sequential=sequential, learner=learner,
                     defaults={"pem": {"mode": "off"}, **defaults})
    variant = AlgoSpec(f"pem_{name}", "onpolicy", f"PEM+{label}", name, sequential=sequential, learner=learner,
                       defaults={"pem": {"mode": "scalar"}})
    return plain, variant


_SPECS: Tuple[AlgoSpec, ...] = (
    *_on("happo", "HAPPO", "clip", True),
    *_on("haa2c", "HAA2C", "unclipped", True),
    # HATRPO has no entropy bonus in HARL (PEM+HATRPO keeps entropy_coef for PEM's warm start)
    *_on("hatrpo", "HATRPO", "trust_region", True, entropy_coef=0.0),
    *_on("mappo", "MAPPO", "clip", False),
    # the off-policy family has no PEM variant; policy_freq is TD3's delayed actor (1 elsewhere)
    AlgoSpec("matd3", "offpolicy", "MATD3", "matd3", ("continuous",), learner="td3"),
    AlgoSpec("hatd3", "offpolicy", "HATD3", "hatd3", ("continuous",), sequential=True, learner="td3"),
    AlgoSpec("masac", "offpolicy", "MASAC", "masac", ("continuous",), learner="sac", defaults={"policy_freq": 1}),
    AlgoSpec("ddqn", "offpolicy", "DDQN", "ddqn", ("discrete",), learner="qlearning", defaults={"policy_freq": 1},
             loss_key="q_loss"),
    AlgoSpec("qmix", "offpolicy", "QMIX", "qmix", ("discrete",), learner="qlearning", defaults={"policy_freq": 1},
             loss_key="q_loss"),
)
#: the order the CLI lists them: the on-policy family (plain, then the PEM variants), then off-policy
_ORDER = ("happo", "haa2c", "hatrpo", "mappo", "pem_happo", "pem_haa2c", "pem_hatrpo", "pem_mappo",
          "matd3", "hatd3", "masac", "ddqn", "qmix")
SPECS: Dict[str, AlgoSpec] = {name: next(s for s in _SPECS if s.name == name) for name in _ORDER}
assert len(SPECS) == len(_SPECS), "every spec must be in _ORDER once"

#: family module -> the class in it that implements ``pemjax.algorithms.base.Algorithm``
FAMILY_CLASSES: Dict[str, str] = {"onpolicy": "OnPolicy", "offpolicy": "OffPolicy"}


def spec(algo: str) -> AlgoSpec:
    try:
        return SPECS[algo]
    except KeyError:
        raise KeyError(f"unknown algorithm {algo!r}; valid: {', '.join(SPECS)}") from None


def label(algo: str) -> str:
    """The table label of ``algo`` (the name itself for one not registered)."""
    s: Optional[AlgoSpec] = SPECS.get(algo)
    return s.label if s else algo
