"""Params of the env components (no JAX: `powerkit validate` imports this)."""

from __future__ import annotations

from pydantic import Field

from powerkit.config import Params


class GymnaxEnvParams(Params):
    env_id: str = Field("CartPole-v1", description="gymnax environment id, e.g. CartPole-v1.")
