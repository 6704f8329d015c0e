"""benchmarks/profile_trace.py: each op's time goes to the engine's named scope it runs under, and
a tiny traced call reports every on-policy phase (its own file, so that xdist's per-file scheduling
keeps it off the heavy benchmark-script file's worker)."""
import json

import pytest

from conftest import load_script as _load


def test_profile_trace_attributes_each_op_to_its_named_scope():
    """hlo_ops reads each op's phase from the named scope on its op_name, or from the loop it runs
    in; loops are containers (their events span their bodies' ops)."""
    import jax
    import jax.numpy as jnp

    mod = _load("benchmarks/profile_trace.py")

    def f(x, w):
        with jax.named_scope("rollout"):
            y, _ = jax.lax.scan(lambda c, _: (jnp.tanh(c @ w), None), x, None, length=3)
        with jax.named_scope("critic_update"):
            g = jax.grad(lambda w: jnp.sum(jnp.tanh(y @ w) ** 2))(w)
        return jnp.sum(g) + 1.0

    hlo = jax.jit(f).lower(jnp.ones((8, 8)), jnp.ones((8, 8))).compile().as_text()
    phases, containers = mod.hlo_ops(hlo)
    assert containers and all(n.startswith("while") for n in containers), containers
    assert {"rollout", "critic_update"} <= set(phases.values())
    # every op computed inside the scan's body belongs to the rollout
    body = hlo[hlo.index("body=") + 5:].split(",")[0].strip("%")
    in_body = [line.split("=")[0].strip().removeprefix("ROOT ").lstrip("%") for line in
               hlo.split(f"{body} ", 1)[1].split("\n}\n", 1)[0].splitlines()[1:] if "=" in line]
    assert in_body and {phases[n] for n in in_body if n in phases} == {"rollout"}
    assert mod.phase_of("jit(f)/while/body/actor_update/transpose(jvp(x))/dot") == "actor_update"
    assert mod.phase_of("jit(f)/evaluate/while/body/rollout/add") == "evaluate"   # innermost listed first
    assert mod.phase_of("jit(f)/add") == "other"


@pytest.mark.integration   # a whole benchmark script end to end: the integration suite
def test_profile_trace_tiny_run(tmp_path, capsys):
    out = tmp_path / "profile.json"
    mod = _load("benchmarks/profile_trace.py")
    mod.main(["--config", "jaxmarl-ippo-ff", "--algo", "mappo", "--iterations", "2", "--top", "3",
              "--set", "num_envs=2", "--set", "rollout_len=8", "--set", "hidden=[8]", "--set", "eval_episodes=2",
              "--out", str(out)])
    (r,) = json.loads(out.read_text())["profiles"]
    phases = {p["phase"]: p for p in r["phases"]}
    assert {"rollout", "actor_update", "critic_update", "evaluate"} <= set(phases)
    assert sum(p["share"] for p in r["phases"]) == pytest.approx(1.0)
    assert r["op_s"] > 0 and r["env_steps"] == 2 * 2 * 8 and len(r["top_ops"]) == 3
    assert "| rollout |" in capsys.readouterr().out
