"""Params of the evaluate components (no JAX: `powerkit validate` imports this)."""

from __future__ import annotations

from pydantic import Field

from powerkit.config import Params


class RealEnvEvalParams(Params):
    episodes: int = Field(50, ge=1, description="Real-env episodes, vmapped.")
    deterministic: bool = Field(True, description="Act greedily (the policy's mode) instead of sampling.")
