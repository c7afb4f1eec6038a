"""Training an ensemble of world-model members in one jitted program, vmapped over members.

Any ``WorldModelMember`` trains here. Each member has its own key: its init and its
permutation of the data every epoch come from it (Algorithm 1, lines 4–5), so a member
trained alone with its key matches the same member trained inside the vmapped ensemble.
Minibatches are gathered by index from the dataset's frames inside the program; the
frames are stored once (uint8 for pixels), never expanded into per-row copies.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from powerkit.data.transitions import Batch, Transitions
from powerkit.errors import PowerkitError
from powerkit.worldmodels.member import WorldModelMember, example_batch, init_ensemble, num_members
from powerkit.worldmodels.params import EnsembleTrainingParams


class DeviceRows(NamedTuple):
    """A split of a dataset as program arguments: frames once, rows by index."""

    frames: jax.Array  # [F, *obs_shape]
    obs_index: jax.Array  # [N]
    next_index: jax.Array  # [N]
    action: jax.Array
    reward: jax.Array

    @classmethod
    def of(cls, data: Transitions) -> "DeviceRows":
        return cls(jnp.asarray(data.frames), jnp.asarray(data.obs_index), jnp.asarray(data.next_index),
                   jnp.asarray(data.action), jnp.asarray(data.reward))

    @property
    def size(self) -> int:
        return int(self.obs_index.shape[0])

    def batch(self, idx: jax.Array) -> Batch:
        return Batch(self.frames[self.obs_index[idx]], self.action[idx], self.reward[idx],
                     self.frames[self.next_index[idx]])

    def all(self) -> Batch:
        return self.batch(jnp.arange(self.size))


class EncodedRows(NamedTuple):
    """A split after a member's ``encode``: model-ready arrays, one row per transition."""

    rows: Any  # a pytree of [N, ...] arrays

    @property
    def size(self) -> int:
        return int(jax.tree.leaves(self.rows)[0].shape[0])

    def batch(self, idx: jax.Array) -> Any:
        return jax.tree.map(lambda x: x[idx], self.rows)

    def all(self) -> Any:
        return self.rows


def training_rows(member: WorldModelMember, params: Any, data: Transitions) -> DeviceRows | EncodedRows:
    """What the training program indexes minibatches from: the member's ``encode`` of the
    whole split where it has one (work done once, e.g. normalising vector observations),
    else the frames and row indices themselves (pixels stay uint8, gathered per minibatch)."""
    rows = DeviceRows.of(data)
    encode = getattr(member, "encode", None)
    return rows if encode is None else EncodedRows(encode(params, rows.all()))


@dataclass
class TrainedEnsemble:
    member: WorldModelMember
    params: Any  # the members' params stacked along a leading axis
    members: int
    history: list[dict] = field(default_factory=list)  # per epoch: train/val loss per member
    # Hold-out members: trained on the validation split with their own keys, never trained in.
    holdout_params: Any | None = None
    holdout_history: list[dict] = field(default_factory=list)

    @property
    def holdout_members(self) -> int:
        return 0 if self.holdout_params is None else num_members(self.holdout_params)

    @property
    def train_loss(self) -> list[float]:
        return self.history[-1]["train_loss"]

    @property
    def val_loss(self) -> list[float]:
        return self.history[-1]["val_loss"]


def split_dataset(data: Transitions, val_fraction: float, key: jax.Array) -> tuple[Transitions, Transitions]:
    n = len(data)
    n_val = max(1, int(round(n * val_fraction)))
    if n - n_val < 1:
        raise PowerkitError(f"world_model: {n} transitions are too few to split off {val_fraction:.0%} for validation")
    perm = np.asarray(jax.random.permutation(key, n))
    return data.rows(perm[n_val:]), data.rows(perm[:n_val])


# Frames above this size stay in host memory and minibatches are fed one by one
# (``feed: auto``); below it the whole split sits on the device and an epoch is one program.
HOST_FEED_BYTES = 1 << 30


class HostRows(NamedTuple):
    """A split left in host memory (numpy): minibatches are gathered there and sent per step."""

    data: Transitions

    @property
    def size(self) -> int:
        return len(self.data)

    def batch(self, idx: np.ndarray) -> Batch:
        return self.data.batch(idx)


def _step_all(member: WorldModelMember, tx: optax.GradientTransformation) -> Callable:
    """One optimiser step of every member on its own minibatch (vmapped)."""
    grad_fn = jax.value_and_grad(member.loss, has_aux=True)

    def step_member(params, opt_state, batch):
        (loss, reported), grads = grad_fn(params, batch)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, reported

    return jax.vmap(step_member)


