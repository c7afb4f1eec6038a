"""Framework-level params: the base every component's params model derives from, and the
types that several components' params share.

Each built-in component's own params model lives beside it (``samplers/params.py``,
``agents/ppo/params.py``, ...), in a light module without JAX imports: `powerkit
validate` and `powerkit schema` import those to check manifests without paying for (or
needing) a JAX start-up.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, ValidationInfo


class Params(BaseModel):
    """Base of every component's params: unknown keys are errors, not silent defaults."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class NoParams(Params):
    """For a component that takes no parameters."""


def check_component_name(kind: str, name: str, info: ValidationInfo | None = None) -> str:
    """``name`` must be a registered component of ``kind``.

    Looked up in the registry that validates the manifest (pydantic's validation context,
    ``{"registry": ...}``, which `validate_manifest` passes); without one, in the
    process-wide registry."""
    registry = (info.context or {}).get("registry") if info is not None else None
    if registry is None:
        from powerkit.registry import get_registry  # light: no JAX

        registry = get_registry()
    names = registry.names(kind)
    if name not in names:
        raise ValueError(f"unknown {kind} {name!r} (available: {', '.join(names)})")
    return name


def _score_name(name: str, info: ValidationInfo) -> str:
    return check_component_name("score", name, info)


# A field naming a registered `score` component (PLR's, or a plugin sampler's):
# ``score: ScoreName = Field("positive_value_loss", ...)``.
ScoreName = Annotated[str, AfterValidator(_score_name)]


# What a stage's params model says its component observes: a params class sets
# ``observes: ClassVar[Observes]`` ("frames": pixels, "vectors": state vectors); an env's
# params say which their env gives by ``frame_size`` (an int for frames, None for vectors).
# `validate` reports stages that disagree (manifest.observation_problems).
Observes = Literal["frames", "vectors"]
# The built-in actor-critics over frames; every other built-in one takes vectors.
FRAME_NETWORKS = ("conv_gru",)
VECTOR_NETWORKS = ("mlp", "gru")


def _network_name(name: str, info: ValidationInfo) -> str:
    return check_component_name("network", name, info)


# A field naming a registered `network` component (an agent's actor-critic).
NetworkName = Annotated[str, AfterValidator(_network_name)]
