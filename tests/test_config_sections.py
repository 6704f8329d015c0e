"""The config's family sections: a common part plus ``onpolicy``, ``trust_region``, ``offpolicy``,
``td3``, ``sac``, ``qlearning`` (and ``pem``). A family key reads the same written flat (``clip``),
dotted (``onpolicy.clip``) or as a table, from the CLI, a file or an old run's flat config.json;
messages keep naming it flat, as it is documented."""
import argparse
import dataclasses
import json

import pytest

from pemjax import config as C
from pemjax.config import (SECTION_OF, SECTIONS, Config, ConfigError, apply_overrides, config_from_dict,
                           load_config, nest, parse_override)


def flat_dict(cfg: Config) -> dict:
    """``cfg.to_dict()`` as a config.json written before the sections existed spelt it."""
    d = cfg.to_dict()
    for name in SECTIONS:
        d.update(d.pop(name))
    return d


def test_every_family_key_has_one_section_and_no_common_key_shares_its_name():
    common = {f.name for f in dataclasses.fields(Config)}
    per_section = [f.name for cls in SECTIONS.values() for f in dataclasses.fields(cls)]
    assert len(per_section) == len(set(per_section)) == len(SECTION_OF)
    assert not (set(per_section) & common) and set(SECTIONS) <= common
    assert SECTION_OF["clip"] == "onpolicy" and SECTION_OF["kl_threshold"] == "trust_region"
    assert SECTION_OF["buffer_size"] == "offpolicy" and SECTION_OF["policy_noise"] == "td3"
    assert SECTION_OF["alpha"] == "sac" and SECTION_OF["mixer"] == "qlearning"


@pytest.mark.parametrize("key,value,section", [("clip", 0.1, "onpolicy"), ("kl_threshold", 0.02, "trust_region"),
                                               ("buffer_size", 5000, "offpolicy"), ("expl_noise", 0.3, "td3"),
                                               ("alpha_lr", 1e-3, "sac"), ("mixer_embed", 8, "qlearning")])
def test_flat_dotted_and_table_spellings_give_the_same_config(key, value, section):
    flat = apply_overrides(Config(), {key: value})
    dotted = apply_overrides(Config(), nest(dict([parse_override(f"{section}.{key}={value}")])))
    table = apply_overrides(Config(), {section: {key: value}})
    assert flat == dotted == table and getattr(getattr(flat, section), key) == value
    # the CLI's strings are coerced to the field's type in either spelling
    assert apply_overrides(Config(), {key: str(value)}) == flat
    assert flat.replace(**{key: value}) == flat == Config().replace(**{f"{section}.{key}": value})
    assert flat != Config()


def test_a_family_key_read_flat_names_its_section():
    with pytest.raises(AttributeError, match=r"'clip'.*'onpolicy' section, cfg\.onpolicy\.clip"):
        Config().clip
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        Config().nonsense


@pytest.mark.parametrize("overrides,match", [
    ({"clip": "abc"}, r"^config: clip='abc' is invalid; expected a number$"),
    ({"onpolicy": {"clip": "abc"}}, r"^config: clip='abc' is invalid; expected a number$"),
    ({"onpolicy": {"buffer_size": 10}}, r"unknown key 'onpolicy\.buffer_size'; the onpolicy section's keys: "
                                        r"rollout_len, "),
    ({"onpolicy": {"nonsense": 1}}, r"unknown key 'onpolicy\.nonsense'"),
    ({"onpolicy": 3}, r"onpolicy=3 is invalid; expected a table of onpolicy\.\* keys"),
    ({"nonsense": 1}, r"unknown key 'nonsense'; valid keys: env, .*clip, .*onpolicy\.\*"),
])
def test_bad_keys_and_values_are_one_line_errors_naming_the_key(overrides, match):
    with pytest.raises(ConfigError, match=match) as e:
        apply_overrides(Config(), overrides)
    assert "\n" not in str(e.value)


def test_validation_messages_name_family_keys_flat():
    for overrides, match in (({"clip": 1.5}, r"^config: clip=1\.5 is invalid; must lie in \(0, 1\)$"),
                             ({"onpolicy.rollout_len": 0}, r"^config: rollout_len=0 is invalid; must be a positive"),
                             ({"kl_threshold": 0}, r"^config: kl_threshold=0\.0 is invalid; must be a finite number > 0$"),
                             ({"num_minibatch": 7}, r"num_minibatch=7 is invalid; must divide the batch")):
        with pytest.raises(ConfigError, match=match):
            load_config("spread", "happo", nest(overrides))
    with pytest.raises(ConfigError, match=r"^config: train_interval=0 is invalid; must be a positive"):
        load_config("spread", "matd3", {"train_interval": 0})
    with pytest.raises(ConfigError, match=r"^config: policy_freq=3 is invalid; must divide"):
        load_config("spread", "matd3", {"td3": {}, "offpolicy": {"policy_freq": 3}})


