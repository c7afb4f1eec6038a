"""`WorldModelEnv`: an ensemble member behind the gymnax env interface, and the batched,
level-sampled env the POWER agent trains in.

The ensemble is the env's *params* (as gymnax passes ``env_params``), so every function
here is pure and the weights are arguments of the jitted program, not constants baked in.
A transition never touches the real env: next observation and reward come from the
member, termination from the env's known rule on the predicted observation, the time
limit from a step counter. With a ``reward_term`` (``world_model.known_reward``) the
member predicts the reward less that known function of the action, and the env adds it.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from powerkit.agents.ppo.batch_env import BatchStep, RolloutSummary
from powerkit.envs.base import FORWARD_VELOCITY, RewardTermFn, TerminationFn
from powerkit.envs.spaces import ObsScale
from powerkit.errors import PowerkitError
from powerkit.samplers.base import LevelScores, Sampler, keep_level
from powerkit.samplers.scores import as_score
from powerkit.worldmodels.member import (WorldModelMember, has_latent, member_params, num_members, over_members,
                                         predict_gathered, start_latents, step_gathered, step_member)
from powerkit.worldmodels.routing import group_capacity, route_members


class WorldModelEnvParams(NamedTuple):
    ensemble: Any  # the members' params, stacked
    start_obs: jax.Array  # [S, *obs_shape] episode starts from the dataset
    # [M, S, D]: each member's latent of each start (members with a latent only; else None).
    start_latent: Any = None

    def member_slice(self, member: int) -> WorldModelEnvParams:
        """These params with the ensemble cut to member ``member`` alone (``[1, ...]`` leaves)."""
        cut = lambda tree: jax.tree.map(lambda p: jnp.asarray(p)[member:member + 1], tree)
        return self._replace(ensemble=cut(self.ensemble), start_latent=cut(self.start_latent))


class WorldModelState(NamedTuple):
    obs: jax.Array
    member: jax.Array  # the level this env is in now
    time: jax.Array
    latent: Any = None  # the member's state, for members that carry one (else None)


class WorldModelEnv:
    """gymnax-style: ``reset(key, params)``, ``step(key, state, action, params)`` (six values)."""

    def __init__(
        self,
        member: WorldModelMember,
        params: WorldModelEnvParams,
        termination_fn: TerminationFn | None,
        max_steps: int,
        observation_space: Any,
        action_space: Any,
        projection: Callable[[jax.Array], jax.Array] | None = None,
        forward_velocity_index: int | None = None,
        reward_term: RewardTermFn | None = None,
    ):
        if termination_fn is None:
            raise PowerkitError("world_model: this env has no known termination function and a learned "
                                "termination head is not available yet")
        self.member = member
        self.action_spec = member.action
        if has_latent(member) and params.start_latent is None:
            params = params._replace(start_latent=start_latents(member, params.ensemble, params.start_obs))
        self._params = params
        self.termination_fn = termination_fn
        self.max_steps = max_steps
        self._observation_space = observation_space
        self._action_space = action_space
        self.num_members = num_members(params.ensemble)
        self.projection = projection  # predictions back inside the observation space (None: as predicted)
        # Where the real env's observations hold the body's forward velocity: the step info
        # then reports the predicted one, so evaluators set it beside the real env's.
        self.forward_velocity_index = forward_velocity_index
        # The reward's known part, added to the member's prediction on the action taken
        # (None: the member predicts the whole reward).
        self.reward_term = reward_term

    @property
    def default_params(self) -> WorldModelEnvParams:
        return self._params

    def observation_space(self, params=None):
        return self._observation_space

    def action_space(self, params=None):
        return self._action_space

    def reset_to_member(self, key, member, params=None):
        params = self._params if params is None else params
        idx = jax.random.randint(key, (), 0, params.start_obs.shape[0])
        obs = params.start_obs[idx].astype(jnp.float32)  # pixels stay uint8 in the start table
        member = jnp.asarray(member, jnp.int32)
        latent = None if params.start_latent is None else params.start_latent[member, idx]
        return obs, WorldModelState(obs, member, jnp.zeros((), jnp.int32), latent)

    def reset(self, key, params=None):
        """A dataset start state in a uniformly random member (samplers choose otherwise)."""
        k_obs, k_member = jax.random.split(key)
        member = jax.random.randint(k_member, (), 0, self.num_members)
        return self.reset_to_member(k_obs, member, params)

    def step(self, key, state: WorldModelState, action, params=None):
        params = self._params if params is None else params
        next_obs, reward, latent = step_member(self.member, member_params(params.ensemble, state.member),
                                               state.latent, state.obs, action)
        stepped, reward, terminated, truncated, info = self._advance(state, action, next_obs, reward, latent)
        new_state = self._reset_where(key, stepped, terminated | truncated, state.member, params)
        return new_state.obs, new_state, reward, terminated, truncated, info

    def step_batch(self, keys, states: WorldModelState, actions, params=None, capacity: int | None = None):
        """``step`` for a batch of envs: ``advance_batch``, then every env whose episode
        ended starts a new one in the same member (``reset_where_done``)."""
        params = self._params if params is None else params
        stepped, reward, terminated, truncated, info = self.advance_batch(states, actions, params, capacity)
        new_states = self.reset_where_done(keys, stepped, terminated | truncated, states.member, params)
        return new_states.obs, new_states, reward, terminated, truncated, info

    def advance_batch(self, states: WorldModelState, actions, params=None, capacity: int | None = None):
        """One step of a batch of envs, without resetting the ended ones: ``(stepped states,
        reward, terminated, truncated, info)``. Observations are routed to member weights
        where the member offers it (``predict_routed``, see routing.py) and ``capacity`` is
        given, else the gather path (each env fetches its member's weights). A member with a
        latent steps its envs' latents, routed with their observations."""
        params = self._params if params is None else params
        latent = states.latent
        if has_latent(self.member):
            if capacity is None:
                next_obs, reward, latent = step_gathered(self.member, params.ensemble, states.member, latent,
                                                         states.obs, actions)
            else:
                next_obs, reward, latent = route_members(self.member, params.ensemble, states.member, states.obs,
                                                         actions, capacity, latent=latent)
        else:
            routed = getattr(self.member, "predict_routed", None)
            if capacity is None or routed is None:
                next_obs, reward = predict_gathered(self.member, params.ensemble, states.member, states.obs, actions)
            else:
                next_obs, reward = routed(params.ensemble, states.member, states.obs, actions, capacity)
        return jax.vmap(self._advance, (0, 0, 0, 0, None if latent is None else 0))(
            states, actions, next_obs, reward, latent)

    def reset_where_done(self, keys, states: WorldModelState, done, members, params=None) -> WorldModelState:
        """Every env with ``done`` set starts a new episode in ``members`` (its new level):
        a dataset start, with that member's latent of it where the member carries one."""
        params = self._params if params is None else params
        return jax.vmap(self._reset_where, (0, 0, 0, 0, None))(keys, states, done, members, params)

    def _advance(self, state, action, next_obs, reward, latent):
        if self.reward_term is not None:
            reward = reward + self.reward_term(action)
        if self.projection is not None:
            next_obs = self.projection(next_obs)
        terminated = self.termination_fn(next_obs)
        time = state.time + 1
        truncated = time >= self.max_steps
        info = {"final_observation": next_obs, "member": state.member,
                "terminated": terminated, "truncated": truncated}
        if self.forward_velocity_index is not None:
            info[FORWARD_VELOCITY] = next_obs[self.forward_velocity_index]
        return WorldModelState(next_obs, state.member, time, latent), reward, terminated, truncated, info

    def _reset_where(self, key, state, done, member, params):
        _, reset_state = self.reset_to_member(key, member, params)
        return jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, state)

    def handover_latents(self, states: WorldModelState, previous_members, params=None) -> WorldModelState:
        """Envs whose level changed mid-episode (``states.member != previous_members``: DR-Step,
        DR-Prob) carry a latent of the member they left, which means nothing to the new one:
        the new member encodes the frames the agent sees now (the one thing members share).
        Every member encodes every env's stack (the members' own convolutions, as
        ``start_latents`` runs them) and each env keeps its member's."""
        params = self._params if params is None else params
        encode = over_members(self.member, lambda p, o: self.member.latent_of(p, o))
        obs = jnp.broadcast_to(states.obs, (self.num_members, *states.obs.shape))
        fresh = encode(params.ensemble, obs)[states.member, jnp.arange(states.obs.shape[0])]
        switched = (states.member != previous_members)[:, None]
        return states._replace(latent=jnp.where(switched, fresh, states.latent))


