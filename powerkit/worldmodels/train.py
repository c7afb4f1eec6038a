"""Training an ensemble of MLP world models in one jitted program, vmapped over members.

Each member has its own key: its init and its permutation of the data every epoch come
from it (Algorithm 1, lines 4–5), so a member trained alone with its key matches the same
member trained inside the vmapped ensemble.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from powerkit.config import MLPWorldModelParams
from powerkit.data.transitions import Transitions
from powerkit.errors import PowerkitError
from powerkit.worldmodels.mlp import (
    EnsembleParams, MLPSpec, Normalizer, apply_member, features, init_member,
)

STD_FLOOR = 1e-6  # a constant target (CartPole's reward) must not divide by zero


class ArrayData(NamedTuple):
    """Model-ready arrays (a pytree, so jitted functions take it): features and normalised targets."""

    x: jax.Array  # [N, in_dim]
    y: jax.Array  # [N, out_dim]

    @property
    def size(self) -> int:
        return int(self.x.shape[0])


@dataclass
class TrainedEnsemble:
    spec: MLPSpec
    params: EnsembleParams
    members: int
    history: list[dict] = field(default_factory=list)  # per epoch: train/val loss per member
    # Hold-out members: trained on the validation split with their own keys, never trained in.
    holdout_params: EnsembleParams | None = None
    holdout_history: list[dict] = field(default_factory=list)

    @property
    def holdout_members(self) -> int:
        return 0 if self.holdout_params is None else int(self.holdout_params.layers[0]["w"].shape[0])

    @property
    def train_loss(self) -> list[float]:
        return self.history[-1]["train_loss"]

    @property
    def val_loss(self) -> list[float]:
        return self.history[-1]["val_loss"]


def targets_of(data: Transitions) -> np.ndarray:
    return np.concatenate([data.next_obs - data.obs, data.reward[:, None]], axis=1)


def fit_normalizers(data: Transitions) -> tuple[Normalizer, Normalizer]:
    y = targets_of(data)
    inputs = Normalizer(jnp.asarray(data.obs.mean(0)), jnp.asarray(np.maximum(data.obs.std(0), STD_FLOOR)))
    targets = Normalizer(jnp.asarray(y.mean(0)), jnp.asarray(np.maximum(y.std(0), STD_FLOOR)))
    return inputs, targets


def to_arrays(spec: MLPSpec, data: Transitions, inputs: Normalizer, targets: Normalizer) -> ArrayData:
    x = features(spec, inputs, jnp.asarray(data.obs), jnp.asarray(data.action))
    return ArrayData(x=x, y=targets.normalize(jnp.asarray(targets_of(data))))


def split_dataset(data: Transitions, val_fraction: float, key: jax.Array) -> tuple[Transitions, Transitions]:
    n = len(data)
    n_val = max(1, int(round(n * val_fraction)))
    if n - n_val < 1:
        raise PowerkitError(f"world_model: {n} transitions are too few to split off {val_fraction:.0%} for validation")
    perm = np.asarray(jax.random.permutation(key, n))
    return _subset(data, perm[n_val:]), _subset(data, perm[:n_val])


def _subset(data: Transitions, idx: np.ndarray) -> Transitions:
    return Transitions(
        obs=data.obs[idx], action=data.action[idx], reward=data.reward[idx],
        next_obs=data.next_obs[idx], terminated=data.terminated[idx], start_obs=data.start_obs,
        env_id=data.env_id, source=data.source, behavior_returns=data.behavior_returns,
    )


def member_loss(spec: MLPSpec, layers, x, y, target_std):
    """Normalised L2 (the objective) and the L2 in raw target units (what is reported)."""
    err = apply_member(spec, layers, x) - y
    return (err**2).mean(), ((err * target_std) ** 2).mean()


def make_epoch(spec: MLPSpec, tx: optax.GradientTransformation, batch_size: int, n_train: int) -> Callable:
    """A pure epoch over all members: ``(layers, opt_state, member_keys, epoch, data, std) -> ...``."""
    n_batches = n_train // batch_size
    if n_batches < 1:
        raise PowerkitError(f"world_model.params.batch_size ({batch_size}) exceeds the {n_train} training transitions")
    grad_fn = jax.value_and_grad(lambda l, x, y, s: member_loss(spec, l, x, y, s), has_aux=True)

    def step_member(layers, opt_state, x, y, std):
        (loss, raw), grads = grad_fn(layers, x, y, std)
        updates, opt_state = tx.update(grads, opt_state, layers)
        return optax.apply_updates(layers, updates), opt_state, raw

    step_all = jax.vmap(step_member, in_axes=(0, 0, 0, 0, None))

    def epoch(layers, opt_state, member_keys, epoch_idx, data: ArrayData, target_std):
        keys = jax.vmap(lambda k: jax.random.fold_in(k, epoch_idx))(member_keys)
        perms = jax.vmap(lambda k: jax.random.permutation(k, n_train))(keys)
        batches = perms[:, : n_batches * batch_size].reshape(-1, n_batches, batch_size).swapaxes(0, 1)

        def body(carry, idx):  # idx [M, B]: each member its own minibatch
            layers, opt_state = carry
            layers, opt_state, raw = step_all(layers, opt_state, data.x[idx], data.y[idx], target_std)
            return (layers, opt_state), raw

        (layers, opt_state), raw = jax.lax.scan(body, (layers, opt_state), batches)
        return layers, opt_state, raw.mean(0)

    return epoch


def make_eval(spec: MLPSpec) -> Callable:
    """Raw-unit L2 of every member on the same data: ``[M]``."""

    def evaluate(layers, data: ArrayData, target_std):
        return jax.vmap(lambda l: member_loss(spec, l, data.x, data.y, target_std)[1])(layers)

    return evaluate


def member_keys_for(key: jax.Array, members: int) -> tuple[jax.Array, jax.Array]:
    """Per member: an init key and a data key. Member ``i`` depends only on ``split(key)[i]``."""
    keys = jax.random.split(key, members)
    both = jax.vmap(lambda k: jax.random.split(k))(keys)
    return both[:, 0], both[:, 1]


def train_members(
    spec: MLPSpec,
    cfg: MLPWorldModelParams,
    train: ArrayData,
    val: ArrayData,
    target_std: jax.Array,
    init_keys: jax.Array,
    data_keys: jax.Array,
    on_epoch: Callable[[int, dict], None] | None = None,
):
    """Train ``len(init_keys)`` members together; returns stacked layers and per-epoch history."""
    tx = optax.adam(cfg.lr)
    layers = jax.vmap(lambda k: init_member(spec, k))(init_keys)
    opt_state = jax.vmap(tx.init)(layers)
    epoch_fn = jax.jit(make_epoch(spec, tx, cfg.batch_size, train.size))
    eval_fn = jax.jit(make_eval(spec))
    history = []
    for e in range(cfg.epochs):
        layers, opt_state, train_loss = epoch_fn(layers, opt_state, data_keys, e, train, target_std)
        val_loss = eval_fn(layers, val, target_std)
        train_loss, val_loss = np.asarray(train_loss), np.asarray(val_loss)
        if not (np.isfinite(train_loss).all() and np.isfinite(val_loss).all()):
            raise PowerkitError(f"world_model: loss became non-finite in epoch {e + 1}; "
                                "try a lower world_model.params.lr")
        row = {"epoch": e + 1, "train_loss": train_loss.tolist(), "val_loss": val_loss.tolist()}
        history.append(row)
        if on_epoch is not None:
            on_epoch(e, row)
    return layers, history


def train_mlp_ensemble(params: MLPWorldModelParams, ensemble, ctx, dataset: Transitions) -> TrainedEnsemble:
    """The `world_model: mlp` stage."""
    spec = MLPSpec(ctx.env.obs_dim, ctx.env.action_spec, tuple(params.hidden_sizes), params.activation)
    k_split, k_members = jax.random.split(ctx.key)
    train_data, val_data = split_dataset(dataset, params.val_fraction, k_split)
    inputs, targets = fit_normalizers(train_data)
    train, val = to_arrays(spec, train_data, inputs, targets), to_arrays(spec, val_data, inputs, targets)
    k_main, k_holdout = jax.random.split(k_members)
    init_keys, data_keys = member_keys_for(k_main, ensemble.members)
    layers, history = train_members(
        spec, params, train, val, targets.std, init_keys, data_keys, on_epoch=ctx.progress_callback("world_model", params.epochs)
    )
    result = TrainedEnsemble(spec, EnsembleParams(layers, inputs, targets), ensemble.members, history)
    if ensemble.holdout:
        # As in the paper (§4.3): hold-out members learn from the split the others never saw,
        # so their dynamics are an independent check; their "validation" is the training split.
        if val.size < params.batch_size:
            raise PowerkitError(
                f"world_model.ensemble.holdout: the held-out split has {val.size} transitions, fewer than "
                f"batch_size {params.batch_size}; raise val_fraction or lower batch_size"
            )
        h_init, h_data = member_keys_for(k_holdout, ensemble.holdout)
        h_layers, h_history = train_members(
            spec, params, val, train, targets.std, h_init, h_data,
            on_epoch=ctx.progress_callback("world_model_holdout", params.epochs),
        )
        result.holdout_params = EnsembleParams(h_layers, inputs, targets)
        result.holdout_history = h_history
    return result