def test_an_old_flat_config_json_loads_as_the_same_config():
    for env, algo in (("spread", "pem_happo"), ("spread", "hatrpo"), ("spread", "matd3"), ("sar_discrete", "qmix")):
        cfg = load_config(env, algo, {"seeds": 2, "clip": 0.15, "pem": {"beta": 0.5}} if algo == "pem_happo" else {})
        old = json.loads(json.dumps(flat_dict(cfg)))
        assert "clip" in old and "onpolicy" not in old
        assert config_from_dict(old) == cfg == config_from_dict(json.loads(cfg.to_json()))


def test_sweeps_take_flat_or_dotted_keys_and_points_set_the_section():
    a = load_config("spread", "pem_happo", {"sweep": {"clip": [0.1, 0.3], "pem.beta": [0.5]}})
    b = load_config("spread", "pem_happo", {"sweep": {"onpolicy.clip": "0.1,0.3", "pem.beta": 0.5}})
    assert a == b and a.sweep == {"clip": (0.1, 0.3), "pem.beta": (0.5,)}
    points = [a.at_point(p) for p in a.sweep_points()]
    assert [(p.onpolicy.clip, p.pem.beta, p.sweep) for p in points] == [(0.1, 0.5, {}), (0.3, 0.5, {})]


def test_env_files_may_write_family_keys_flat_or_in_section_tables(tmp_path, monkeypatch):
    (tmp_path / "flat.toml").write_text('extends = "spread"\nrollout_len = 100\nclip = 0.3\n'
                                        '[algo.hatrpo]\nkl_threshold = 0.002\ncg_iters = 5\n')
    (tmp_path / "tables.toml").write_text('extends = "spread"\n[onpolicy]\nrollout_len = 100\nclip = 0.3\n'
                                          '[algo.hatrpo.trust_region]\nkl_threshold = 0.002\ncg_iters = 5\n')
    (tmp_path / "child.toml").write_text('extends = "tables"\nclip = 0.25\n[algo.hatrpo]\ncg_iters = 7\n')
    real = C.CONFIG_DIR
    for name in ("spread", "mpe"):
        (tmp_path / f"{name}.toml").write_text((real / f"{name}.toml").read_text())
    monkeypatch.setattr(C, "CONFIG_DIR", tmp_path)
    assert C.env_defaults("flat") == C.env_defaults("tables")
    for algo in ("happo", "hatrpo"):
        flat, tables = (load_config(name, algo, check=False).replace(env="spread") for name in ("flat", "tables"))
        assert flat == tables and flat.onpolicy.rollout_len == 100 and flat.onpolicy.clip == 0.3
    hatrpo = load_config("flat", "hatrpo", check=False).trust_region
    assert (hatrpo.kl_threshold, hatrpo.cg_iters) == (0.002, 5)
    child = C.env_defaults("child")
    # the child's keys win key by key inside the sections and the algo tables; the base's others stay
    assert child["onpolicy"] == {**C.env_defaults("tables")["onpolicy"], "clip": 0.25}
    assert child["algo"]["hatrpo"]["trust_region"] == {"kl_threshold": 0.002, "cg_iters": 7}
    assert child["algo"]["matd3"] == C.env_defaults("mpe")["algo"]["matd3"]


def test_resume_compares_a_flat_option_with_the_saved_section(tmp_path):
    from pemjax.cli import _resume_config

    cfg = load_config("spread", "happo", {"seeds": 1, "total_steps": 4000})
    (tmp_path / "config.json").write_text(json.dumps(flat_dict(cfg)))      # an old run's spelling
    args = argparse.Namespace(resume=str(tmp_path), env=None, algo=None)
    assert _resume_config(args, {"clip": cfg.onpolicy.clip, "seeds": 1}) == cfg
    with pytest.raises(ConfigError, match=r"resume: clip=0\.3 differs from the run's clip=0\.2"):
        _resume_config(args, {"clip": 0.3})
    with pytest.raises(ConfigError, match=r"resume: onpolicy\.clip=0\.3 differs"):
        _resume_config(args, {"onpolicy.clip": 0.3})
