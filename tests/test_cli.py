"""The `powerkit` command: exit codes and output a user (or a script) relies on."""

from __future__ import annotations

import json
import subprocess
import sys
import types
from pathlib import Path

import pytest

from powerkit.cli import main
from powerkit.registry import get_registry
from powerkit.errors import PowerkitError

VALID = """\
name: tiny-cartpole
env: {plugin: gymnax, params: {env_id: CartPole-v1}}
dataset: {plugin: curated, params: {transitions: 2000}}
world_model: {plugin: mlp, params: {epochs: 1}, ensemble: {members: 3}}
sampler: {plugin: dr}
agent: {plugin: ppo_rnn, params: {total_timesteps: 1000}}
evaluate: {plugin: real_env, params: {episodes: 5}}
"""


@pytest.fixture
def good(tmp_path):
    path = tmp_path / "good.yaml"
    path.write_text(VALID)
    return str(path)


@pytest.fixture
def bad(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(VALID.replace("plugin: dr", "plugin: plr_v9").replace("epochs: 1", "epocs: 1"))
    return str(path)


def test_validate_ok(good, capsys):
    assert main(["validate", good]) == 0
    out, err = capsys.readouterr()
    assert out == f"{good}: ok\n" and err == ""


def test_validate_reports_every_problem_and_exits_2(good, bad, capsys):
    assert main(["validate", good, bad]) == 2
    out, err = capsys.readouterr()
    assert out == f"{good}: ok\n"
    assert err.splitlines() == [
        f"{bad}: 2 problem(s)",
        "world_model.params.epocs: unknown field (did you mean 'epochs'?)",
        f"sampler.plugin: unknown sampler 'plr_v9' (available: {', '.join(get_registry().names('sampler'))})",
    ]


def test_validate_applies_set_overrides(good, capsys):
    assert main(["validate", good, "--set", "agent.params.lr=0.001", "--set", "seed=2"]) == 0
    assert main(["validate", good, "--set", "agent.params.lr=-1"]) == 2
    err = capsys.readouterr().err
    assert "agent.params.lr: Input should be greater than 0" in err


def test_validate_missing_file(tmp_path, capsys):
    path = str(tmp_path / "nope.yaml")
    assert main(["validate", path]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"{path}: 1 problem(s)", f"{path}: no such manifest file"
    ]


def test_validate_does_not_import_jax(good):
    code = (
        "import sys; from powerkit.cli import main; rc = main(['validate', sys.argv[1]]); "
        "assert 'jax' not in sys.modules, 'validate imported jax'; sys.exit(rc)"
    )
    proc = subprocess.run([sys.executable, "-c", code, good], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"{good}: ok"


@pytest.fixture
def fake_pipeline(monkeypatch, tmp_path):
    """Stands in for powerkit.pipeline (JAX work, tested elsewhere); records its calls."""
    calls = []

    def run_pipeline(resolved, out=None, cache=None):
        calls.append((resolved, out, cache))
        if resolved.manifest.seed == 13:
            raise PowerkitError("dataset file missing.npz not found")
        return tmp_path / "runs" / resolved.manifest.name / "run-1"

    monkeypatch.setitem(sys.modules, "powerkit.pipeline",
                        types.SimpleNamespace(run_pipeline=run_pipeline))
    return calls


def test_run_prints_the_run_directory(good, fake_pipeline, tmp_path, capsys):
    assert main(["run", good, "--out", str(tmp_path / "o"), "agent.params.lr=1e-3"]) == 0
    [(resolved, out, cache)] = fake_pipeline
    assert resolved.params_of("agent").lr == pytest.approx(1e-3)
    assert out == tmp_path / "o" and str(cache) == "runs/.cache"
    assert capsys.readouterr().out.strip() == str(tmp_path / "runs" / "tiny-cartpole" / "run-1")
    assert main(["run", good, "--no-cache"]) == 0
    assert fake_pipeline[-1][2] is None


def test_run_takes_a_saved_sweep_cell_manifest_whose_path_holds_an_equals_sign(good, fake_pipeline, tmp_path):
    cell = tmp_path / "study" / "sampler=dr,ratio=5" / "manifest.yaml"
    cell.parent.mkdir(parents=True)
    cell.write_text(Path(good).read_text())
    assert main(["run", str(cell), "seed=2", "--out", str(tmp_path / "o")]) == 0
    [(resolved, _, _)] = fake_pipeline
    assert resolved.manifest.seed == 2  # the file ran, and seed=2 stayed an override


def test_run_with_an_invalid_manifest_exits_2_without_running(bad, good, tmp_path, fake_pipeline, capsys):
    bad2 = tmp_path / "bad2.yaml"
    bad2.write_text(Path(good).read_text().replace("episodes: 5", "episodes: many"))
    assert main(["run", bad, "seed=1"]) == 2
    assert f"{bad}: 2 problem(s)" in capsys.readouterr().err
    assert fake_pipeline == []
    # A study of several manifests reports every bad one, as validate does.
    assert main(["run", bad, good, str(bad2), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: 2 problem(s)" in err and f"{bad2}: 1 problem(s)" in err and str(good) not in err
    assert fake_pipeline == []


def test_run_reports_a_powerkit_error_without_traceback(good, fake_pipeline, capsys):
    assert main(["run", good, "seed=13"]) == 1
    err = capsys.readouterr().err
    assert err == "error: dataset file missing.npz not found\n"


def test_plugins_json_lists_builtins_with_distribution(capsys):
    assert main(["plugins", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert listing["broken"] == []
    rows = {(c["kind"], c["name"], c["distribution"]) for c in listing["components"]}
    assert ("sampler", "dr", "powerkit") in rows
    assert set(listing["components"][0]) == {"kind", "name", "distribution", "version", "description"}


def test_plugins_table(capsys):
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    for word in ("kind", "distribution", "ppo_rnn", "real_env", "powerkit"):
        assert word in out


def test_schema_is_json_with_plugin_enums(capsys):
    assert main(["schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert "dr" in schema["properties"]["sampler"]["properties"]["plugin"]["enum"]


def test_usage_error_exits_2(good, capsys):
    for argv in (["validate"], ["validate", good, "--bogus"], ["schema", "extra"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
