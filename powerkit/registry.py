"""The registry of named components, filled by plugins through the ``powerkit_register`` hook.

Built-ins and third-party distributions are loaded the same way: every entry point in the
``powerkit`` group is imported, registered with a pluggy ``PluginManager`` and its hook is
called with the :class:`Registry`. Nothing here imports JAX; a component's factory is a
``"module:attr"`` string that is imported only by :meth:`Component.load`.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import importlib.metadata
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import pluggy
from pydantic import BaseModel

from powerkit import hookspecs
from powerkit.errors import PowerkitError

KINDS = ("env", "termination", "reward_term", "dataset", "world_model", "sampler", "score", "network", "agent", "evaluate")

# What an agent may need the pipeline to provide (``registry.add("agent", ..., requires=...)``).
AGENT_NEEDS = ("dataset", "world_models", "sampler", "real_env")
# An agent registered without ``requires`` is a POWER agent: it trains in the world models.
POWER_AGENT_NEEDS = frozenset({"dataset", "world_models", "sampler"})

# Where an `add` made outside any plugin's hook (tests, notebooks) is attributed.
UNKNOWN_DISTRIBUTION = "unknown"


class PluginError(PowerkitError):
    """A plugin or component is missing, duplicated, malformed or fails to import."""


class DuplicateComponentError(PluginError):
    """Two registrations of the same (kind, name)."""


class UnknownComponentError(PluginError):
    """``Registry.get`` of a name nobody registered; the message lists what is available."""

    def __init__(self, kind: str, name: str, available: list[str], broken: list[BrokenPlugin]):
        self.kind, self.name = kind, name
        self.available, self.broken = list(available), list(broken)
        message = f"unknown {kind} '{name}' (available: {', '.join(available) or 'none'})"
        # A typo and a plugin that failed to import look the same from the manifest's side,
        # so the broken plugins are named here: one of them may be the one the user meant.
        for b in broken:
            message += f"; {b.message}"
        super().__init__(message)


def _label(distribution: str, version: str) -> str:
    return f"{distribution} {version}" if version else distribution


@dataclass(frozen=True)
class BrokenPlugin:
    """An entry point that failed to import, register or run its hook."""

    entry_point: str
    distribution: str
    version: str
    error: str  # "ExceptionType: message"
    phase: str = "import"  # "import", "register" or "hook"

    @property
    def message(self) -> str:
        what = {
            "import": "failed to import",
            "register": "failed to register",
            "hook": "failed in powerkit_register",
        }.get(self.phase, f"failed ({self.phase})")
        return (
            f"plugin entry point '{self.entry_point}' from distribution "
            f"'{_label(self.distribution, self.version)}' {what}: {self.error}"
        )


def _import_object(spec: str) -> Any:
    # Not cached beyond Python's module cache: the attribute is looked up at each load, so
    # what a run uses is what the module holds now.
    module_name, _, attr = spec.partition(":")
    obj: Any = importlib.import_module(module_name)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


@dataclass(frozen=True)
class Component:
    """One named thing a manifest can ask for: its params model and how to build it."""

    kind: str
    name: str
    params: type[BaseModel]
    factory: str | Callable[..., Any]
    distribution: str = UNKNOWN_DISTRIBUTION
    version: str = ""
    description: str = ""
    # Agents only: the stages the pipeline must run for it (a subset of AGENT_NEEDS).
    requires: frozenset[str] = frozenset()
    # The registry this component was added to: factories that take ``registry`` get it.
    registry: "Registry | None" = field(default=None, compare=False, repr=False)

    @property
    def source(self) -> str:
        """``"distribution version"``, as shown in messages."""
        return _label(self.distribution, self.version)

    def load(self) -> Callable[..., Any]:
        """Import and return the factory."""
        if callable(self.factory):
            return self.factory
        try:
            return _import_object(self.factory)
        except Exception as e:
            raise PluginError(
                f"cannot load {self.kind} '{self.name}' from distribution '{self.source}': "
                f"factory '{self.factory}' failed to import: {type(e).__name__}: {e}"
            ) from e

    def build(self, params: BaseModel | None = None) -> Any:
        """Load the factory and call it with ``params`` (default: the params model's defaults).

        A factory that declares a ``registry`` parameter also gets the registry this
        component came from, so it looks up other components (a sampler's score) there and
        not in a process-global one; factories written before that (``make(params)``) work as
        they are.
        """
        factory = self.load()
        params = self.params() if params is None else params
        if _takes_registry(factory):
            return factory(params, registry=self.registry)
        return factory(params)


def _takes_registry(factory: Callable[..., Any]) -> bool:
    try:
        return "registry" in inspect.signature(factory).parameters
    except (TypeError, ValueError):  # builtins and some C callables have no signature
        return False


class Registry:
    """Named components per kind. Filled by :func:`load_registry`; see ``docs/plugins.md``."""

    def __init__(self) -> None:
        self._components: dict[tuple[str, str], Component] = {}
        self.broken: list[BrokenPlugin] = []
        self.plugin_manager: pluggy.PluginManager | None = None
        self._source = (UNKNOWN_DISTRIBUTION, "")
        self._added: list[tuple[str, str]] | None = None

    @contextmanager
    def attribute_to(self, distribution: str, version: str = "") -> Iterator[list[tuple[str, str]]]:
        """Attribute every ``add`` inside the block to ``distribution``; yields the keys added."""
        saved = self._source, self._added
        self._source, self._added = (distribution, version), []
        try:
            yield self._added
        finally:
            self._source, self._added = saved

    def add(
        self,
        kind: str,
        name: str,
        *,
        params: type[BaseModel],
        factory: str | Callable[..., Any],
        description: str = "",
        requires: Iterable[str] | None = None,
    ) -> Component:
        """Register a component. ``factory`` is ``"module:attr"`` (preferred: imported lazily)
        or a callable; ``params`` is the pydantic model that validates its manifest params.

        ``requires`` (agents only) names what the agent needs from the pipeline, a subset of
        ``dataset``, ``world_models``, ``sampler`` and ``real_env``; an agent registered
        without it is a POWER agent (``dataset``, ``world_models``, ``sampler``)."""
        distribution, version = self._source
        where = _label(distribution, version)
        if kind not in KINDS:
            raise PluginError(
                f"{where}: cannot register {kind!r} '{name}': unknown kind "
                f"(kinds: {', '.join(KINDS)})"
            )
        if not isinstance(name, str) or not name:
            raise PluginError(f"{where}: a {kind} name must be a non-empty string, got {name!r}")
        if not (isinstance(params, type) and issubclass(params, BaseModel)):
            raise PluginError(
                f"{where}: {kind} '{name}': params must be a pydantic BaseModel subclass, "
                f"got {params!r}"
            )
        if isinstance(factory, str):
            module_name, sep, attr = factory.partition(":")
            if not (module_name and sep and attr):
                raise PluginError(
                    f"{where}: {kind} '{name}': factory must be 'module:attribute', got {factory!r}"
                )
        elif not callable(factory):
            raise PluginError(f"{where}: {kind} '{name}': factory must be a string or callable")
        if requires is not None and kind != "agent":
            raise PluginError(f"{where}: {kind} '{name}': only agents declare requires")
        needs = POWER_AGENT_NEEDS if kind == "agent" and requires is None else frozenset(requires or ())
        unknown = sorted(needs - set(AGENT_NEEDS))
        if unknown:
            raise PluginError(f"{where}: agent '{name}': unknown requires {unknown} "
                              f"(choose from: {', '.join(AGENT_NEEDS)})")
        if "world_models" in needs and "dataset" not in needs:
            raise PluginError(f"{where}: agent '{name}': world models are trained on a dataset, "
                              "so requires with 'world_models' needs 'dataset' too")
        if "sampler" in needs and "world_models" not in needs:
            raise PluginError(f"{where}: agent '{name}': a sampler chooses world-model members, "
                              "so requires with 'sampler' needs 'world_models' too")
        key = (kind, name)
        if key in self._components:
            other = self._components[key]
            raise DuplicateComponentError(
                f"{kind} '{name}' is registered by both '{other.source}' and '{where}'"
            )
        component = Component(
            kind=kind, name=name, params=params, factory=factory,
            distribution=distribution, version=version, description=description,
            requires=needs, registry=self,
        )
        self._components[key] = component
        if self._added is not None:
            self._added.append(key)
        return component

    def get(self, kind: str, name: str) -> Component:
        """The component ``name`` of ``kind``; :class:`UnknownComponentError` if none."""
        if kind not in KINDS:
            raise PluginError(f"unknown kind {kind!r} (kinds: {', '.join(KINDS)})")
        try:
            return self._components[(kind, name)]
        except KeyError:
            raise UnknownComponentError(kind, name, self.names(kind), self.broken) from None

    def names(self, kind: str) -> list[str]:
        """Registered names of ``kind``, sorted."""
        return sorted(n for k, n in self._components if k == kind)

    def components(self, kind: str | None = None) -> list[Component]:
        """All components (or those of ``kind``), in pipeline order of kinds, then by name."""
        found = [c for c in self._components.values() if kind is None or c.kind == kind]
        return sorted(found, key=lambda c: (KINDS.index(c.kind), c.name))

    def _remove(self, keys: list[tuple[str, str]]) -> None:
        for key in keys:
            self._components.pop(key, None)


def _dist_of(ep: importlib.metadata.EntryPoint) -> tuple[str, str]:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return UNKNOWN_DISTRIBUTION, ""
    return dist.name or UNKNOWN_DISTRIBUTION, dist.version or ""


def _error_text(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def load_registry() -> Registry:
    """Load every ``powerkit`` entry point and run its hook into a fresh :class:`Registry`.

    A plugin that fails to import, register, or run its hook becomes a :class:`BrokenPlugin`
    (its partial registrations are dropped) and the others still load. A duplicate
    (kind, name) across plugins raises :class:`PluginError` naming both distributions.
    """
    registry = Registry()
    pm = pluggy.PluginManager(hookspecs.PROJECT_NAME)
    pm.add_hookspecs(hookspecs)
    registry.plugin_manager = pm

    # Built-ins first, then by distribution and entry-point name: the load order (and so
    # which side a duplicate error names first) must not depend on sys.path order.
    def order(ep: importlib.metadata.EntryPoint) -> tuple[bool, str, str, str]:
        dist = _dist_of(ep)[0]
        return dist != "powerkit", dist.lower(), ep.name, ep.value

    eps = sorted(importlib.metadata.entry_points(group=hookspecs.PROJECT_NAME), key=order)
    loaded: list[tuple[str, str, str, object]] = []  # (entry point, dist, version, plugin)
    for ep in eps:
        dist, version = _dist_of(ep)
        try:
            plugin = ep.load()
        except Exception as e:
            registry.broken.append(BrokenPlugin(ep.name, dist, version, _error_text(e)))
            continue
        # pluggy refuses a name twice; two distributions may well pick the same ep name.
        plugin_name = ep.name if not pm.has_plugin(ep.name) else f"{dist}:{ep.name}"
        try:
            pm.register(plugin, name=plugin_name)
            # pluggy accepts a hookimpl for a hook nobody specified; a misspelled
            # `powerkit_register` would then register nothing, silently.
            unknown = [hc.name for hc in pm.get_hookcallers(plugin) or () if not hc.has_spec()]
            if unknown:
                pm.unregister(plugin)
                raise PluginError(f"implements unknown hook(s): {', '.join(sorted(unknown))}")
        except Exception as e:
            registry.broken.append(
                BrokenPlugin(ep.name, dist, version, _error_text(e), phase="register")
            )
            continue
        loaded.append((ep.name, dist, version, plugin))

    # Running from a source tree that was never installed leaves no entry point for the
    # built-ins; register them anyway so the framework is usable.
    builtins_loaded = any(p is sys.modules.get("powerkit.builtins") for *_, p in loaded)
    builtins_broken = any(b.distribution == "powerkit" for b in registry.broken)
    if not builtins_loaded and not builtins_broken:
        from powerkit import __version__, builtins

        pm.register(builtins, name="powerkit:builtin" if pm.has_plugin("builtin") else "builtin")
        loaded.insert(0, ("builtin", "powerkit", __version__, builtins))

    impls = {id(impl.plugin): impl for impl in pm.hook.powerkit_register.get_hookimpls()}
    for ep_name, dist, version, plugin in loaded:
        impl = impls.get(id(plugin))
        if impl is None:
            continue  # a plugin may implement only hooks added later
        with registry.attribute_to(dist, version) as added:
            try:
                impl.function(**{arg: registry for arg in impl.argnames if arg == "registry"})
            except DuplicateComponentError:
                raise
            except Exception as e:
                registry._remove(added)
                registry.broken.append(
                    BrokenPlugin(ep_name, dist, version, _error_text(e), phase="hook")
                )
    return registry


@functools.cache
def get_registry() -> Registry:
    """The process-wide registry, loaded once."""
    return load_registry()


def env_rule(kind: str, env_id: str, registry: Registry | None = None) -> Any:
    """The ``kind`` component named ``env_id`` built with no params (an env's ``termination``
    rule, its ``reward_term``), or None if nobody registered one."""
    registry = get_registry() if registry is None else registry
    if env_id not in registry.names(kind):
        return None
    return registry.get(kind, env_id).build()
