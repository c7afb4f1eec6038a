"""The user docs stay true to the code."""

from pathlib import Path

import pytest

from powerkit.docgen import render
from powerkit.registry import load_registry

ROOT = Path(__file__).parents[1]


def test_builtin_reference_in_manifest_docs_is_current():
    path = ROOT / "docs" / "manifest.md"
    text = path.read_text()
    assert render(text, load_registry()) == text, "run: python -m powerkit.docgen docs/manifest.md"


def test_readme_quick_start_and_ci_run_the_same_test_command():
    readme = (ROOT / "README.md").read_text().splitlines()
    [line] = [l for l in readme if "pytest" in l and l.startswith("python3 -m venv")]
    test_command = line.split(" && ", 2)[-1]  # after the venv's creation and activation
    assert test_command in (ROOT / ".ci" / "run").read_text()


def test_every_documented_experiment_manifest_validates():
    from powerkit.manifest import load_manifest

    for path in sorted((ROOT / "experiments").rglob("*.yaml")):
        load_manifest(path)


def doc_blocks(name: str, lang: str) -> list[tuple[str | None, str]]:
    """``(path, code)`` of a doc's ``lang`` code blocks, in order; ``path`` is the file a block
    is introduced as (a line `` `pkg/mod.py`: `` just before it), else None."""
    import re

    doc = (ROOT / "docs" / name).read_text()
    out = []
    for m in re.finditer(r"```(\w*)\n(.*?)```", doc, re.S):
        if m.group(1) != lang:
            continue
        before = doc[:m.start()].rstrip().splitlines()[-1]
        header = re.fullmatch(r"`([\w/]+\.py)`:", before.strip())
        out.append((header.group(1) if header else None, m.group(2)))
    return out


def test_writing_a_sampler_tutorial_code_works(tmp_path, monkeypatch):
    """The tutorial's samplers and their tests, run exactly as printed in the docs."""
    import sys

    blocks = doc_blocks("writing-a-sampler.md", "python")
    files = [(path, code) for path, code in blocks if path is not None]
    [test_code] = [code for path, code in blocks if path is None]
    assert [path for path, _ in files] == ["softmax_sampler/__init__.py", "softmax_sampler/round_robin.py"]
    for path, code in files:
        (tmp_path / path).parent.mkdir(exist_ok=True)
        (tmp_path / path).write_text(code)
    monkeypatch.syspath_prepend(str(tmp_path))
    for module in ("softmax_sampler", "softmax_sampler.round_robin"):
        monkeypatch.delitem(sys.modules, module, raising=False)
    namespace: dict = {}
    exec(compile(test_code, "writing-a-sampler.md", "exec"), namespace)
    tests = [name for name in namespace if name.startswith("test_")]
    assert "test_round_robin_takes_turns" in tests
    for name in tests:
        namespace[name]()
    # And they register through their hooks like any plugin, their "module:attribute"
    # factories resolving (next to the built-ins, whose score the softmax sampler builds).
    from powerkit import builtins
    from powerkit.registry import Registry
    from powerkit.samplers.base import Sampler

    registry = Registry()
    builtins.powerkit_register(registry)
    for module in ("softmax_sampler", "softmax_sampler.round_robin"):
        sys.modules[module].powerkit_register(registry)
    assert {"softmax", "round_robin"} <= set(registry.names("sampler"))
    assert registry.get("sampler", "round_robin").params.__name__ == "NoParams"
    for name in ("softmax", "round_robin"):
        sampler = registry.get("sampler", name).build()
        assert isinstance(sampler, Sampler) and (sampler.score is None) == (name == "round_robin")


def _pip_build(project_dir, wheel_dir):
    """``pip wheel`` of ``project_dir`` as a reinstall builds it: in its folder, no deps.

    Without build isolation where this environment can build (setuptools >= 68 and wheel:
    fast and offline), else in pip's isolated build env, as the README's test command does."""
    import importlib.metadata
    import importlib.util
    import subprocess
    import sys

    can_build_here = (int(importlib.metadata.version("setuptools").split(".")[0]) >= 68
                      and importlib.util.find_spec("wheel") is not None)
    isolation = ["--no-build-isolation"] if can_build_here else []
    return subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "--quiet",
                           "--wheel-dir", str(wheel_dir), str(project_dir)], capture_output=True, text=True)


@pytest.mark.parametrize("doc", ["writing-a-sampler.md", "plugins.md"])
def test_the_pyproject_template_installs_twice_in_a_row_after_a_run_in_its_folder(doc, tmp_path):
    """A run in the distribution's folder leaves `runs/` there; with the docs' template the
    next installs still work (setuptools' flat-layout discovery took `runs` for a package)."""
    import re
    import tomllib
    import zipfile

    [template] = [code for _, code in doc_blocks(doc, "toml") if "[project.entry-points.powerkit]" in code]
    config = tomllib.loads(template)
    packages = config["tool"]["setuptools"]["packages"]
    project = tmp_path / "dist"
    project.mkdir()
    (project / "pyproject.toml").write_text(template)
    for package in packages:
        (project / package).mkdir()
        (project / package / "__init__.py").write_text("")
    (project / "runs" / "tiny_cartpole" / "20250101-000000").mkdir(parents=True)  # as `powerkit run` leaves it
    (project / "runs" / "tiny_cartpole" / "20250101-000000" / "results.json").write_text("{}\n")
    for attempt in (1, 2):
        wheels = tmp_path / f"wheels{attempt}"
        proc = _pip_build(project, wheels)
        assert proc.returncode == 0, f"build {attempt}: {proc.stdout}{proc.stderr}"
        [wheel] = wheels.glob("*.whl")
        with zipfile.ZipFile(wheel) as z:
            names = z.namelist()
            [entry_points] = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
            eps = z.read(entry_points).decode()
        assert {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")} == set(packages)
        for ep, target in config["project"]["entry-points"]["powerkit"].items():
            assert re.search(rf"^{re.escape(ep)} = {re.escape(target)}$", eps, re.M), eps
