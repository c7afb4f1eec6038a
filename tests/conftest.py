"""Shared fixtures. JAX compiles are the slow part of this suite (~5–10 s per program on
2 cores), so compiled programs are shared: session-scoped fixtures build the expensive
objects once, and a persistent compilation cache lets identical programs in later tests
(e.g. a second pipeline run) load instead of compile."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

_CACHE = Path(os.environ.get("POWERKIT_TEST_JAX_CACHE", Path(tempfile.gettempdir()) / "powerkit-test-jax-cache"))


def pytest_configure(config):
    try:
        import jax

        from powerkit.xla import configure_xla
    except ImportError:  # the manifest/CLI tests run without JAX too
        return
    configure_xla()  # XLA flags before JAX starts its backend
    jax.config.update("jax_compilation_cache_dir", str(_CACHE))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="session")
def stage_cache(tmp_path_factory):
    """One stage cache for the session's pipeline runs (never the repository's runs/)."""
    return tmp_path_factory.mktemp("stage-cache")


@pytest.fixture(scope="session")
def cartpole_env():
    from powerkit.config import GymnaxEnvParams
    from powerkit.envs.gymnax_env import make_env

    return make_env(GymnaxEnvParams())


class UniformNet:
    """The actor-critic interface (``apply``, ``initial_hidden``) with a uniform policy."""

    def __init__(self, env):
        self.env = env

    def apply(self, params, hidden, inputs):
        import jax.numpy as jnp

        obs, _ = inputs
        spec = self.env.action_spec
        pi = spec.distribution(jnp.zeros(obs.shape[:-1] + (spec.size,)))
        return hidden, pi, jnp.zeros(obs.shape[:-1])

    def initial_hidden(self, n):
        import jax.numpy as jnp

        return jnp.zeros((n, 0))


@pytest.fixture(scope="session")
def random_cartpole_data(cartpole_env):
    """20k CartPole transitions from a uniformly random policy (no PPO: fast, broad states)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from powerkit.data.curation import collect
    from powerkit.data.transitions import Transitions

    env = cartpole_env
    rows = jax.device_get(jax.jit(lambda k: collect(env, UniformNet(env), None, k, 64, 320))(jax.random.PRNGKey(0)))
    flat = {k: np.swapaxes(v, 0, 1).reshape(-1, *v.shape[2:]) for k, v in rows.items()}
    return Transitions(
        obs=flat["obs"], action=flat["action"].astype(np.int32), reward=flat["reward"],
        next_obs=flat["next_obs"], terminated=flat["terminated"], start_obs=flat["obs"][flat["is_start"]],
        env_id="CartPole-v1", source="random policy",
    )


class StubContext:
    """The parts of a pipeline StageContext that stage factories use, without a run dir."""

    def __init__(self, env, key):
        self.env = env
        self.key = key
        self.logged = []

    def progress_callback(self, stage, total):
        def report(i, metrics, step=None):
            self.logged.append((stage, i, metrics))

        return report


@pytest.fixture(scope="session")
def trained_ensemble(cartpole_env, random_cartpole_data):
    """A 3-member ensemble trained on random-policy CartPole data (shared by several tests)."""
    import jax

    from powerkit.config import MLPWorldModelParams
    from powerkit.manifest import EnsembleSpec
    from powerkit.worldmodels.train import train_mlp_ensemble

    params = MLPWorldModelParams(hidden_sizes=[128, 128], epochs=6, batch_size=128)
    ctx = StubContext(cartpole_env, jax.random.PRNGKey(1))
    return train_mlp_ensemble(params, EnsembleSpec(members=3), ctx, random_cartpole_data)
