"""The plugin registry: built-ins, third-party distributions, duplicates and broken plugins.

Fake distributions are a ``NAME-VERSION.dist-info`` folder plus a module on ``sys.path``:
``importlib.metadata`` discovers them exactly as it would an installed wheel, so no pip.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from pydantic import BaseModel

from powerkit.manifest import ManifestError, load_manifest
from powerkit.registry import (
    KINDS,
    BrokenPlugin,
    PluginError,
    Registry,
    UnknownComponentError,
    load_registry,
)

BUILTINS = {
    ("env", "gymnax"), ("dataset", "curated"), ("dataset", "file"), ("world_model", "mlp"),
    ("sampler", "dr"), ("agent", "ppo_rnn"), ("evaluate", "real_env"),
    ("termination", "CartPole-v1"), ("network", "mlp"), ("network", "gru"),
}

UCB_PLUGIN = """
from pydantic import BaseModel, ConfigDict
from powerkit.hookspecs import hookimpl

class UCBParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    temperature: float = 1.0

@hookimpl
def powerkit_register(registry):
    registry.add("sampler", "ucb", params=UCBParams, factory="{module}:make",
                 description="Upper confidence bound over members.")
"""

MANIFEST = """
name: plugin-test
env: {plugin: gymnax}
dataset: {plugin: curated, params: {transitions: 2000}}
world_model: {plugin: mlp, params: {max_steps: 20}, ensemble: {members: 3}}
sampler: {plugin: SAMPLER, params: PARAMS}
agent: {plugin: ppo_rnn, params: {total_timesteps: 1000}}
evaluate: {plugin: real_env, params: {episodes: 5}}
"""


def write_dist(root: Path, dist: str, version: str, entry_points: dict[str, str],
               modules: dict[str, str]) -> None:
    """A fake installed distribution under ``root``: dist-info metadata plus its modules."""
    info = root / f"{dist.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
    eps = "".join(f"{name} = {target}\n" for name, target in entry_points.items())
    (info / "entry_points.txt").write_text(f"[powerkit]\n{eps}")
    for module, source in modules.items():
        (root / f"{module}.py").write_text(textwrap.dedent(source))


@pytest.fixture
def site(tmp_path, monkeypatch):
    """A folder on sys.path to put fake distributions in; their modules are forgotten after."""
    root = tmp_path / "site"
    root.mkdir()
    before = set(sys.modules)
    monkeypatch.syspath_prepend(str(root))
    yield root
    for name in set(sys.modules) - before:
        if name.startswith("pk_fake_"):
            del sys.modules[name]


def refresh() -> None:
    # Distributions are discovered through cached directory listings; files were just added.
    importlib.invalidate_caches()


def test_builtins_are_listed_with_the_powerkit_distribution():
    registry = load_registry()
    found = {(c.kind, c.name) for c in registry.components() if c.distribution == "powerkit"}
    assert BUILTINS <= found
    assert registry.get("sampler", "dr").version  # the installed powerkit's version
    assert registry.names("dataset") == ["curated", "file", "vd4rl"]
    kinds = [KINDS.index(c.kind) for c in registry.components()]
    assert kinds == sorted(kinds)
    assert registry.broken == []


def test_third_party_plugin_is_attributed_to_its_distribution(site):
    write_dist(site, "powerkit-ucb", "0.1", {"ucb": "pk_fake_ucb"},
               {"pk_fake_ucb": UCB_PLUGIN.format(module="pk_fake_ucb")})
    refresh()
    registry = load_registry()
    ucb = registry.get("sampler", "ucb")
    assert (ucb.distribution, ucb.version) == ("powerkit-ucb", "0.1")
    assert ucb.description == "Upper confidence bound over members."
    assert registry.get("sampler", "dr").distribution == "powerkit"
    assert {"dr", "ucb"} <= set(registry.names("sampler"))


def test_plugin_params_are_validated_in_a_manifest(site, tmp_path):
    write_dist(site, "powerkit-ucb", "0.1", {"ucb": "pk_fake_ucb2"},
               {"pk_fake_ucb2": UCB_PLUGIN.format(module="pk_fake_ucb2")})
    refresh()
    registry = load_registry()
    path = tmp_path / "m.yaml"
    path.write_text(MANIFEST.replace("SAMPLER", "ucb").replace("PARAMS", "{temprature: 2}"))
    with pytest.raises(ManifestError) as err:
        load_manifest(path, registry=registry)
    assert err.value.problems == [
        "sampler.params.temprature: unknown field (did you mean 'temperature'?)"
    ]
    path.write_text(MANIFEST.replace("SAMPLER", "ucb").replace("PARAMS", "{}"))
    ok = load_manifest(path, ["sampler.params.temperature=2"], registry=registry)
    assert ok.params_of("sampler").temperature == 2.0
    assert ok.components["sampler"].distribution == "powerkit-ucb"


def test_duplicate_name_across_distributions_names_both(site):
    write_dist(site, "dist-a", "0.1", {"a": "pk_fake_dup_a"},
               {"pk_fake_dup_a": UCB_PLUGIN.format(module="pk_fake_dup_a")})
    write_dist(site, "dist-b", "1.0", {"b": "pk_fake_dup_b"},
               {"pk_fake_dup_b": UCB_PLUGIN.format(module="pk_fake_dup_b")})
    refresh()
    with pytest.raises(PluginError, match=r"sampler 'ucb' is registered by both "
                                          r"'dist-a 0.1' and 'dist-b 1.0'"):
        load_registry()


def test_duplicate_of_a_builtin_names_powerkit(site):
    write_dist(site, "shadow", "2.0", {"shadow": "pk_fake_shadow"}, {"pk_fake_shadow": """
        from powerkit.samplers.params import DRParams
        from powerkit.hookspecs import hookimpl

        @hookimpl
        def powerkit_register(registry):
            registry.add("sampler", "dr", params=DRParams, factory="x:y")
        """})
    refresh()
    with pytest.raises(PluginError, match=r"sampler 'dr' is registered by both 'powerkit [^']+' "
                                          r"and 'shadow 2.0'"):
        load_registry()


def test_broken_plugin_is_reported_and_the_others_still_load(site):
    write_dist(site, "powerkit-bad", "0.1", {"bad": "pk_fake_bad"}, {"pk_fake_bad": "import nope\n"})
    write_dist(site, "powerkit-ucb", "0.1", {"ucb": "pk_fake_ucb3"},
               {"pk_fake_ucb3": UCB_PLUGIN.format(module="pk_fake_ucb3")})
    refresh()
    registry = load_registry()
    assert registry.broken == [BrokenPlugin(
        "bad", "powerkit-bad", "0.1", "ModuleNotFoundError: No module named 'nope'"
    )]
    assert registry.broken[0].message == (
        "plugin entry point 'bad' from distribution 'powerkit-bad 0.1' failed to import: "
        "ModuleNotFoundError: No module named 'nope'"
    )
    assert registry.get("sampler", "ucb").distribution == "powerkit-ucb"
    assert BUILTINS <= {(c.kind, c.name) for c in registry.components()}
    with pytest.raises(UnknownComponentError) as err:
        registry.get("sampler", "plr_v9")
    assert "unknown sampler 'plr_v9' (available: dr, " in str(err.value) and ", ucb" in str(err.value)
    assert registry.broken[0].message in str(err.value)


def test_plugin_whose_hook_raises_is_broken_and_its_partial_adds_dropped(site):
    write_dist(site, "half", "0.3", {"half": "pk_fake_half"}, {"pk_fake_half": """
        from powerkit.samplers.params import DRParams
        from powerkit.hookspecs import hookimpl

        @hookimpl
        def powerkit_register(registry):
            registry.add("sampler", "first", params=DRParams, factory="x:y")
            raise RuntimeError("boom")
        """})
    refresh()
    registry = load_registry()
    assert "first" not in registry.names("sampler")
    [broken] = registry.broken
    assert (broken.entry_point, broken.distribution, broken.error) == ("half", "half", "RuntimeError: boom")
    assert "failed in powerkit_register: RuntimeError: boom" in broken.message


def test_misspelled_hook_is_reported_not_silently_ignored(site):
    write_dist(site, "typo", "0.1", {"typo": "pk_fake_typo"}, {"pk_fake_typo": """
        from powerkit.hookspecs import hookimpl

        @hookimpl
        def powerkit_regster(registry):
            pass
        """})
    refresh()
    [broken] = load_registry().broken
    assert "unknown hook(s): powerkit_regster" in broken.message


def test_manifest_naming_a_broken_plugin_fails_with_its_message(tmp_path):
    # End to end, in a fresh interpreter: `powerkit validate` as a user would run it.
    site = tmp_path / "site"
    write_dist(site, "powerkit-bad", "0.1", {"bad": "pk_fake_bad_cli"},
               {"pk_fake_bad_cli": "import nope\n"})
    path = tmp_path / "m.yaml"
    path.write_text(MANIFEST.replace("SAMPLER", "ucb").replace("PARAMS", "{}"))
    env = {**os.environ, "PYTHONPATH": str(site)}
    proc = subprocess.run(
        [sys.executable, "-c", "import sys; from powerkit.cli import main; sys.exit(main(sys.argv[1:]))",
         "validate", str(path)],
        capture_output=True, text=True, env=env, timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert "sampler.plugin: unknown sampler 'ucb' (available: dr, " in proc.stderr
    assert (
        "; plugin entry point 'bad' from "
        "distribution 'powerkit-bad 0.1' failed to import: ModuleNotFoundError: No module named 'nope'"
    ) in proc.stderr


def test_duplicate_names_make_every_command_exit_1(tmp_path):
    site = tmp_path / "site"
    for dist in ("dist-a", "dist-b"):
        module = f"pk_fake_cli_{dist[-1]}"
        write_dist(site, dist, "0.1", {dist: module}, {module: UCB_PLUGIN.format(module=module)})
    env = {**os.environ, "PYTHONPATH": str(site)}
    proc = subprocess.run(
        [sys.executable, "-c", "import sys; from powerkit.cli import main; sys.exit(main(sys.argv[1:]))",
         "plugins"],
        capture_output=True, text=True, env=env, timeout=60,
    )
    assert proc.returncode == 1
    assert proc.stderr == "error: sampler 'ucb' is registered by both 'dist-a 0.1' and 'dist-b 0.1'\n"


class _P(BaseModel):
    x: int = 0


def test_add_rejects_unknown_kinds_and_bad_factories():
    registry = Registry()
    with pytest.raises(PluginError, match="unknown kind"):
        registry.add("optimizer", "adam", params=_P, factory="m:f")
    with pytest.raises(PluginError, match="module:attribute"):
        registry.add("sampler", "s", params=_P, factory="no_colon")
    with pytest.raises(PluginError, match="BaseModel"):
        registry.add("sampler", "s", params=dict, factory="m:f")  # type: ignore[arg-type]
    with registry.attribute_to("mine", "1.2"):
        component = registry.add("score", "maxmc", params=_P, factory="m:f")
    assert component.source == "mine 1.2"
    assert registry.components("score") == [component]
    with pytest.raises(UnknownComponentError, match=r"unknown agent 'cql' \(available: none\)"):
        registry.get("agent", "cql")


def test_component_load_imports_lazily_and_names_the_culprit():
    registry = Registry()
    with registry.attribute_to("mine", "1.2"):
        good = registry.add("score", "dumps", params=_P, factory="json:dumps")
        bad = registry.add("score", "gone", params=_P, factory="pk_fake_missing_mod:make")
        direct = registry.add("score", "direct", params=_P, factory=len)
    import json

    assert good.load() is json.dumps
    assert direct.load() is len
    with pytest.raises(PluginError) as err:
        bad.load()
    message = str(err.value)
    assert "score 'gone'" in message and "'mine 1.2'" in message
    assert "ModuleNotFoundError" in message and "pk_fake_missing_mod" in message


def test_builtins_load_even_without_an_installed_entry_point(monkeypatch):
    # A source checkout that was never `pip install`ed has no entry-point metadata.
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda **kw: [])
    registry = load_registry()
    assert BUILTINS <= {(c.kind, c.name) for c in registry.components()}
    assert registry.get("agent", "ppo_rnn").distribution == "powerkit"


def test_requires_is_for_agents_only_and_names_known_needs():
    registry = Registry()
    with registry.attribute_to("test-dist"):
        with pytest.raises(PluginError, match=r"sampler 'picky': only agents declare requires"):
            registry.add("sampler", "picky", params=_P, factory="m:f", requires={"dataset"})
        with pytest.raises(PluginError, match=r"agent 'a': unknown requires \['replay_buffer'\] "
                                              r"\(choose from: dataset, world_models, sampler, real_env\)"):
            registry.add("agent", "a", params=_P, factory="m:f", requires={"dataset", "replay_buffer"})
        with pytest.raises(PluginError, match=r"requires with 'sampler' needs 'world_models' too"):
            registry.add("agent", "b", params=_P, factory="m:f", requires={"dataset", "sampler"})
        assert registry.names("agent") == [] and registry.names("sampler") == []  # nothing half-added
        power = registry.add("agent", "power", params=_P, factory="m:f")
        offline = registry.add("agent", "offline", params=_P, factory="m:f", requires=["dataset", "real_env"])
        score = registry.add("score", "s", params=_P, factory="m:f")
    assert power.requires == {"dataset", "world_models", "sampler"}  # the default: a POWER agent
    assert offline.requires == {"dataset", "real_env"}
    assert score.requires == frozenset()
    assert load_registry().get("agent", "ppo_rnn").requires == {"dataset", "world_models", "sampler"}


def test_component_build_passes_the_registry_only_to_factories_that_take_it():
    registry = load_registry()
    calls = []

    def with_registry(params, registry):
        calls.append(("with", params, registry))
        return "built-with"

    def without_registry(params):
        calls.append(("without", params))
        return "built-without"

    with registry.attribute_to("test-dist"):
        a = registry.add("score", "takes_registry", params=_P, factory=with_registry)
        b = registry.add("score", "plain", params=_P, factory=without_registry)
    assert a.registry is registry and b.registry is registry
    assert a.build(_P(x=2)) == "built-with"
    assert b.build() == "built-without"  # no params: the params model's defaults
    assert calls == [("with", _P(x=2), registry), ("without", _P())]
    # A built-in factory that takes `registry` (PLR looks its score up there) gets this one:
    # a score known only to this registry is found, by validation (its context) and by PLR.
    from powerkit.samplers.params import PLRParams

    def my_score(rollout, num_levels):
        return rollout.advantage

    with registry.attribute_to("test-dist"):
        registry.add("score", "mine", params=_P, factory=lambda params: my_score)
    with pytest.raises(ValueError, match="unknown score 'mine'"):
        PLRParams(score="mine")  # the process-wide registry has no such score
    params = PLRParams.model_validate({"score": "mine"}, context={"registry": registry})
    assert registry.get("sampler", "plr").build(params).score is my_score


def test_no_import_circle_between_registry_builtins_and_params():
    """registry → builtins → params → config must not lead back to the registry at import:
    each module imports in a fresh interpreter with nothing of the others loaded first."""
    import subprocess
    import sys

    for module, must_not_load in [("powerkit.config", "powerkit.registry"),
                                  ("powerkit.samplers.params", "powerkit.registry"),
                                  ("powerkit.builtins", "powerkit.registry"),
                                  ("powerkit.registry", "powerkit.builtins")]:
        code = f"import sys, {module}; print({must_not_load!r} in sys.modules)"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
        assert out.strip() == "False", f"importing {module} loads {must_not_load}"
