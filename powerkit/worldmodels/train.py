"""Training an ensemble of world-model members in one jitted program, vmapped over members.

Any ``WorldModelMember`` trains here. Each member has its own key: its init and its
permutation of the data every epoch come from it (Algorithm 1, lines 4–5), so a member
trained alone with its key matches the same member trained inside the vmapped ensemble.
Minibatches are gathered by index from the dataset's frames inside the program; the
frames are stored once (uint8 for pixels), never expanded into per-row copies.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from powerkit.data.transitions import Batch, Transitions, stack_channels
from powerkit.errors import PowerkitError
from powerkit.worldmodels.member import (WorldModelMember, example_batch, init_ensemble, num_members, open_loop,
                                         over_frames, over_members)
from powerkit.worldmodels.params import EnsembleTrainingParams
from powerkit.worldmodels.windows import WindowBatch, gather_windows, successor_rows, window_rows


@flax.struct.dataclass
class DeviceRows:
    """A split of a dataset as program arguments: frames once, rows by index; with a
    ``horizon``, minibatches are windows of that many chained rows (``windows.py``)."""

    frames: jax.Array  # [F, *obs_shape]
    obs_index: jax.Array  # [N]
    next_index: jax.Array  # [N]
    action: jax.Array
    reward: jax.Array
    stacks: jax.Array | None = None  # [F, k] when observations are stacks of k frames
    succ: jax.Array | None = None  # [N] each row's successor row (-1: none), for windows
    horizon: int | None = flax.struct.field(pytree_node=False, default=None)  # None: single rows

    @classmethod
    def of(cls, data: Transitions, horizon: int | None = None) -> DeviceRows:
        stacks = jnp.asarray(data.stack_index(data.frame_stack)) if data.frame_stack > 1 else None
        succ = jnp.asarray(successor_rows(data)) if horizon is not None else None
        return cls(jnp.asarray(data.frames), jnp.asarray(data.obs_index), jnp.asarray(data.next_index),
                   jnp.asarray(data.action), jnp.asarray(data.reward), stacks, succ, horizon)

    @property
    def size(self) -> int:
        return int(self.obs_index.shape[0])

    def observe(self, frame_index: jax.Array) -> jax.Array:
        if self.stacks is None:
            return self.frames[frame_index]
        return stack_channels(self.frames[self.stacks[frame_index]], self.frames.ndim - 1)

    def batch(self, idx: jax.Array) -> Batch | WindowBatch:
        if self.horizon is not None:
            rows, mask = window_rows(self.succ, idx, self.horizon, jnp)
            return WindowBatch(self.observe(self.obs_index[idx]), self.action[rows], self.reward[rows],
                               self.observe(self.next_index[rows]), mask)
        return Batch(self.observe(self.obs_index[idx]), self.action[idx], self.reward[idx],
                     self.observe(self.next_index[idx]))

    def all(self) -> Batch | WindowBatch:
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
    rows = DeviceRows.of(data, member_horizon(member))
    encode = getattr(member, "encode", None)
    return rows if encode is None else EncodedRows(encode(params, rows.all()))


@dataclass
class TrainedEnsemble:
    member: WorldModelMember
    params: Any  # the members' params stacked along a leading axis (each its best-validation ones)
    members: int
    history: list[dict] = field(default_factory=list)  # per measurement: step, losses per member
    # Per member: steps trained, the step of the kept params, why it stopped, diverged.
    training: dict[str, list] = field(default_factory=dict)
    # The kept params measured on whole splits: {split: {metric: per member}} (``split_metrics``).
    metrics: dict[str, dict] = field(default_factory=dict)
    # Hold-out members: trained on the validation split with their own keys, never trained in.
    holdout_params: Any | None = None
    holdout_history: list[dict] = field(default_factory=list)
    holdout_training: dict[str, list] = field(default_factory=dict)
    holdout_metrics: dict[str, dict] = field(default_factory=dict)
    # Per dimension of [Δobs, reward] over the training split: what normalised_mse divides by.
    target_var: np.ndarray | None = None

    @property
    def holdout_members(self) -> int:
        return 0 if self.holdout_params is None else num_members(self.holdout_params)

    @property
    def train_loss(self) -> list[float]:
        """Raw-unit MSE of the kept params on the whole training split, per member."""
        return self.metrics["train"]["mse"]

    @property
    def val_loss(self) -> list[float]:
        """Raw-unit MSE of the kept params on the whole validation split, per member."""
        return self.metrics["val"]["mse"]

    def measure(self, split: str, data: Transitions) -> None:
        """Add ``split``'s ``split_metrics`` of the kept params (e.g. ``test``: rows never trained
        on nor used to stop), normalised by the training split's variance."""
        pixels = over_frames(self.member)  # frames: pixel_metrics, no per-dimension variance
        var = self.target_var if self.target_var is not None or pixels else target_variance(data)
        self.metrics[split] = split_metrics(self.member, self.params, data, var)

    def measure_open_loop(self, split: str, data: Transitions) -> None:
        """Add ``open_loop_error`` on ``data``'s episodes to ``split``'s metrics (nothing when
        no episode of ``data`` chains for long enough, e.g. a subsample of single rows)."""
        open_loop = open_loop_error(self.member, self.params, data)
        if open_loop is not None:
            self.metrics.setdefault(split, {})["open_loop_error"] = open_loop