def _epoch_batches(member_keys, epoch_idx, n_train: int, batch_size: int) -> jax.Array:
    """``[n_batches, M, B]`` row indices: each member its own permutation of the split."""
    n_batches = n_train // batch_size
    keys = jax.vmap(lambda k: jax.random.fold_in(k, epoch_idx))(member_keys)
    perms = jax.vmap(lambda k: jax.random.permutation(k, n_train))(keys)
    return perms[:, : n_batches * batch_size].reshape(-1, n_batches, batch_size).swapaxes(0, 1)


def _check_batches(batch_size: int, n_train: int) -> None:
    if n_train // batch_size < 1:
        raise PowerkitError(f"world_model.params.batch_size ({batch_size}) exceeds the {n_train} training transitions")


def make_host_epoch(member: WorldModelMember, tx: optax.GradientTransformation, batch_size: int,
                    n_train: int) -> Callable:
    """An epoch fed from host memory: the same minibatches as ``make_epoch``, each gathered
    on the host and stepped by one jitted program (for frames too large for the device)."""
    _check_batches(batch_size, n_train)
    step_all = jax.jit(_step_all(member, tx))
    batches_fn = jax.jit(_epoch_batches, static_argnums=(2, 3))

    def epoch(params, opt_state, member_keys, epoch_idx, data: HostRows):
        reported = []
        for idx in np.asarray(batches_fn(member_keys, epoch_idx, n_train, batch_size)):
            params, opt_state, r = step_all(params, opt_state, data.batch(idx))
            reported.append(r)
        return params, opt_state, jnp.stack(reported).mean(0)

    return epoch


def make_epoch(member: WorldModelMember, tx: optax.GradientTransformation, batch_size: int, n_train: int) -> Callable:
    """A pure epoch over all members: ``(params, opt_state, member_keys, epoch, data) -> ...``."""
    _check_batches(batch_size, n_train)
    step_all = _step_all(member, tx)

    def epoch(params, opt_state, member_keys, epoch_idx, data: DeviceRows | EncodedRows):
        batches = _epoch_batches(member_keys, epoch_idx, n_train, batch_size)

        def body(carry, idx):  # idx [M, B]: each member its own minibatch
            params, opt_state = carry
            params, opt_state, reported = step_all(params, opt_state, data.batch(idx))
            return (params, opt_state), reported

        (params, opt_state), reported = jax.lax.scan(body, (params, opt_state), batches)
        return params, opt_state, reported.mean(0)

    return epoch


def make_eval(member: WorldModelMember) -> Callable:
    """Reported loss of every member on the whole of ``data``: ``[M]``."""

    def evaluate(params, data: DeviceRows | EncodedRows):
        batch = data.all()
        return jax.vmap(lambda p: member.loss(p, batch)[1])(params)

    return evaluate


def make_host_eval(member: WorldModelMember, chunk: int = 4096) -> Callable:
    """``make_eval`` over a split in host memory, ``chunk`` rows at a time (row-weighted mean)."""
    loss = jax.jit(lambda params, batch: jax.vmap(lambda p: member.loss(p, batch)[1])(params))

    def evaluate(params, data: HostRows):
        total, rows = 0.0, 0
        for start in range(0, data.size, chunk):
            idx = np.arange(start, min(start + chunk, data.size))
            total = total + loss(params, data.batch(idx)) * len(idx)
            rows += len(idx)
        return total / rows

    return evaluate


def feeds_from_host(member: WorldModelMember, feed: str, data: Transitions) -> bool:
    """``host``: always; ``device``: never; ``auto``: when the frames exceed HOST_FEED_BYTES
    (a member with ``encode`` trains on its encoded rows on the device)."""
    if feed == "auto":
        return getattr(member, "encode", None) is None and data.frames.nbytes > HOST_FEED_BYTES
    return feed == "host"


def member_keys_for(key: jax.Array, members: int) -> tuple[jax.Array, jax.Array]:
    """Per member: an init key and a data key. Member ``i`` depends only on ``split(key)[i]``."""
    keys = jax.random.split(key, members)
    both = jax.vmap(lambda k: jax.random.split(k))(keys)
    return both[:, 0], both[:, 1]


