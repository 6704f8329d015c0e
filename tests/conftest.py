"""Test-session settings, applied before anything imports jax.

The suite's programs are tiny (a few iterations of 2-4 environments), so XLA compile time is
nearly all of its time. It therefore compiles with ``JAX_DISABLE_MOST_OPTIMIZATIONS=1`` and XLA's
older CPU fusion code generator (``--xla_cpu_use_fusion_emitters=false``): the same programs,
compiled about 4x faster (a tiny training run: 14 s -> 3 s); the numbers can differ in the last
bits from a default build, never the semantics. Both are inherited by the tests' subprocesses;
the reliability tests, whose bitwise promises are about production runs, restore the defaults for
theirs. Set ``PEMJAX_TEST_XLA_DEFAULTS=1`` to run the whole suite with XLA's defaults.

Tests whose time goes into running long rollouts rather than compiling them (the environment
fuzzing) are marked ``optimized`` and compile at the default level.
"""
import os

import pytest

#: XLA_FLAGS as the user gave them (what a production run would use)
USER_XLA_FLAGS = os.environ.get("XLA_FLAGS", "")
if not os.environ.get("PEMJAX_TEST_XLA_DEFAULTS"):
    os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
    os.environ["XLA_FLAGS"] = (USER_XLA_FLAGS + " --xla_cpu_use_fusion_emitters=false").strip()


def production_env(env=None) -> dict:
    """``env`` (default ``os.environ``) with XLA's settings as a production run has them."""
    env = dict(os.environ if env is None else env)
    env["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "0"
    env["XLA_FLAGS"] = USER_XLA_FLAGS
    return env


@pytest.fixture(autouse=True)
def _xla_optimisation_level(request):
    if request.node.get_closest_marker("optimized") is None:
        yield
        return
    import jax
    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)
