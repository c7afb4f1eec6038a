"""Stage-cache keys: what must and must not make a stage run again."""

from __future__ import annotations

from powerkit.cache import stage_keys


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