def train_members(
    member: WorldModelMember,
    cfg: EnsembleTrainingParams,
    train_data: Transitions,
    val_data: Transitions,
    example: Batch,
    init_keys: jax.Array,
    data_keys: jax.Array,
    on_epoch: Callable[[int, dict], None] | None = None,
):
    """Train ``len(init_keys)`` members together; returns stacked params and per-epoch history."""
    tx = optax.adam(cfg.lr)
    params = init_ensemble(member, init_keys, example)
    opt_state = jax.vmap(tx.init)(params)
    if feeds_from_host(member, cfg.feed, train_data):
        if getattr(member, "encode", None) is not None:
            raise PowerkitError("world_model.params.feed: host feeds raw rows, but this member trains on "
                                "rows it encodes on the device; use feed: device")
        train, val = HostRows(train_data), HostRows(val_data)
        epoch_fn, eval_fn = make_host_epoch(member, tx, cfg.batch_size, train.size), make_host_eval(member)
    else:
        # ``encode`` sees one member's params: what it reads (fixed statistics) is the same in all.
        first = jax.tree.map(lambda x: x[0], params)
        train, val = training_rows(member, first, train_data), training_rows(member, first, val_data)
        epoch_fn = jax.jit(make_epoch(member, tx, cfg.batch_size, train.size))
        eval_fn = jax.jit(make_eval(member))
    history = []
    for e in range(cfg.epochs):
        params, opt_state, train_loss = epoch_fn(params, opt_state, data_keys, e, train)
        val_loss = eval_fn(params, val)
        train_loss, val_loss = np.asarray(train_loss), np.asarray(val_loss)
        if not (np.isfinite(train_loss).all() and np.isfinite(val_loss).all()):
            raise PowerkitError(f"world_model: loss became non-finite in epoch {e + 1}; "
                                "try a lower world_model.params.lr")
        row = {"epoch": e + 1, "train_loss": train_loss.tolist(), "val_loss": val_loss.tolist()}
        history.append(row)
        if on_epoch is not None:
            on_epoch(e, row)
    return params, history


def train_ensemble(member: WorldModelMember, params: EnsembleTrainingParams, ensemble, ctx,
                   dataset: Transitions) -> TrainedEnsemble:
    """An ensemble of ``ensemble.members`` members (plus ``ensemble.holdout`` hold-out ones)
    of ``member`` on ``dataset``."""
    k_split, k_members = jax.random.split(ctx.key)
    train_data, val_data = split_dataset(dataset, params.val_fraction, k_split)
    example = train_data.batch(np.arange(len(train_data)))  # what members fit fixed statistics on
    k_main, k_holdout = jax.random.split(k_members)
    init_keys, data_keys = member_keys_for(k_main, ensemble.members)
    stacked, history = train_members(
        member, params, train_data, val_data, example, init_keys, data_keys,
        on_epoch=ctx.progress_callback("world_model", params.epochs))
    result = TrainedEnsemble(member, stacked, ensemble.members, history)
    if ensemble.holdout:
        # As in the paper (§4.3): hold-out members learn from the split the others never saw,
        # so their dynamics are an independent check; their "validation" is the training split.
        if len(val_data) < params.batch_size:
            raise PowerkitError(
                f"world_model.ensemble.holdout: the held-out split has {len(val_data)} transitions, fewer than "
                f"batch_size {params.batch_size}; raise val_fraction or lower batch_size"
            )
        h_init, h_data = member_keys_for(k_holdout, ensemble.holdout)
        result.holdout_params, result.holdout_history = train_members(
            member, params, val_data, train_data, example, h_init, h_data,
            on_epoch=ctx.progress_callback("world_model_holdout", params.epochs),
        )
    return result


class EnsembleWorldModel:
    """What a `world_model` factory returns: how to make its member for an env, train an
    ensemble of it, and read a saved member back. Built-ins and plugins share it: a new
    architecture is a member class plus ``EnsembleWorldModel(params, make_member, from_json)``."""

    def __init__(self, params: EnsembleTrainingParams,
                 make_member: Callable[[Any, tuple[int, ...], Any], WorldModelMember],
                 member_from_json: Callable[[dict], WorldModelMember]):
        self.params = params
        self._make_member = make_member
        self.member_from_json = member_from_json

    def member(self, env) -> WorldModelMember:
        return self._make_member(self.params, tuple(env.obs_shape), env.action_spec)

    def train(self, ctx, dataset: Transitions, ensemble) -> TrainedEnsemble:
        return train_ensemble(self.member(ctx.env), self.params, ensemble, ctx, dataset)

    def restore_target(self, member: WorldModelMember, members: int) -> Any:
        """Params of the right structure for loading ``members`` saved members into."""
        example = example_batch(member.obs_shape, member.action)
        return init_ensemble(member, jax.random.split(jax.random.PRNGKey(0), members), example)
