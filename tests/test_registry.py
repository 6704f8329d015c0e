"""The algorithm registry: every table of algorithm facts is derived from its ``AlgoSpec`` entries,
and the derived tables are the ones the project had written out by hand before."""
import importlib

from pemjax.algorithms import ACTION_SPACE, ALGOS, FAMILIES, SPECS, algos_for, family_of, label
from pemjax.config import ALGO_DEFAULTS, load_config


def test_derived_tables_equal_the_hand_written_ones():
    assert ALGOS == ("happo", "haa2c", "hatrpo", "mappo", "pem_happo", "pem_haa2c", "pem_hatrpo", "pem_mappo",
                     "matd3", "hatd3", "masac", "ddqn", "qmix")
    assert FAMILIES == {"onpolicy": ("OnPolicy", ALGOS[:8]), "offpolicy": ("OffPolicy", ALGOS[8:])}
    assert ACTION_SPACE == {"matd3": "continuous", "hatd3": "continuous", "masac": "continuous",
                            "ddqn": "discrete", "qmix": "discrete"}
    assert ALGO_DEFAULTS == {
        "happo": {"pem": {"mode": "off"}}, "haa2c": {"pem": {"mode": "off"}},
        "hatrpo": {"pem": {"mode": "off"}, "entropy_coef": 0.0}, "mappo": {"pem": {"mode": "off"}},
        "pem_happo": {"pem": {"mode": "scalar"}}, "pem_haa2c": {"pem": {"mode": "scalar"}},
        "pem_hatrpo": {"pem": {"mode": "scalar"}}, "pem_mappo": {"pem": {"mode": "scalar"}},
        "masac": {"policy_freq": 1}, "ddqn": {"policy_freq": 1}, "qmix": {"policy_freq": 1}}
    assert [a for a in ALGOS if load_config("spread", a, check=False).sequential] == [
        "happo", "haa2c", "hatrpo", "pem_happo", "pem_haa2c", "pem_hatrpo", "hatd3"]
    assert {a: load_config("spread", a, check=False).algo_base for a in ALGOS if a.startswith("pem_")} == {
        "pem_happo": "happo", "pem_haa2c": "haa2c", "pem_hatrpo": "hatrpo", "pem_mappo": "mappo"}
    assert [label(a) for a in ("pem_happo", "hatrpo", "qmix", "mine")] == ["PEM+HAPPO", "HATRPO", "QMIX", "mine"]
    assert algos_for(continuous=False, family="offpolicy") == ("ddqn", "qmix")


def test_every_entry_is_buildable_and_consistent():
    from pemjax.algorithms.losses import OBJECTIVES
    from pemjax.algorithms.offpolicy import LEARNERS
    labels = [s.label for s in SPECS.values()]
    assert len(set(labels)) == len(labels)
    for name, s in SPECS.items():
        assert s.name == name and family_of(name) == s.family and s.base in SPECS
        assert hasattr(importlib.import_module(f"pemjax.algorithms.{s.family}"), FAMILIES[s.family][0])
        assert set(s.action_spaces) <= {"continuous", "discrete"} and s.action_spaces
        if s.family == "offpolicy":
            assert s.learner in LEARNERS and not s.pem
        else:
            assert s.learner in OBJECTIVES or s.learner == "trust_region"
        assert s.pem == name.startswith("pem_") and (not s.pem or SPECS[s.base].learner == s.learner)
