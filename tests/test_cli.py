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
world_model: {plugin: mlp, params: {max_steps: 20}, ensemble: {members: 3}}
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
    path.write_text(VALID.replace("plugin: dr", "plugin: plr_v9").replace("max_steps: 20", "max_stesp: 20"))
    return str(path)


def test_validate_ok(good, capsys):
    assert main(["validate", good]) == 0
    out, err = capsys.readouterr()
    assert out == f"{good}: ok\n" and err == ""


def test_validate_reports_every_problem_and_exits_2(good, bad, capsys):
    assert main(["validate", good, bad]) == 2
    out, err = capsys.readouterr()
    assert out == f"{good}: ok\n"
    # Each problem as compilers print them: FILE:LINE:COLUMN: PATH: MESSAGE.
    assert err.splitlines() == [
        f"{bad}: 2 problem(s)",
        f"{bad}:4:37: world_model.params.max_stesp: unknown field (did you mean 'max_steps'?)",
        f"{bad}:5:19: sampler.plugin: unknown sampler 'plr_v9' (available: {', '.join(get_registry().names('sampler'))})",
    ]


def test_validate_applies_set_overrides(good, capsys):
    assert main(["validate", good, "--set", "agent.params.lr=0.001", "--set", "seed=2"]) == 0
    assert main(["validate", good, "--set", "agent.params.lr=-1"]) == 2
    err = capsys.readouterr().err
    assert "agent.params.lr: Input should be greater than 0" in err
    # The value is the override's, not the file's: the override is named instead of a line.
    assert err.splitlines()[-1] == (
        f"{good}: agent.params.lr: Input should be greater than 0 (got -1) (override agent.params.lr=-1)")


def test_validate_takes_key_value_positionals_as_run_does(good, capsys):
    # A run's command line validates as written: KEY=VALUE is an override, not a missing file.
    assert main(["validate", good, "agent.params.lr=0.001", "seed=2"]) == 0
    assert main(["validate", good, "--format", "text", "agent.params.lr=-1"]) == 2
    err = capsys.readouterr().err
    assert "no such manifest file" not in err
    assert err.splitlines()[-1] == (
        f"{good}: agent.params.lr: Input should be greater than 0 (got -1) (override agent.params.lr=-1)")
    assert main(["validate", "seed=2"]) == 2
    assert "give at least one MANIFEST" in capsys.readouterr().err


def test_validate_missing_file(tmp_path, capsys):
    path = str(tmp_path / "nope.yaml")
    assert main(["validate", path]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"{path}: 1 problem(s)", f"{path}: no such manifest file"
    ]


