"""Stage-cache keys: what must and must not make a stage run again."""

from __future__ import annotations

import json

from powerkit.cache import StageCache, dataset_key, stage_keys, world_models_key
from powerkit.stages import DatasetStage, WorldModelsStage, keyed_manifest


def manifest_with_dataset_file(path) -> dict:
    return {
        "seed": 0,
        "env": {"plugin": "gymnax", "params": {"env_id": "CartPole-v1"}},
        "dataset": {"plugin": "file", "params": {"path": str(path)}},
        "world_model": {"plugin": "mlp", "params": {}, "ensemble": {"members": 4}},
    }


def test_a_dataset_file_replaced_at_the_same_path_is_not_served_from_the_cache(tmp_path):
    path = tmp_path / "data.npz"
    path.write_bytes(b"first dataset")
    first = stage_keys(manifest_with_dataset_file(path))
    assert stage_keys(manifest_with_dataset_file(path)) == first  # unchanged file: cache hit
    path.write_bytes(b"second dataset")  # same path, same size class, new contents
    second = stage_keys(manifest_with_dataset_file(path))
    assert second["dataset"] != first["dataset"]
    assert second["world_models"] != first["world_models"]  # the ensemble follows its data


def test_a_missing_dataset_file_still_gets_a_key(tmp_path):
    # The loader reports the missing file with its own clear error; the key must not crash first.
    keys = stage_keys(manifest_with_dataset_file(tmp_path / "absent.npz"))
    assert set(keys) == {"dataset", "world_models"}


def test_without_a_world_model_section_there_is_only_the_dataset_key(tmp_path):
    path = tmp_path / "data.npz"
    path.write_bytes(b"a dataset")
    with_wm = manifest_with_dataset_file(path)
    without = {k: v for k, v in with_wm.items() if k != "world_model"}
    keys = stage_keys(without)
    assert set(keys) == {"dataset"}
    assert keys["dataset"] == stage_keys(with_wm)["dataset"]  # the dataset does not depend on it
    assert keys["dataset"] == dataset_key(without, DatasetStage.version)
    assert stage_keys(with_wm)["world_models"] == world_models_key(with_wm, keys["dataset"], WorldModelsStage.version)


def test_another_physics_library_version_or_backend_is_another_dataset(tmp_path):
    data = manifest_with_dataset_file(tmp_path / "absent.npz")
    brax = {"env_id": "hopper", "library": "brax", "version": "0.14.2", "backend": "generalized"}
    key = dataset_key(data, DatasetStage.version, brax)
    assert dataset_key(data, DatasetStage.version, dict(brax)) == key
    assert dataset_key(data, DatasetStage.version, {**brax, "version": "0.15.0"}) != key
    assert dataset_key(data, DatasetStage.version, {**brax, "backend": "spring"}) != key


def test_stage_cache_stores_and_restores_the_files_it_is_given(tmp_path):
    run, other = tmp_path / "run", tmp_path / "other"
    run.mkdir(), other.mkdir()
    (run / "a.bin").write_bytes(b"A")
    (run / "b.bin").write_bytes(b"B")
    (run / "not_listed.bin").write_bytes(b"X")
    cache = StageCache(tmp_path / "cache")
    assert not cache.restore("dataset", "k1", other, ("a.bin",))  # no entry yet
    cache.store("dataset", "k1", run, ("a.bin", "b.bin", "absent.bin"))
    assert cache.restore("dataset", "k1", other, ("a.bin", "b.bin", "absent.bin"))
    assert sorted(p.name for p in other.iterdir()) == ["a.bin", "b.bin"]
    assert (other / "a.bin").read_bytes() == b"A" and (other / "b.bin").read_bytes() == b"B"
    assert not cache.restore("dataset", "k2", other, ("a.bin",))  # another key: a miss
    # A complete entry is kept by a later store, and replaced when asked (run --rerun).
    (run / "a.bin").write_bytes(b"A2")
    (run / "b.bin").unlink()
    cache.store("dataset", "k1", run, ("a.bin", "b.bin"))
    assert cache.restore("dataset", "k1", other, ("a.bin",)) and (other / "a.bin").read_bytes() == b"A"
    cache.store("dataset", "k1", run, ("a.bin", "b.bin"), replace=True)
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    assert cache.restore("dataset", "k1", fresh, ("a.bin", "b.bin"))
    assert sorted(p.name for p in fresh.iterdir()) == ["a.bin"] and (fresh / "a.bin").read_bytes() == b"A2"
    assert sorted(p.name for p in (tmp_path / "cache" / "dataset").iterdir()) == ["k1"]  # nothing stale left
    # No cache root: storing is a no-op and restoring always misses.
    StageCache(None).store("dataset", "k1", run, ("a.bin",))
    assert not StageCache(None).restore("dataset", "k1", other, ("a.bin",))


def test_the_cache_keys_params_with_their_defaults_filled_in():
    """A default written out is the same key as one left out, and a changed value (or a
    changed default: a code change) is another key, never a stale hit."""
    from powerkit.manifest import load_manifest

    def keys(*overrides):
        resolved = load_manifest("experiments/tiny/cartpole.yaml", list(overrides))
        dataset = DatasetStage(resolved).cache_key({})
        return dataset, WorldModelsStage(resolved).cache_key({"dataset": dataset})

    base = keys()
    assert keys("world_model.params.patience=2500") == base  # 2500 is the default
    other = keys("world_model.params.patience=2000")
    assert other[0] == base[0] and other[1] != base[1]
    assert keys("world_model.project_observations=false") == base  # how the agent's envs step only
    assert keys("dataset.params.ppo.ent_coef=0.02")[0] != base[0]


def test_a_run_leaves_a_compilation_cache_the_process_chose_alone(tmp_path):
    import jax

    from powerkit.xla import use_compilation_cache

    chosen = jax.config.jax_compilation_cache_dir  # the suite's (conftest)
    assert chosen
    use_compilation_cache(tmp_path / "xla")
    assert jax.config.jax_compilation_cache_dir == chosen


def test_a_param_added_later_keeps_the_old_key_at_its_old_behaviour():
    """conv_latent members cached before ``reward_input`` existed trained its ``transition``
    head: that value keys as the param's absence did, and ``next_latent`` is another key."""
    from powerkit.manifest import load_manifest

    def key(*overrides):
        resolved = load_manifest("experiments/tiny/cheetah_visual_latent.yaml", list(overrides))
        data = keyed_manifest(resolved)
        old = json.loads(json.dumps(data))
        del old["world_model"]["params"]["reward_input"]
        return (world_models_key(data, "d", WorldModelsStage.version),
                world_models_key(old, "d", WorldModelsStage.version))

    now, before = key()
    assert now == before
    assert key("world_model.params.reward_input=next_latent")[0] != now
