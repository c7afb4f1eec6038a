"""The user docs stay true to the code."""

from pathlib import Path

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


def test_writing_a_sampler_tutorial_code_works(tmp_path, monkeypatch):
    """The tutorial's sampler and its tests, run exactly as printed in the docs."""
    import re
    import sys

    doc = (ROOT / "docs" / "writing-a-sampler.md").read_text()
    blocks = [b for lang, b in re.findall(r"```(\w*)\n(.*?)```", doc, re.S) if lang == "python"]
    sampler_code, test_code = blocks
    (tmp_path / "softmax_sampler").mkdir()
    (tmp_path / "softmax_sampler" / "__init__.py").write_text(sampler_code)
    monkeypatch.syspath_prepend(str(tmp_path))
    namespace: dict = {}
    exec(compile(test_code, "writing-a-sampler.md", "exec"), namespace)
    for name, fn in namespace.items():
        if name.startswith("test_"):
            fn()
    # And it registers through the hook like any plugin.
    from powerkit.registry import Registry

    registry = Registry()
    sys.modules["softmax_sampler"].powerkit_register(registry)
    assert registry.names("sampler") == ["softmax"]
