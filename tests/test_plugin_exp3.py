"""The third-party path: plugins/powerkit-exp3 is a separate distribution that adds a
sampler through the `powerkit` entry-point group. The README's test command installs it."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from powerkit.manifest import ManifestError, load_manifest
from powerkit.registry import load_registry

TINY = Path(__file__).parents[1] / "experiments" / "tiny" / "cartpole.yaml"


@pytest.fixture(scope="module")
def exp3():
    registry = load_registry()
    if "exp3" not in registry.names("sampler"):
        pytest.fail("the powerkit-exp3 plugin is not installed: pip install ./plugins/powerkit-exp3")
    return registry.get("sampler", "exp3")


def test_plugin_is_listed_with_its_own_distribution(exp3):
    proc = subprocess.run([sys.executable, "-m", "powerkit.cli", "plugins", "--json"],
                          capture_output=True, text=True, check=True)
    rows = json.loads(proc.stdout)["components"]
    [row] = [r for r in rows if r["name"] == "exp3"]
    assert (row["kind"], row["distribution"], row["version"]) == ("sampler", "powerkit-exp3", "0.1.0")


def test_plugin_params_are_validated_in_manifests(exp3):
    ok = load_manifest(TINY, overrides=["sampler.plugin=exp3", "sampler.params.gamma=0.3"])
    assert ok.params_of("sampler").gamma == 0.3
    with pytest.raises(ManifestError) as err:
        load_manifest(TINY, overrides=["sampler.plugin=exp3", "sampler.params.gama=0.3",
                                       "sampler.params.score=regret9"])
    assert sorted(err.value.problems) == [
        "sampler.params.gama: unknown field (did you mean 'gamma'?)",
        "sampler.params.score: unknown score 'regret9' (available: l1_value_loss, max_mc, positive_value_loss)",
    ]
    # A param of another sampler does not belong to this one.
    with pytest.raises(ManifestError, match=r"sampler.params.replay_prob: unknown field"):
        load_manifest(TINY, overrides=["sampler.plugin=exp3", "sampler.params.replay_prob=0.5"])


def test_plugin_sampler_trains_cartpole(exp3, stage_cache, tmp_path):
    from powerkit.pipeline import run_pipeline

    out = run_pipeline(load_manifest(TINY, overrides=["sampler.plugin=exp3"]), out=tmp_path / "exp3",
                       show_progress=False, cache=stage_cache)
    r = json.loads((out / "results.json").read_text())
    assert r["agent"]["sampler"] == "exp3" and r["agent"]["plugin"] == "ppo_rnn"
    assert r["eval"]["return_mean"] >= 100 and r["eval"]["return_mean"] >= 3 * r["eval"]["random_return_mean"]
    # The bandit really moved: its weights are no longer uniform.
    weights = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    last = [w for w in weights if w["stage"] == "agent"][-1]["sampler/weights"]
    assert max(last) - min(last) > 1e-3