def split_dataset(data: Transitions, val_fraction: float, key: jax.Array) -> tuple[Transitions, Transitions]:
    """Validation rows are whole episodes (the paper's held-out sequences): episodes in a
    random order are held out until they hold ``val_fraction`` of the rows, so no episode
    has rows on both sides."""
    n = len(data)
    n_val = max(1, int(round(n * val_fraction)))
    if n - n_val < 1:
        raise PowerkitError(f"world_model: {n} transitions are too few to split off {val_fraction:.0%} for validation")
    episodes, row_episode, counts = np.unique(data.episode_id, return_inverse=True, return_counts=True)
    order = np.asarray(jax.random.permutation(key, len(episodes)))
    # Held out: the episodes up to the one that crosses n_val rows, in the random order.
    held = order[: int(np.searchsorted(np.cumsum(counts[order]), n_val)) + 1]
    is_val = np.isin(row_episode, held)
    if is_val.all():
        raise PowerkitError(f"world_model: the dataset's {len(episodes)} episode(s) are too few to hold "
                            f"{val_fraction:.0%} of the rows out for validation and train on the rest")
    return data.rows(np.flatnonzero(~is_val)), data.rows(np.flatnonzero(is_val))


# Frames above this size stay in host memory and minibatches are fed one by one
# (``feed: auto``); below it the whole split sits on the device and an epoch is one program.
HOST_FEED_BYTES = 1 << 30


class HostRows(NamedTuple):
    """A split left in host memory (numpy): minibatches are gathered there and sent per step
    (windows of ``horizon`` chained rows where a horizon is given)."""

    data: Transitions
    horizon: int | None = None
    succ: np.ndarray | None = None

    @classmethod
    def of(cls, data: Transitions, horizon: int | None = None) -> HostRows:
        return cls(data, horizon, successor_rows(data) if horizon is not None else None)

    @property
    def size(self) -> int:
        return len(self.data)

    def batch(self, idx: np.ndarray) -> Batch | WindowBatch:
        if self.horizon is not None:
            return gather_windows(self.data, self.succ, idx, self.horizon)
        return self.data.batch(idx)


def member_horizon(member: WorldModelMember) -> int | None:
    """How many chained rows make one of a member's training windows (``WindowBatch``);
    None for a member that trains on single rows (``Batch``)."""
    horizon = getattr(member, "horizon", None)
    return None if horizon is None else int(horizon)


def _step_all(member: WorldModelMember, tx: optax.GradientTransformation) -> Callable:
    """One optimiser step of every member on its own minibatch (vmapped)."""
    grad_fn = jax.value_and_grad(member.loss, has_aux=True)

    def step_member(params, opt_state, batch):
        (loss, reported), grads = grad_fn(params, batch)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, reported

    return over_members(member, step_member)


# fold_in stream of a member's data key that no epoch index reaches: its bootstrap resample.
_BOOTSTRAP_STREAM = 2**31 - 1


def bootstrap_rows(member_keys, n_train: int) -> jax.Array:
    """``[M, n_train]``: each member's resample of the split's rows, with replacement, fixed for
    the whole of its training."""
    return jax.vmap(lambda k: jax.random.randint(jax.random.fold_in(k, _BOOTSTRAP_STREAM), (n_train,), 0,
                                                  n_train))(member_keys)


def _epoch_batches(member_keys, epoch_idx, n_train: int, batch_size: int, bootstrap: bool = False) -> jax.Array:
    """``[n_batches, M, B]`` row indices: each member its own permutation of the split (or, with
    ``bootstrap``, of its own resample of it)."""
    n_batches = n_train // batch_size
    keys = jax.vmap(lambda k: jax.random.fold_in(k, epoch_idx))(member_keys)
    perms = jax.vmap(lambda k: jax.random.permutation(k, n_train))(keys)
    if bootstrap:
        perms = jnp.take_along_axis(bootstrap_rows(member_keys, n_train), perms, axis=1)
    return perms[:, : n_batches * batch_size].reshape(-1, n_batches, batch_size).swapaxes(0, 1)


def _check_batches(batch_size: int, n_train: int) -> None:
    if n_train // batch_size < 1:
        raise PowerkitError(f"world_model.params.batch_size ({batch_size}) exceeds the {n_train} training transitions")