def step_levels(sampler: Sampler, sampler_state, key, levels):
    """Every env's level for the coming step: the sampler's batched rule if it has one."""
    if sampler.step_levels is not None:
        return sampler.step_levels(sampler_state, key, levels).astype(jnp.int32)
    keys = jax.random.split(key, levels.shape[0])
    return jax.vmap(sampler.step_level, (None, 0, 0))(sampler_state, keys, levels).astype(jnp.int32)


class EnsembleEnvState(NamedTuple):
    env: WorldModelState  # batched [N]
    sampler: Any
    score: Any  # the sampler's score's own state (MaxMC's best returns per level), or ()
    # [num_levels] int32: episodes started in each level since the last ``on_rollout`` (the
    # levels ``sample`` drew: at ``reset``, then for every env whose episode ended in ``step``).
    episodes_started: jax.Array
    # Per env [N]: the score of the trajectory it is in, accumulated across rollouts until the
    # episode ends or the env changes level (``trajectory_scores``).
    trajectory: TrajectoryScore


class TrajectoryScore(NamedTuple):
    total: jax.Array  # [N] sum of per-step scores so far
    steps: jax.Array  # [N] steps so far
    level: jax.Array  # [N] the level they were spent in

    @classmethod
    def empty(cls, num_envs: int) -> TrajectoryScore:
        return cls(jnp.zeros(num_envs), jnp.zeros(num_envs, jnp.int32), jnp.full(num_envs, -1, jnp.int32))


