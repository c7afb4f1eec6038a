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


@pytest.fixture(scope="session")
def random_cartpole_data(cartpole_env):
    """20k CartPole transitions of whole episodes from a uniformly random policy (no PPO: fast, broad states)."""
    import jax

    from powerkit.data.curation import collect_episodes, episodes_to_transitions

    env = cartpole_env
    rows = collect_episodes(env, UniformPolicy(env), None, jax.random.PRNGKey(0), 20_000)
    # Shuffled at row level, as curation stores it: rows(np.arange(n)) is a random subset of rows.
    data = episodes_to_transitions([rows], env.action_spec, jax.random.PRNGKey(1), env_id="CartPole-v1",
                                   source="random policy")
    return data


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
    """A 3-member ensemble trained on random-policy CartPole data (shared by several tests):
    about 6 epochs of the training split (the cap stops it: 6 measurements, one per epoch)."""
    import jax

    from powerkit.manifest import EnsembleSpec
    from powerkit.worldmodels.mlp import make_mlp_world_model
    from powerkit.worldmodels.params import MLPWorldModelParams

    params = MLPWorldModelParams(hidden_sizes=[128, 128], max_steps=840, eval_every=140, batch_size=128)
    ctx = StubContext(cartpole_env, jax.random.PRNGKey(1))
    return make_mlp_world_model(params).train(ctx, random_cartpole_data, EnsembleSpec(members=3))


@pytest.fixture(scope="session")
def small_cartpole_split(random_cartpole_data):
    """4096 random-policy CartPole rows split by episode (80/20): (train, val), for quick
    world-model training tests."""
    import jax
    import numpy as np

    from powerkit.worldmodels.train import split_dataset

    return split_dataset(random_cartpole_data.rows(np.arange(4096)), 0.2, jax.random.PRNGKey(0))


@pytest.fixture(scope="session")
def patience_run(small_cartpole_split):
    """Three small MLP members trained together with a high constant learning rate, one
    epoch between measurements and a patience of two epochs: they stop by patience at different steps and
    their validation curves are noisy. A namespace: member, cfg, train, val, example,
    init_keys, data_keys, kept (params), history, summary."""
    from types import SimpleNamespace

    import jax
    import numpy as np

    from powerkit.envs.spaces import ActionSpec
    from powerkit.worldmodels import train as wm_train
    from powerkit.worldmodels.mlp import MLPMember
    from powerkit.worldmodels.params import MLPWorldModelParams

    train, val = small_cartpole_split
    member = MLPMember((4,), ActionSpec(discrete=True, size=2), (32, 32))
    cfg = MLPWorldModelParams(hidden_sizes=[32, 32], batch_size=256, lr=5e-2, lr_final_fraction=1.0,
                              max_steps=600, eval_every=1, patience=2 * (len(train) // 256), min_improvement=0.0,
                              patience_measurements=2)
    example = train.batch(np.arange(len(train)))
    init_keys, data_keys = wm_train.member_keys_for(jax.random.PRNGKey(3), 3)
    kept, history, summary = wm_train.train_members(member, cfg, train, val, example, init_keys, data_keys)
    return SimpleNamespace(member=member, cfg=cfg, train=train, val=val, example=example, init_keys=init_keys,
                           data_keys=data_keys, kept=kept, history=history, summary=summary)