def test_validate_does_not_import_jax(good, bad):
    code = (
        "import sys; from powerkit.cli import main; rc = main(['validate', *sys.argv[1:]]); "
        "assert 'jax' not in sys.modules, 'validate imported jax'; sys.exit(rc)"
    )
    proc = subprocess.run([sys.executable, "-c", code, good], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"{good}: ok"
    # Neither do the CI formats, on a manifest with problems.
    proc = subprocess.run([sys.executable, "-c", code, good, bad, "--format", "github"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout.startswith(f"::error file={bad.replace(':', '%3A')},line=4,col=37::")


# --- CI formats, --strict, the pre-commit hook ----------------------------------------

# bc learns from the dataset alone: the world_model and sampler sections are warnings.
WARNS = VALID.replace("agent: {plugin: ppo_rnn, params: {total_timesteps: 1000}}", "agent: {plugin: bc}")


@pytest.fixture
def warns(tmp_path):
    path = tmp_path / "warns.yaml"
    path.write_text(WARNS)
    return str(path)


def test_validate_json_format(good, bad, warns, capsys):
    assert main(["validate", good, bad, warns, "--format", "json", "--set", "seed=5"]) == 2
    out, err = capsys.readouterr()
    assert err == ""
    report = json.loads(out)  # stdout is the one JSON document
    assert (report["version"], report["ok"], report["strict"]) == (1, False, False)
    assert report["manifests"] == [
        {"file": good, "ok": True, "cells": 1, "errors": 0, "warnings": 0},
        {"file": bad, "ok": False, "cells": 1, "errors": 2, "warnings": 0},
        {"file": warns, "ok": True, "cells": 1, "errors": 0, "warnings": 2},
    ]
    max_stesp, plugin, wm, sampler = report["problems"]
    assert max_stesp == {
        "file": bad, "line": 4, "column": 37, "path": "world_model.params.max_stesp",
        "message": "unknown field (did you mean 'max_steps'?)", "severity": "error",
        "override": None, "cell": None,
    }
    assert (plugin["line"], plugin["column"], plugin["path"], plugin["severity"]) == (5, 19, "sampler.plugin", "error")
    assert plugin["message"].startswith("unknown sampler 'plr_v9' (available: ")
    assert {k: wm[k] for k in ("file", "line", "column", "path", "severity")} == {
        "file": warns, "line": 4, "column": 1, "path": "world_model", "severity": "warning"}
    assert wm["message"] == "agent 'bc' does not use world models (it requires: dataset); the section is ignored"
    assert (sampler["line"], sampler["path"]) == (5, "sampler")
    # Positions omitted for an override's value; a swept value names its cell.
    assert main(["validate", good, "--format", "json", "--set", "agent.params.lr=-1"]) == 2
    [problem] = json.loads(capsys.readouterr().out)["problems"]
    assert (problem["line"], problem["column"], problem["override"]) == (None, None, "agent.params.lr=-1")
    sweep = Path(good).with_name("sweep.yaml")
    sweep.write_text(VALID + "sweep:\n  evaluate.params.episodes: [5, 0]\n")
    assert main(["validate", str(sweep), "--format", "json"]) == 2
    report = json.loads(capsys.readouterr().out)
    assert report["manifests"][0]["cells"] == 2
    [problem] = report["problems"]
    assert (problem["line"], problem["column"], problem["path"]) == (9, 33, "evaluate.params.episodes")
    assert problem["cell"] == {"id": "episodes=0", "values": {"evaluate.params.episodes": 0}}


def test_validate_github_format(good, bad, warns, capsys):
    assert main(["validate", good, bad, warns, "--format", "github", "--set", "seed=x"]) == 2
    out, err = capsys.readouterr()
    assert err == ""
    lines = out.splitlines()
    esc = bad.replace(":", "%3A").replace(",", "%2C")  # a property value escapes : and ,
    assert f"::error file={esc},line=4,col=37::world_model.params.max_stesp: unknown field (did you mean 'max_steps'?)" in lines
    assert any(line.startswith(f"::error file={esc},line=5,col=19::sampler.plugin: unknown sampler 'plr_v9'")
               for line in lines)
    # An override's problem is an annotation on the file, without a line.
    seed = "seed: Input should be a valid integer, unable to parse string as an integer (got 'x') (override seed=x)"
    assert f"::error file={good.replace(':', '%3A')}::{seed}" in lines
    assert lines[-1] == "powerkit validate: 3 manifest(s), 5 error(s), 0 warning(s)"
    assert main(["validate", warns, "--format", "github"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == (f"::warning file={warns.replace(':', '%3A')},line=4,col=1::world_model: agent 'bc' "
                        "does not use world models (it requires: dataset); the section is ignored")
    assert [line.split(" ", 1)[0] for line in lines[:2]] == ["::warning", "::warning"]


def test_github_annotations_name_files_relative_to_the_checkout(good, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    Path("m.yaml").write_text(Path(good).read_text().replace("episodes: 5", "episodes: 0%"))
    assert main(["validate", str(tmp_path / "m.yaml"), "--format", "github"]) == 2
    line = capsys.readouterr().out.splitlines()[0]
    assert line.startswith("::error file=m.yaml,line=7,col=49::evaluate.params.episodes: ")
    assert "'0%25'" in line  # the message escapes %


def test_warnings_pass_unless_strict(warns, capsys):
    assert main(["validate", warns]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert out.splitlines() == [
        f"{warns}: ok",
        (f"{warns}:4:1: warning: world_model: agent 'bc' does not use world models (it requires: dataset); "
         "the section is ignored"),
        f"{warns}:5:1: warning: sampler: agent 'bc' does not use sampler (it requires: dataset); the section is ignored",
    ]
    assert main(["validate", warns, "--strict"]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.splitlines()[0] == f"{warns}: 2 problem(s)"
    assert err.splitlines()[1].startswith(f"{warns}:4:1: warning: world_model: ")
    assert main(["validate", warns, "--strict", "--format", "json"]) == 2
    report = json.loads(capsys.readouterr().out)
    assert (report["ok"], report["strict"], report["manifests"][0]["ok"]) == (False, True, False)
    assert {p["severity"] for p in report["problems"]} == {"warning"}  # still warnings, but they fail
    assert main(["validate", warns, "--strict", "--format", "github"]) == 2
    assert capsys.readouterr().out.splitlines()[-1].endswith("(--strict: warnings fail)")


def test_pre_commit_hook_runs_validate_in_the_users_environment_on_manifests():
    import re

    import yaml

    root = Path(__file__).parents[1]
    [hook] = yaml.safe_load((root / ".pre-commit-hooks.yaml").read_text())
    assert (hook["id"], hook["entry"], hook["language"]) == ("powerkit-validate", "powerkit validate", "system")
    files = re.compile(hook["files"])
    manifests = [str(p.relative_to(root)) for p in (root / "experiments").rglob("*.yaml")]
    assert manifests and all(files.search(m) for m in manifests)
    for other in (".pre-commit-config.yaml", ".github/workflows/ci.yml", "docs/mkdocs.yml", "README.md",
                  "experiments/notes.md", "myexperiments/x.yaml"):
        assert not files.search(other), other
    assert files.search("sub/experiments/x.yml")


@pytest.fixture
def fake_pipeline(monkeypatch, tmp_path):
    """Stands in for powerkit.pipeline (JAX work, tested elsewhere); records its calls."""
    calls = []

    def run_pipeline(resolved, out=None, cache=None, sweep=None, rerun=None):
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
    err = capsys.readouterr().err
    assert f"{bad}: 2 problem(s)" in err
    assert f"{bad}:4:37: world_model.params.max_stesp: unknown field" in err.splitlines()[1]  # as validate prints it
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


def test_ci_docs_show_the_json_shape_and_the_hooks_pattern(good, bad, capsys):
    import re

    import yaml

    root = Path(__file__).parents[1]
    doc = (root / "docs" / "manifest.md").read_text()
    section = doc.split("## Validating manifests in CI", 1)[1].split("\n## ", 1)[0]
    [documented] = [json.loads(b) for b in re.findall(r"```json\n(.*?)```", section, re.DOTALL)]
    assert main(["validate", good, bad, "--format", "json", "--set", "seed=1"]) == 2
    actual = json.loads(capsys.readouterr().out)
    assert documented.keys() == actual.keys()
    assert documented["manifests"][0].keys() == actual["manifests"][0].keys()
    assert all(p.keys() == actual["problems"][0].keys() for p in documented["problems"])
    [hook] = yaml.safe_load((root / ".pre-commit-hooks.yaml").read_text())
    assert section.count(hook["files"]) >= 3  # the CI snippet, the hook's description, the local hook
