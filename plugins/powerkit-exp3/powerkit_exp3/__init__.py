"""EXP3 over ensemble members, as a powerkit `sampler` plugin.

EXP3 (Auer et al., 2002) keeps a log-weight per arm and samples from
``p = (1 - gamma) * softmax(log_w) + gamma / M``. After each rollout every member that was
visited is rewarded with its regret score scaled to [0, 1]; the importance-weighted
estimate ``r / p`` keeps the update unbiased for members that are rarely drawn.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, field_validator

from powerkit.hookspecs import hookimpl


class EXP3Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    gamma: float = Field(0.2, gt=0, le=1, description="Exploration: the uniform share of the mix.")
    eta: float = Field(1.0, gt=0, description="Learning rate of the log-weights.")
    score: str = Field("positive_value_loss", description="A registered `score` component.")

    @field_validator("score")
    @classmethod
    def _known_score(cls, name: str) -> str:
        from powerkit.registry import get_registry

        names = get_registry().names("score")
        if name not in names:
            raise ValueError(f"unknown score {name!r} (available: {', '.join(names)})")
        return name


class EXP3State(NamedTuple):
    log_weights: Any  # [M] jax array
    max_score: Any  # largest score seen, to scale rewards into [0, 1]


def make_exp3(params: EXP3Params):
    # Imported here so that `powerkit validate` / `plugins` never import JAX through us.
    import jax
    import jax.numpy as jnp

    from powerkit.registry import get_registry
    from powerkit.samplers.base import LevelScores, Sampler, keep_level

    score_component = get_registry().get("score", params.score)
    score_fn = score_component.load()(score_component.params())

    def probs(state: EXP3State):
        m = state.log_weights.shape[0]
        return (1 - params.gamma) * jax.nn.softmax(state.log_weights) + params.gamma / m

    def init(key, num_levels):
        return EXP3State(jnp.zeros(num_levels), jnp.zeros(()))

    def sample(state, key):
        return jax.random.choice(key, state.log_weights.shape[0], p=probs(state)), state

    def update(state: EXP3State, scores: LevelScores) -> EXP3State:
        visited = scores.count > 0
        max_score = jnp.maximum(state.max_score, jnp.where(visited, scores.score, 0.0).max())
        reward = jnp.where(visited, scores.score / jnp.maximum(max_score, 1e-8), 0.0)
        m = state.log_weights.shape[0]
        log_w = state.log_weights + params.eta * params.gamma / m * reward / probs(state)
        return EXP3State(log_w - log_w.max(), max_score)  # shift: softmax is unchanged, no overflow

    return Sampler(init=init, sample=sample, step_level=keep_level, update=update, weights=probs,
                   score=score_fn)


@hookimpl
def powerkit_register(registry) -> None:
    registry.add(
        "sampler", "exp3", params=EXP3Params, factory=make_exp3,
        description="EXP3 bandit over members, rewarded by a regret score.",
    )