def trajectory_scores(per_step: jax.Array, rollout: RolloutSummary, carried: TrajectoryScore, num_levels: int):
    """Per-level scores of the trajectories that *ended* in this rollout, and what carries on.

    A trajectory is an env's steps in one level until its episode ends or the env moves to
    another level; its score is the mean per-step score over all of it, across rollouts (as
    PLR scores a whole trajectory), so a level touched for one step at a rollout's end does
    not get a full score from that step. Returns ``LevelScores`` (per level: the mean over its
    trajectories that ended here; ``count``: how many) and the new carry."""
    next_level = jnp.concatenate([rollout.level[1:], rollout.level[-1:]])
    ends = rollout.done | (next_level != rollout.level)

    def step(c, x):
        score, level, end = x
        same = level == c.level  # a trajectory carried from the last rollout in another level is dropped
        total = jnp.where(same, c.total, 0.0) + score
        steps = jnp.where(same, c.steps, 0) + 1
        mean = total / steps
        c = TrajectoryScore(jnp.where(end, 0.0, total), jnp.where(end, 0, steps), jnp.where(end, -1, level))
        return c, (mean, end)

    carried, (means, ended) = jax.lax.scan(step, carried, (per_step, rollout.level, ends))
    levels = rollout.level.ravel()
    count = jax.ops.segment_sum(ended.ravel().astype(jnp.int32), levels, num_levels)
    total = jax.ops.segment_sum(jnp.where(ended, means, 0.0).ravel(), levels, num_levels)
    return LevelScores(total / jnp.maximum(count, 1), count), carried


