"""The MA-MuJoCo task configs (pemjax/configs/mamujoco.toml and one file per task) load for every
algorithm without brax installed, carry HARL's tuned HAPPO values, and keep make train's default
budget one compiled chunk."""
import importlib.util

import pytest

from envs.mamujoco.partitions import TASKS
from pemjax.algorithms import algos_for
from pemjax.config import ConfigError, load_config

#: validation builds the env, which needs brax; without it only the values are checked
HAVE_BRAX = importlib.util.find_spec("brax") is not None


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_task_config_loads_for_every_algorithm(task):
    for algo in algos_for(True, "onpolicy"):    # HARL's on-policy MA-MuJoCo settings
        cfg = load_config(task, algo, check=HAVE_BRAX and algo in ("happo", "mappo"))  # builds are slowish
        assert cfg.env == task and cfg.algo == algo
        assert (cfg.num_envs, cfg.onpolicy.rollout_len, cfg.hidden, cfg.activation) == (20, 200, (128, 128, 128), "relu")
        assert cfg.layer_norm and cfg.onpolicy.value_norm and cfg.onpolicy.use_huber and cfg.onpolicy.huber_delta == 10.0
        assert cfg.actor_lr == cfg.critic_lr == 5e-4 and cfg.gamma == 0.99 and cfg.onpolicy.gae_lambda == 0.95
        # 200k steps per seed = 50 iterations of 4000: one chunk (one compile), evaluated every 10
        assert cfg.total_steps == 200_000 and cfg.num_iterations == 50
        assert cfg.chunk_iterations in (0, 50) or 50 % cfg.chunk_iterations == 0
        assert cfg.eval_every == 10 and cfg.eval_episodes == 8


def test_harl_values_per_task():
    # HARL tuned_configs/mamujoco: HalfCheetah-v2-2x3 happo (15/15 epochs, clip 0.05, entropy 0.01)
    # and Ant-v2-4x2 happo (5/5 epochs, clip 0.1, entropy 0)
    hc = load_config("halfcheetah_6x1", "happo", check=False)
    op = hc.onpolicy
    assert (op.ppo_epoch, op.critic_epoch, op.clip, op.entropy_coef) == (15, 15, 0.05, 0.01)
    ant = load_config("ant_4x2", "happo", check=False)
    op = ant.onpolicy
    assert (op.ppo_epoch, op.critic_epoch, op.clip, op.entropy_coef) == (5, 5, 0.1, 0.0)
    assert load_config("humanoid_9|8", "pem_happo", check=False).onpolicy.std_y_coef == 0.5   # file humanoid_9_8.toml


@pytest.mark.skipif(HAVE_BRAX, reason="checks the message shown when the [brax] extra is absent")
def test_without_brax_validation_is_a_one_line_config_error():
    with pytest.raises(ConfigError, match=r"env 'ant_4x2' cannot be built: .*pip install -e '\.\[brax\]'"):
        load_config("ant_4x2", "happo")
