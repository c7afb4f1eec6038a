"""The pluggy hook specifications of powerkit.

A plugin distribution declares an entry point in the ``powerkit`` group that points at a
module (or object) implementing these hooks. Built-in components use the same hook.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:
    from powerkit.registry import Registry

PROJECT_NAME = "powerkit"

hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def powerkit_register(registry: "Registry") -> None:
    """Add components to ``registry`` with ``registry.add(kind, name, params=..., factory=...)``."""