class EnsembleBatchEnv:
    """``num_envs`` world-model envs whose members a level sampler chooses (a ``BatchEnv``).

    Its ``params`` (the ensemble's weights and the start states) are what ``reset`` and
    ``step`` take, so the training program gets them as an argument shared by all seeds."""

    def __init__(self, env: WorldModelEnv, sampler: Sampler, num_envs: int, routing: str = "grouped"):
        self.env = env
        self.sampler = sampler
        self.score = as_score(sampler.score) if sampler.score is not None else None
        self.num_envs = num_envs
        self.obs_shape = tuple(env.member.obs_shape)
        self.action_spec = env.member.action
        self.num_levels = env.num_members
        self.params = env.default_params
        if routing not in ("grouped", "gather"):
            raise PowerkitError(f"world_model.ensemble.routing: unknown routing {routing!r} (grouped, gather)")
        self.capacity = group_capacity(num_envs, self.num_levels) if routing == "grouped" else None
        # A sampler that may change an env's level mid-episode hands a latent member's state over.
        self.switches_latents = has_latent(env.member) and (sampler.step_level is not keep_level
                                                            or sampler.step_levels is not None)

    @property
    def obs_scale(self) -> ObsScale:
        space = self.env.observation_space()
        if space is None:
            raise PowerkitError("agent.params.normalize_obs: this world-model env has no observation space to scale by")
        return ObsScale.from_gymnax(space)

    def _sample_for(self, sampler_state, keys, needs_new, current):
        """Ask the sampler for a level for each env that starts an episode, one after another:
        in env order, each call gets the sampler state the previous call returned (the state
        is threaded through the step's draws, not shared by them)."""

        def pick(s, inp):
            key, needed, level = inp
            return jax.lax.cond(needed, lambda: self.sampler.sample(s, key)[::-1], lambda: (s, level))

        sampler_state, levels = jax.lax.scan(pick, sampler_state, (keys, needs_new, current))
        return levels.astype(jnp.int32), sampler_state

    def _count_started(self, levels, started):
        """``[num_levels]`` count of the envs with ``started`` set, by their (new) level."""
        return jax.ops.segment_sum(started.astype(jnp.int32), levels, self.num_levels)

    def reset(self, key, params: WorldModelEnvParams):
        k_init, k_levels, k_obs = jax.random.split(key, 3)
        sampler_state = self.sampler.init(k_init, self.num_levels)
        levels, sampler_state = self._sample_for(
            sampler_state, jax.random.split(k_levels, self.num_envs),
            jnp.ones(self.num_envs, bool), jnp.zeros(self.num_envs, jnp.int32),
        )
        obs, env_state = jax.vmap(self.env.reset_to_member, (0, 0, None))(
            jax.random.split(k_obs, self.num_envs), levels, params
        )
        score_state = self.score.init(self.num_levels) if self.score is not None else ()
        started = self._count_started(levels, jnp.ones(self.num_envs, bool))  # counted in the first rollout
        return obs, EnsembleEnvState(env_state, sampler_state, score_state, started,
                                     TrajectoryScore.empty(self.num_envs))

    def step(self, key, state: EnsembleEnvState, action, params: WorldModelEnvParams):
        k_level, k_step, k_sample = jax.random.split(key, 3)
        n = self.num_envs
        member = step_levels(self.sampler, state.sampler, k_level, state.env.member)
        env_state = state.env._replace(member=member)
        if self.switches_latents:
            env_state = self.env.handover_latents(env_state, state.env.member, params)
        stepped, reward, terminated, truncated, info = self.env.advance_batch(env_state, action, params, self.capacity)
        done = terminated | truncated
        new_member, sampler_state = self._sample_for(state.sampler, jax.random.split(k_sample, n), done, member)
        # The new episode starts in its new member: a latent member's start latent is that
        # member's own encoding of the start frames, not the one of the member it left.
        env_state = self.env.reset_where_done(jax.random.split(k_step, n), stepped, done, new_member, params)
        started = state.episodes_started + self._count_started(new_member, done)
        state = state._replace(env=env_state, sampler=sampler_state, episodes_started=started)
        return BatchStep(env_state.obs, state, reward, done, member, truncated & ~terminated, info["final_observation"])

    def on_rollout(self, state: EnsembleEnvState, rollout: RolloutSummary):
        score_state = state.score
        if self.score is not None:
            per_step, score_state = self.score.update(score_state, rollout, self.num_levels)
        else:
            per_step = jnp.zeros_like(rollout.reward)
        scores, trajectory = trajectory_scores(per_step, rollout, state.trajectory, self.num_levels)
        sampler_state = self.sampler.update(state.sampler, scores) if self.sampler.uses_scores else state.sampler
        steps = jax.ops.segment_sum(jnp.ones(rollout.level.size, jnp.int32), rollout.level.ravel(), self.num_levels)
        weights = self.sampler.weights(sampler_state)
        started = state.episodes_started
        # A chunk's summary averages metrics over its updates, except `*_last` (the last
        # update's) and counts such as `sampler/episodes_started` (summed): summarise_chunk.
        metrics = {
            "sampler/visit_fraction": steps / jnp.maximum(steps.sum(), 1),  # steps per level
            "sampler/weights": weights,
            "sampler/weights_last": weights,
            "sampler/episodes_started": started,  # episodes per level
        }
        return state._replace(sampler=sampler_state, score=score_state, trajectory=trajectory,
                              episodes_started=jnp.zeros_like(started)), metrics
