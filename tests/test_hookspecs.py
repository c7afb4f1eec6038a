"""Every hook is documented and exercised (the pytest / tox / datasette convention)."""

from __future__ import annotations

import inspect

from powerkit import hookspecs
from powerkit.registry import load_registry

SPECS = [
    obj for _, obj in inspect.getmembers(hookspecs, inspect.isfunction)
    if hasattr(obj, f"{hookspecs.PROJECT_NAME}_spec")
]


def test_there_are_hookspecs():
    assert "powerkit_register" in {spec.__name__ for spec in SPECS}


def test_every_hookspec_has_a_docstring():
    for spec in SPECS:
        assert (spec.__doc__ or "").strip(), f"hookspec {spec.__name__} has no docstring"


def test_every_hookspec_is_implemented_by_a_registered_plugin():
    pm = load_registry().plugin_manager
    assert pm is not None
    for spec in SPECS:
        impls = getattr(pm.hook, spec.__name__).get_hookimpls()
        assert impls, f"no registered plugin implements {spec.__name__}"