def make_host_epoch(member: WorldModelMember, tx: optax.GradientTransformation, batch_size: int,
                    n_train: int, bootstrap: bool = False) -> Callable:
    """An epoch fed from host memory: the same minibatches as ``make_epoch``, each gathered
    on the host and stepped by one jitted program (for frames too large for the device).

    A member that runs its ensemble in turn (``map_members``: conv members on a CPU) is
    instead stepped by one single-member program dispatched once per member: on XLA:CPU that
    trains 1.2x (M = 3, the CPU manifest) to 1.8x (M = 10) faster than all members in one
    program (docs/performance.md). The members' minibatches, keys and updates are the same
    either way."""
    _check_batches(batch_size, n_train)
    step_all = jax.jit(_step_all(member, tx))
    batches_fn = jax.jit(_epoch_batches, static_argnums=(2, 3, 4))
    one_at_a_time = bool(getattr(member, "map_members", False))

    def epoch(params, opt_state, member_keys, epoch_idx, data: HostRows):
        batches = np.asarray(batches_fn(member_keys, epoch_idx, n_train, batch_size, bootstrap))  # [n, M, B]
        reported = []
        if not one_at_a_time:
            for idx in batches:
                params, opt_state, r = step_all(params, opt_state, data.batch(idx))
                reported.append(r)
            return params, opt_state, jnp.stack(reported).mean(0)
        # Each member's own params and optimiser state, as a leading axis of one (step_all's shape).
        own = [jax.tree.map(lambda x: x[m:m + 1], (params, opt_state)) for m in range(batches.shape[1])]
        for idx in batches:
            batch = data.batch(idx)  # every member's minibatch, gathered on the host at once
            row = []
            for m, (p, o) in enumerate(own):
                p, o, r = step_all(p, o, jax.tree.map(lambda x: x[m:m + 1], batch))
                own[m] = (p, o)
                row.append(r)
            reported.append(jnp.concatenate(row))
        params, opt_state = jax.tree.map(lambda *xs: jnp.concatenate(xs), *own)
        return params, opt_state, jnp.stack(reported).mean(0)

    return epoch


def make_epoch(member: WorldModelMember, tx: optax.GradientTransformation, batch_size: int, n_train: int,
               bootstrap: bool = False) -> Callable:
    """A pure epoch over all members: ``(params, opt_state, member_keys, epoch, data) -> ...``."""
    _check_batches(batch_size, n_train)
    step_all = _step_all(member, tx)

    def epoch(params, opt_state, member_keys, epoch_idx, data: DeviceRows | EncodedRows):
        batches = _epoch_batches(member_keys, epoch_idx, n_train, batch_size, bootstrap)

        def body(carry, idx):  # idx [M, B]: each member its own minibatch
            params, opt_state = carry
            params, opt_state, reported = step_all(params, opt_state, data.batch(idx))
            return (params, opt_state), reported

        (params, opt_state), reported = jax.lax.scan(body, (params, opt_state), batches)
        return params, opt_state, reported.mean(0)

    return epoch


