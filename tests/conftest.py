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
    from powerkit.envs.gymnax_env import make_env
    from powerkit.envs.params import GymnaxEnvParams

    return make_env(GymnaxEnvParams())


class UniformPolicy:
    """A ``Policy`` that samples uniformly from the env's action distribution (zero logits)."""

    def __init__(self, env):
        self.env = env

    def initial_carry(self, n):
        import jax.numpy as jnp

        return jnp.zeros((n, 0))

    def act(self, params, carry, obs, key, deterministic=False):
        import jax.numpy as jnp

        spec = self.env.action_spec
        pi = spec.distribution(jnp.zeros(obs.shape[:1] + (spec.size,)))
        return (pi.mode() if deterministic else pi.sample(seed=key)), carry


def curated_transitions(rows, env_id, source):
    """Collected ``[T, N]`` rows as curation stores them: env-major, each observation once
    (``frames_once``), with episode ids and timeouts where an episode was cut."""
    import numpy as np

    from powerkit.data.curation import env_major
    from powerkit.data.transitions import Transitions, frames_once

    flat = env_major(rows)
    links = flat["links"]
    cut = ~(flat["terminated"] | flat["truncated"] | links)  # a window's end: the episode goes on unrecorded
    frames, obs_index, next_index = frames_once(flat["obs"].astype(np.float32), flat["next_obs"].astype(np.float32),
                                                links)
    return Transitions(
        frames=frames, obs_index=obs_index, next_index=next_index, action=flat["action"].astype(np.int32),
        reward=flat["reward"].astype(np.float32), terminated=flat["terminated"].astype(bool),
        timeout=(flat["truncated"] | cut).astype(bool), episode_id=flat["episode_id"].astype(np.int64),
        start_index=obs_index[flat["is_start"]], env_id=env_id, source=source,
    )


@pytest.fixture(scope="session")
def random_cartpole_data(cartpole_env):
    """20k CartPole transitions from a uniformly random policy (no PPO: fast, broad states)."""
    import jax

    from powerkit.data.curation import collect

    env = cartpole_env
    rows = jax.device_get(jax.jit(lambda k: collect(env, UniformPolicy(env), None, k, 64, 320))(jax.random.PRNGKey(0)))
    return curated_transitions(rows, "CartPole-v1", "random policy")


class StubContext:
    """The parts of a pipeline StageContext that stage factories use, without a run dir."""

    def __init__(self, env, key, registry=None):
        self.env = env
        self.key = key
        self.registry = registry
        self.logged = []

    def progress_callback(self, stage, total):
        def report(i, metrics, step=None):
            self.logged.append((stage, i, metrics))

        return report


@pytest.fixture(scope="session")
def trained_ensemble(cartpole_env, random_cartpole_data):
    """A 3-member ensemble trained on random-policy CartPole data (shared by several tests)."""
    import jax

    from powerkit.manifest import EnsembleSpec
    from powerkit.worldmodels.mlp import make_mlp_world_model
    from powerkit.worldmodels.params import MLPWorldModelParams

    params = MLPWorldModelParams(hidden_sizes=[128, 128], epochs=6, batch_size=128)
    ctx = StubContext(cartpole_env, jax.random.PRNGKey(1))
    return make_mlp_world_model(params).train(ctx, random_cartpole_data, EnsembleSpec(members=3))