def make_eval(member: WorldModelMember, window_chunk: int = 256) -> Callable:
    """The training objective of every member on the whole of ``data``: ``[M]``. Windows
    (members with a ``horizon``) are measured ``window_chunk`` at a time (a whole split of
    windows at once would hold every window's frames), as the mean over the whole chunks."""

    def evaluate(params, data: DeviceRows | EncodedRows):
        if getattr(data, "horizon", None) is None:
            batch = data.all()
            return over_members(member, lambda p: member.loss(p, batch)[0])(params)
        chunks = max(1, data.size // window_chunk)
        starts = jnp.arange(chunks * min(window_chunk, data.size)).reshape(chunks, -1)
        per_chunk = jax.lax.map(
            lambda idx: over_members(member, lambda p: member.loss(p, data.batch(idx))[0])(params), starts)
        return per_chunk.mean(0)

    return evaluate


def make_host_eval(member: WorldModelMember, chunk: int = 4096) -> Callable:
    """``make_eval`` over a split in host memory, ``chunk`` rows at a time (row-weighted mean;
    windows ``chunk / horizon`` at a time)."""
    loss = jax.jit(lambda params, batch: over_members(member, lambda p: member.loss(p, batch)[0])(params))
    chunk = max(1, chunk // (member_horizon(member) or 1))

    def evaluate(params, data: HostRows):
        total, rows = 0.0, 0
        for start in range(0, data.size, chunk):
            idx = np.arange(start, min(start + chunk, data.size))
            total = total + loss(params, data.batch(idx)) * len(idx)
            rows += len(idx)
        return total / rows

    return evaluate


def feeds_from_host(member: WorldModelMember, feed: str, data: Transitions) -> bool:
    """``host``: always; ``device``: never; ``auto``: when the frames exceed HOST_FEED_BYTES,
    or are pixels on a CPU (a member with ``encode`` trains on its encoded rows on the device).

    On XLA:CPU, gathering minibatches of stacks from a split's frames inside the jitted epoch
    ran the conv members' training 6x slower than gathering them on the host (29 against 168
    frames/s, 3 members at batch 32 on 50k HalfCheetah frames, 2026-12-18)."""
    if feed == "auto":
        pixels_on_cpu = over_frames(member) and jax.default_backend() == "cpu"
        return getattr(member, "encode", None) is None and (data.frames.nbytes > HOST_FEED_BYTES or pixels_on_cpu)
    return feed == "host"


def member_keys_for(key: jax.Array, members: int) -> tuple[jax.Array, jax.Array]:
    """Per member: an init key and a data key. Member ``i`` depends only on ``split(key)[i]``."""
    keys = jax.random.split(key, members)
    both = jax.vmap(lambda k: jax.random.split(k))(keys)
    return both[:, 0], both[:, 1]


def lr_schedule(cfg: EnsembleTrainingParams) -> optax.Schedule:
    """Cosine from ``lr`` to ``lr × lr_final_fraction`` over ``max_steps`` (then flat)."""
    return optax.cosine_decay_schedule(cfg.lr, decay_steps=cfg.max_steps, alpha=cfg.lr_final_fraction)


@dataclass
class StoppingRule:
    """Per-member early stopping on the validation objective (host-side bookkeeping).

    A member stops at the first measurement that is both ``patience`` or more gradient steps
    and ``patience_measurements`` or more measurements after its best one (an improvement is a
    relative drop of ``min_improvement``); its kept params are those of its best measurement.
    ``patience=None`` never stops early (hold-out members train a fixed number of steps)."""

    members: int
    patience: int | None  # gradient steps
    min_improvement: float
    patience_measurements: int = 1
    best: np.ndarray = None
    best_step: np.ndarray = None
    stale_measurements: np.ndarray = None  # measurements since the best one
    stopped_at: np.ndarray = None  # 0: still training

    def __post_init__(self):
        m = self.members
        self.best, self.best_step = np.full(m, np.inf), np.zeros(m, np.int64)
        self.stale_measurements = np.zeros(m, np.int64)
        self.stopped_at = np.zeros(m, np.int64)

    def observe(self, step: int, val: np.ndarray) -> np.ndarray:
        """Record one measurement; returns the members whose kept params become the current ones."""
        active = self.stopped_at == 0
        improved = active & (val < self.best * (1 - self.min_improvement))
        self.best = np.where(improved, val, self.best)
        self.best_step = np.where(improved, step, self.best_step)
        self.stale_measurements = np.where(improved, 0, self.stale_measurements + 1)
        if self.patience is not None:
            stale = (step - self.best_step >= self.patience) & (self.stale_measurements >= self.patience_measurements)
            self.stopped_at = np.where(active & stale, step, self.stopped_at)
        return improved

    @property
    def all_stopped(self) -> bool:
        return bool((self.stopped_at > 0).all())

    def summary(self, step: int) -> dict[str, list]:
        """Per member: steps trained, the step of the kept params, and what stopped it."""
        by_patience = self.stopped_at > 0
        return {"steps": np.where(by_patience, self.stopped_at, step).tolist(),
                "best_step": self.best_step.tolist(),
                "stop_reason": ["patience" if p else ("steps" if self.patience is None else "cap")
                                for p in by_patience]}


def _select(mask: np.ndarray, new: Any, old: Any) -> Any:
    """Per member: ``new``'s params where ``mask``, else ``old``'s."""
    mask = jnp.asarray(mask)
    return jax.tree.map(lambda n, o: jnp.where(mask.reshape(-1, *([1] * (n.ndim - 1))), n, o), new, old)


def make_segment(member: WorldModelMember, tx: optax.GradientTransformation, cfg: EnsembleTrainingParams,
                 train, host: bool) -> tuple[Callable, int, int]:
    """``segment(params, opt_state, member_keys, first_epoch, data) -> (params, opt_state,
    mean minibatch objective [M])``: the whole epochs between two validation measurements
    (one program on the device, or minibatch by minibatch from the host). Returns it, its
    epochs and its gradient steps."""
    n_batches = train.size // cfg.batch_size
    epochs = max(1, round(cfg.eval_every / max(n_batches, 1)))
    if host:
        epoch_fn = make_host_epoch(member, tx, cfg.batch_size, train.size, cfg.bootstrap)

        def segment(params, opt_state, keys, first_epoch, data):
            losses = []
            for e in range(first_epoch, first_epoch + epochs):
                params, opt_state, loss = epoch_fn(params, opt_state, keys, e, data)
                losses.append(loss)
            return params, opt_state, jnp.stack(losses).mean(0)

        return segment, epochs, epochs * n_batches
    epoch_fn = make_epoch(member, tx, cfg.batch_size, train.size, cfg.bootstrap)

    def device_segment(params, opt_state, keys, first_epoch, data):
        def body(carry, e):
            params, opt_state, loss = epoch_fn(*carry, keys, e, data)
            return (params, opt_state), loss

        (params, opt_state), losses = jax.lax.scan(body, (params, opt_state), first_epoch + jnp.arange(epochs))
        return params, opt_state, losses.mean(0)

    return jax.jit(device_segment), epochs, epochs * n_batches


def available_memory_bytes() -> int | None:
    """Free memory of the default device: a GPU's allocator limit less what is in use, a
    CPU's available RAM (Linux's MemAvailable); None where neither is known."""
    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as f:
            kib = next(line.split()[1] for line in f if line.startswith("MemAvailable:"))
        return int(kib) * 1024
    except (OSError, StopIteration):
        return None


def training_step_bytes(member: WorldModelMember, tx: optax.GradientTransformation, example: Batch,
                        init_keys: jax.Array, batch_size: int) -> int:
    """Memory one training step of every member takes, as XLA compiles it (arguments,
    results and temporaries: activations kept for the backward pass), from shapes alone."""
    params = jax.eval_shape(lambda k: init_ensemble(member, k, example), init_keys)
    opt_state = jax.eval_shape(jax.vmap(tx.init), params)
    m = int(init_keys.shape[0])

    def minibatch(x, steps=()):
        x = np.asarray(x)
        return jax.ShapeDtypeStruct((m, batch_size, *steps, *x.shape[1:]), x.dtype)

    horizon = member_horizon(member)
    if horizon is None:
        batch = jax.tree.map(minibatch, example)
    else:  # windows: the start's observation, then every step's action, reward, observation
        batch = WindowBatch(minibatch(example.obs), minibatch(example.action, (horizon,)),
                            minibatch(example.reward, (horizon,)), minibatch(example.next_obs, (horizon,)),
                            jax.ShapeDtypeStruct((m, batch_size, horizon), jnp.float32))
    stats = jax.jit(_step_all(member, tx)).lower(params, opt_state, batch).compile().memory_analysis()
    if stats is None:
        return 0
    return int(stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes
               - stats.alias_size_in_bytes)


def refuse_too_large(member: WorldModelMember, tx: optax.GradientTransformation, example: Batch,
                     init_keys: jax.Array, cfg: EnsembleTrainingParams, split_bytes: int) -> None:
    """Refuse, before anything is allocated, an ensemble whose training step and
    device-resident frames would not fit the device: an estimate now, not an out-of-memory
    crash mid-epoch."""
    free = available_memory_bytes()
    if free is None:
        return
    step = training_step_bytes(member, tx, example, init_keys, cfg.batch_size)
    need = step + split_bytes
    if need > free:
        gib = 2.0**30
        raise PowerkitError(
            f"world_model: {int(init_keys.shape[0])} members at batch_size {cfg.batch_size} need about "
            f"{need / gib:.1f} GiB ({step / gib:.1f} GiB for one training step as XLA compiles it, "
            f"{split_bytes / gib:.1f} GiB of frames on the device), more than the {free / gib:.1f} GiB free on "
            f"{jax.devices()[0].platform}: lower world_model.params.batch_size or world_model.ensemble.members, "
            "narrow the layers (encoder_channels, decoder_channels), or keep the frames in host memory "
            "(world_model.params.feed: host). Nothing was trained; earlier stages are kept.")


def train_members(
    member: WorldModelMember,
    cfg: EnsembleTrainingParams,
    train_data: Transitions,
    val_data: Transitions,
    example: Batch,
    init_keys: jax.Array,
    data_keys: jax.Array,
    on_eval: Callable[[int, dict], None] | None = None,
    fixed_steps: int | None = None,
) -> tuple[Any, list[dict], dict[str, list]]:
    """Train ``len(init_keys)`` members together until each stops by patience (or the cap);
    ``fixed_steps``: exactly that many steps (whole epochs), no early stopping, final params.
    Returns the kept params (stacked), the history of measurements, and per member the
    steps, the kept params' step and the stop reason (``StoppingRule.summary``)."""
    tx = optax.adam(lr_schedule(cfg))
    host = feeds_from_host(member, cfg.feed, train_data)
    if over_frames(member):  # frames: the ensembles that can outgrow a device
        resident = 0 if host else train_data.frames.nbytes + val_data.frames.nbytes
        refuse_too_large(member, tx, example, init_keys, cfg, resident)
    params = init_ensemble(member, init_keys, example)
    opt_state = jax.vmap(tx.init)(params)
    if host:
        if getattr(member, "encode", None) is not None:
            raise PowerkitError("world_model.params.feed: host feeds raw rows, but this member trains on "
                                "rows it encodes on the device; use feed: device")
        horizon = member_horizon(member)
        train, val = HostRows.of(train_data, horizon), HostRows.of(val_data, horizon)
        eval_fn = make_host_eval(member)
    else:
        # ``encode`` sees one member's params: what it reads (fixed statistics) is the same in all.
        first = jax.tree.map(lambda x: x[0], params)
        train, val = training_rows(member, first, train_data), training_rows(member, first, val_data)
        eval_fn = jax.jit(make_eval(member))
    _check_batches(cfg.batch_size, train.size)
    # A fixed number of steps is one segment of the whole epochs nearest to it.
    seg_cfg = cfg if fixed_steps is None else cfg.model_copy(update={"eval_every": max(1, fixed_steps)})
    segment, epochs, steps_per_segment = make_segment(member, tx, seg_cfg, train, host)
    cap = cfg.max_steps if fixed_steps is None else steps_per_segment
    rule = StoppingRule(len(init_keys), None if fixed_steps is not None else cfg.patience, cfg.min_improvement,
                        cfg.patience_measurements)
    kept, history, step, epoch = params, [], 0, 0
    while step < cap and not rule.all_stopped:
        params, opt_state, train_loss = segment(params, opt_state, data_keys, epoch, train)
        epoch, step = epoch + epochs, step + steps_per_segment
        val_loss = np.asarray(eval_fn(params, val))
        train_loss = np.asarray(train_loss)
        if not (np.isfinite(train_loss).all() and np.isfinite(val_loss).all()):
            raise PowerkitError(f"world_model: loss became non-finite after {step} steps; "
                                "try a lower world_model.params.lr")
        kept = _select(rule.observe(step, val_loss) if fixed_steps is None else np.ones(len(val_loss), bool),
                       params, kept)
        row = {"step": step, "train_minibatch_loss": train_loss.tolist(), "val_loss": val_loss.tolist()}
        history.append(row)
        if on_eval is not None:
            on_eval(min(step, cap) - 1, row)
    return kept, history, rule.summary(step)


def split_metrics(member: WorldModelMember, params: Any, data: Transitions, target_var: np.ndarray | None,
                  chunk: int = 8192) -> dict[str, Any]:
    """Errors of every member's ``apply`` on the whole of ``data``, in the env's own units.

    Per member: ``mse`` (mean over rows and the dimensions of [next_obs, reward]),
    ``half_mse`` (½·MSE: ``mean(optax.l2_loss)``, the paper prototype's convention),
    ``normalised_mse`` (each dimension's MSE over its variance on the training split, mean
    over dimensions that vary), and both per dimension (vector observations). On frames,
    ``pixel_metrics`` instead."""
    if over_frames(member):
        return pixel_metrics(member, params, data)

    @jax.jit
    def sq_err_sums(params, batch):
        def one(p):
            next_obs, reward, _ = member.apply(p, batch.obs, batch.action)
            err = jnp.concatenate([(next_obs - batch.next_obs).reshape(len(reward), -1),
                                   (reward - batch.reward)[:, None]], axis=1)
            return (err.astype(jnp.float32) ** 2).sum(0)
        return over_members(member, one)(params)

    total = 0.0
    for start in range(0, len(data), chunk):
        batch = data.batch(np.arange(start, min(start + chunk, len(data))))
        batch = Batch(jnp.asarray(batch.obs, jnp.float32), batch.action, batch.reward,
                      jnp.asarray(batch.next_obs, jnp.float32))
        total = total + np.asarray(sq_err_sums(params, batch), np.float64)
    per_dim = total / len(data)  # [M, D]
    varies = target_var > 1e-12
    normalised = np.where(varies, per_dim / np.where(varies, target_var, 1.0), np.nan)
    out = {"transitions": len(data), "mse": per_dim.mean(1).tolist(), "half_mse": (0.5 * per_dim.mean(1)).tolist(),
           "normalised_mse": np.nanmean(normalised, 1).tolist() if varies.any() else [float("nan")] * len(per_dim)}
    if len(member.obs_shape) == 1:
        out["mse_per_dim"] = per_dim.tolist()
        out["normalised_mse_per_dim"] = [[None if np.isnan(v) else float(v) for v in row] for row in normalised]
    return out


def pixel_metrics(member: WorldModelMember, params: Any, data: Transitions, chunk: int = 512) -> dict[str, Any]:
    """A frame model's errors on ``data`` beside two trivial predictors of the same frames:
    per member the next frame's pixel MSE on [0, 1] frames (``mse``, Table 3's convention for
    cheetah-run; ``half_mse`` its half) and the reward's MSE; ``copy_last_frame_mse`` (the
    next frame is the last one) and ``mean_frame_mse`` (every next frame is the mean frame
    of ``data``). A model that does not beat both has learned nothing about the motion."""
    @jax.jit
    def sums(params, batch):
        def one(p):
            next_obs, reward, _ = member.apply(p, batch.obs, batch.action)
            frame_err = (next_obs[..., -3:] - batch.next_obs[..., -3:]) / 255.0
            return jnp.stack([(frame_err**2).mean((1, 2, 3)).sum(), ((reward - batch.reward) ** 2).sum()])
        return over_members(member, one)(params)

    mean_frame = np.zeros(data.frames.shape[1:], np.float64)
    for start in range(0, len(data), chunk):
        mean_frame += data.observe(data.next_index[start:start + chunk])[..., -3:].sum(0) / len(data)
    total, copy_last, to_mean = 0.0, 0.0, 0.0
    for start in range(0, len(data), chunk):
        batch = data.batch(np.arange(start, min(start + chunk, len(data))))
        total = total + np.asarray(sums(params, Batch(jnp.asarray(batch.obs, jnp.float32), batch.action,
                                                      batch.reward, jnp.asarray(batch.next_obs, jnp.float32))),
                                   np.float64)
        target = batch.next_obs[..., -3:].astype(np.float64) / 255.0
        copy_last += ((batch.obs[..., -3:] / 255.0 - target) ** 2).mean((1, 2, 3)).sum()
        to_mean += ((mean_frame / 255.0 - target) ** 2).mean((1, 2, 3)).sum()
    n = len(data)
    return {"transitions": n, "mse": (total[:, 0] / n).tolist(), "half_mse": (0.5 * total[:, 0] / n).tolist(),
            "reward_mse": (total[:, 1] / n).tolist(), "copy_last_frame_mse": copy_last / n,
            "mean_frame_mse": to_mean / n}


OPEN_LOOP_HORIZONS = (1, 5, 10, 20, 50)


def episode_windows(data: Transitions, length: int, chunk: int = 65536) -> np.ndarray:
    """Rows ``[E, length]``: per episode of ``data``, its first ``length`` rows in a row that
    chain (each row's next observation is the following row's observation), in time order
    (rows sorted by their frame within an episode). An episode with no such run is left out,
    e.g. one a subsample of single rows kept only scattered rows of."""
    order = np.lexsort((data.obs_index, data.episode_id))
    episode = data.episode_id[order]
    nxt, following = data.next_index[order[:-1]], data.obs_index[order[1:]]
    same_episode = episode[:-1] == episode[1:]
    link = same_episode & (nxt == following)
    for lo in range(0, len(link), chunk):  # frames stored twice (a file's own copies): compare values
        part = np.flatnonzero(same_episode[lo:lo + chunk] & (nxt[lo:lo + chunk] != following[lo:lo + chunk])) + lo
        if len(part):
            link[part] = (data.frames[nxt[part]] == data.frames[following[part]]).reshape(len(part), -1).all(1)
    breaks = np.concatenate([[0], np.cumsum(~link)])  # breaks[k]: unlinked rows among the first k
    starts = np.arange(max(len(order) - length + 1, 0))
    starts = starts[breaks[starts + length - 1] == breaks[starts]]
    if len(starts) == 0:
        return np.zeros((0, length), np.int64)
    _, first = np.unique(episode[starts], return_index=True)
    return order[starts[first][:, None] + np.arange(length)]


def open_loop_error(member: WorldModelMember, params: Any, data: Transitions,
                    horizons: tuple[int, ...] = OPEN_LOOP_HORIZONS, episodes: int = 32,
                    seed: int = 0) -> dict[str, Any] | None:
    """How far a member's predictions carry: from a real observation of up to ``episodes`` of
    ``data``'s episodes (the start of each one's first ``max(horizons)`` chained rows,
    ``episode_windows``; chosen by ``seed``), each member steps open loop on the recorded
    actions, feeding back its own predictions.
    Per member and horizon h: the median over episodes of the h-th predicted observation's
    squared error, per dimension over the observations' variance in ``data``, mean over
    dimensions (0: exact; about 2: as far off as an unrelated state of the data); on frames,
    the newest frame's pixel MSE on [0, 1] frames. Horizons
    longer than every chained run are dropped; None when that leaves none. One-step errors
    say little about 1000-step rollouts: this does."""
    horizons = tuple(sorted(horizons))
    rows = np.zeros((0, 0), np.int64)
    while horizons and len(rows := episode_windows(data, horizons[-1])) == 0:
        horizons = horizons[:-1]
    if not horizons:
        return None
    rows = rows[np.sort(np.random.default_rng(seed).permutation(len(rows))[:episodes])]
    start = jnp.asarray(data.observe(data.obs_index[rows[:, 0]]), jnp.float32)
    actions = jnp.asarray(np.swapaxes(data.action[rows], 0, 1))  # [H, E, ...]
    truth = np.asarray(data.observe(data.next_index[rows]), np.float64)  # [E, H, *obs]
    pixels = len(data.obs_shape) == 3
    if pixels:  # frames: the newest frame's pixel MSE on [0, 1] (what the conv member's loss reports)
        truth = truth[..., -3:] / 255.0
        var = np.ones(1)
    else:
        var = np.maximum(np.asarray(data.frames, np.float64).reshape(len(data.frames), -1).var(0), 1e-12)

    rollouts = jax.jit(lambda p: open_loop(member, p, start, actions))  # [M, H, E, *obs]
    predicted = np.swapaxes(np.asarray(rollouts(params), np.float64), 1, 2)  # [M, E, H, *obs]
    if pixels:
        predicted = predicted[..., -3:] / 255.0
    sq = ((predicted - truth[None]) ** 2).reshape(*predicted.shape[:3], -1) / var
    with np.errstate(invalid="ignore", over="ignore"):
        err = np.where(np.isfinite(sq), sq, np.inf).mean(-1)  # [M, E, H]; a runaway state counts as inf
    per_member = np.median(err[:, :, [h - 1 for h in horizons]], axis=1)  # [M, len(horizons)]
    return {"horizons": list(horizons), "episodes": len(rows), "per_member": per_member.tolist(),
            "median": np.median(per_member, 0).tolist()}


def target_variance(data: Transitions, chunk: int = 65536) -> np.ndarray:
    """Per dimension of [next_obs - obs, reward] (reward last): variance over ``data``."""
    n, s, s2 = 0, 0.0, 0.0
    for start in range(0, len(data), chunk):
        b = data.batch(np.arange(start, min(start + chunk, len(data))))
        y = Batch(*(np.asarray(x, np.float64) for x in (b.obs, b.action, b.reward, b.next_obs))).targets()
        n, s, s2 = n + len(y), s + y.sum(0), s2 + (y**2).sum(0)
    mean = s / n
    return np.maximum(s2 / n - mean**2, 0.0)


DIVERGED_FACTOR = 10.0  # a member whose validation loss ends this far above the median diverged


def flag_diverged(val_loss: list[float]) -> list[bool]:
    val = np.asarray(val_loss, np.float64)
    return (val > DIVERGED_FACTOR * np.median(val)).tolist()


FITTING_STACKS = 256  # rows whose stacks a frame member's init sees (evenly spread)


def fitting_example(member: WorldModelMember, data: Transitions) -> Batch:
    """What members fit fixed statistics on at init: every row. Over frames, every row's
    action and reward but only ``FITTING_STACKS`` rows' stacks, spread evenly over the split:
    a stack per row would copy each frame 2k times (1.8 GB at 5e4 rows of three 64px frames);
    a conv member's statistics are its rewards' (``ConvMember.init``) and, for a latent one,
    the mean frame (``LatentConvMember.init``)."""
    if not over_frames(member):
        return data.batch(np.arange(len(data)))
    few = data.batch(np.unique(np.linspace(0, len(data) - 1, min(FITTING_STACKS, len(data))).astype(np.int64)))
    return Batch(few.obs, np.asarray(data.action), np.asarray(data.reward), few.next_obs)


def train_ensemble(member: WorldModelMember, params: EnsembleTrainingParams, ensemble, ctx,
                   dataset: Transitions) -> TrainedEnsemble:
    """An ensemble of ``ensemble.members`` members (plus ``ensemble.holdout`` hold-out ones)
    of ``member`` on ``dataset``."""
    k_split, k_members = jax.random.split(ctx.key)
    train_data, val_data = split_dataset(dataset, params.val_fraction, k_split)
    example = fitting_example(member, train_data)
    k_main, k_holdout = jax.random.split(k_members)
    init_keys, data_keys = member_keys_for(k_main, ensemble.members)
    stacked, history, training = train_members(
        member, params, train_data, val_data, example, init_keys, data_keys,
        on_eval=ctx.progress_callback("world_model", params.max_steps))
    # Per-dimension variances of vector targets; frames are measured in pixels (pixel_metrics).
    var = target_variance(train_data) if len(member.obs_shape) == 1 else None
    metrics = {"train": split_metrics(member, stacked, train_data, var),
               "val": split_metrics(member, stacked, val_data, var)}
    training["diverged"] = flag_diverged(metrics["val"].get("normalised_mse", metrics["val"]["mse"]))
    if any(training["diverged"]):
        warnings.warn(f"world_model: members {np.flatnonzero(training['diverged']).tolist()} diverged (validation "
                      f"loss above {DIVERGED_FACTOR:g}x the members' median); results.json flags them", stacklevel=2)
    result = TrainedEnsemble(member, stacked, ensemble.members, history, training, metrics, target_var=var)
    result.measure_open_loop("val", val_data)
    if ensemble.holdout:
        # As in the paper (§4.3): hold-out members learn from the split the others never saw,
        # so their dynamics are an independent check. They are reference models, tuned on
        # nothing: as many gradient steps as the median training member's kept params had.
        if len(val_data) < params.batch_size:
            raise PowerkitError(
                f"world_model.ensemble.holdout: the held-out split has {len(val_data)} transitions, fewer than "
                f"batch_size {params.batch_size}; raise val_fraction or lower batch_size"
            )
        steps = int(np.median(training["best_step"]))
        h_init, h_data = member_keys_for(k_holdout, ensemble.holdout)
        result.holdout_params, result.holdout_history, result.holdout_training = train_members(
            member, params, val_data, train_data, example, h_init, h_data,
            on_eval=ctx.progress_callback("world_model_holdout", steps), fixed_steps=steps,
        )
        result.holdout_metrics = {"val": split_metrics(member, result.holdout_params, val_data, var),
                                  "train": split_metrics(member, result.holdout_params, train_data, var)}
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
