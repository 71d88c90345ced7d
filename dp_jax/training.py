"""Train state, optimizer, EMA and the compiled training step. Pure functions; the loop lives in `dp_jax.train`.

The dataset lives on the device (`DeviceData`): every array of the replay buffer plus a table of padded windows
(`dp_jax.data.sequence.window_index_table`). Each optimizer step draws window indices on the device and gathers
its batch with one indexing op, so no host work sits between steps.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from dp_jax.models.transformer import weight_decay_mask
from dp_jax.policy import DiffusionPolicy


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # () int32, optimizer updates done
    params: Any
    ema_params: Any  # used for evaluation, checkpoints and export
    opt_state: Any
    rng: jax.Array  # (2,) uint32 raw key data, so checkpoints hold plain arrays


@flax.struct.dataclass
class DeviceData:
    arrays: Mapping[str, jax.Array]  # {key: (n_steps, ...)} the whole replay buffer
    windows: jax.Array  # (n_windows, Tp) int32 buffer indices of each training window, padding included


def learning_rate_schedule(config: ml_collections.ConfigDict) -> optax.Schedule:
    """Linear warmup from 0, then cosine decay to 0 at config.train.num_steps; stepped per batch."""
    o = config.optim
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=o.learning_rate,
        warmup_steps=o.warmup_steps,
        decay_steps=max(config.train.num_steps, o.warmup_steps + 1),
        end_value=0.0,
    )


def make_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
    """AdamW (config.optim) on the warmup-cosine schedule; the transformer skips decay on biases, norms, pos-embs."""
    o = config.optim
    schedule = learning_rate_schedule(config)
    mask = weight_decay_mask if config.policy.backbone == "transformer" else None
    return optax.adamw(schedule, b1=o.b1, b2=o.b2, eps=o.eps, weight_decay=o.weight_decay, mask=mask)


def ema_decay(step: jax.Array, power: float, max_decay: float) -> jax.Array:
    """Decay for the EMA update after `step` updates: 1 - (1 + step)^-power, clipped to [0, max_decay]."""
    decay = 1.0 - (1.0 + step.astype(jnp.float32)) ** -power
    return jnp.clip(decay, 0.0, max_decay)


def create_train_state(
    policy: DiffusionPolicy,
    optimizer: optax.GradientTransformation,
    rng: jax.Array,
    example_obs: Mapping[str, jax.Array],
) -> TrainState:
    init_rng, state_rng = jax.random.split(rng)
    params = policy.init(init_rng, example_obs)
    ema_params = jax.tree.map(lambda p: jnp.array(p, copy=True), params)  # own buffers: the state is donated
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        ema_params=ema_params,
        opt_state=optimizer.init(params),
        rng=jax.random.key_data(state_rng),
    )


def sample_batch(policy: DiffusionPolicy, data: DeviceData, rng: jax.Array, batch_size: int) -> dict:
    """Draws batch_size windows uniformly (with replacement). Observations (B, To, ...), action (B, Tp, Da)."""
    idx = jax.random.randint(rng, (batch_size,), 0, data.windows.shape[0])
    rows = data.windows[idx]
    obs_rows = rows[:, : policy.n_obs_steps]
    batch = {k: data.arrays[k][obs_rows] for k in policy.obs_keys}
    batch["action"] = data.arrays["action"][rows]
    return batch


def apply_gradients(
    state: TrainState, grads, optimizer: optax.GradientTransformation, ema_power: float, ema_max_decay: float
) -> TrainState:
    """One AdamW update of state.params from grads, then the EMA update of state.ema_params; step + 1."""
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    decay = ema_decay(state.step, ema_power, ema_max_decay)
    ema_params = jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, state.ema_params, params)
    return state.replace(step=state.step + 1, params=params, ema_params=ema_params, opt_state=opt_state)


def make_train_step(
    policy: DiffusionPolicy,
    optimizer: optax.GradientTransformation,
    config: ml_collections.ConfigDict,
    mesh: Mesh,
    shardings: TrainState | None = None,
) -> Callable:
    """Returns a jitted `(state, data) -> (state, metrics)` running config.train.steps_per_call updates.

    The batch is sharded over the mesh's "data" axis; the state keeps `shardings` (`state_shardings`; None: as
    given), so the same program runs on one device or many, replicated or FSDP-style. Every device draws the same
    window indices from the replicated RNG and gathers only its own slice of the batch: the global batch and its
    samples do not depend on the device count. The state's buffers are donated. metrics["loss"] is
    (steps_per_call,).
    """
    batch_size = config.train.batch_size
    power, max_decay = config.ema.power, config.ema.max_decay
    batch_sharding = NamedSharding(mesh, P("data"))

    def one_step(state: TrainState, data: DeviceData):
        rng = jax.random.wrap_key_data(state.rng)
        rng, batch_rng, loss_rng = jax.random.split(rng, 3)
        batch = sample_batch(policy, data, batch_rng, batch_size)
        batch = jax.lax.with_sharding_constraint(batch, batch_sharding)
        loss, grads = jax.value_and_grad(policy.loss)(state.params, batch, loss_rng)
        new_state = apply_gradients(state, grads, optimizer, power, max_decay)
        return new_state.replace(rng=jax.random.key_data(rng)), loss

    def train_step(state: TrainState, data: DeviceData):
        state, losses = jax.lax.scan(
            lambda s, _: one_step(s, data), state, None, length=config.train.steps_per_call
        )
        return state, {"loss": losses}

    if shardings is None:
        return jax.jit(train_step, donate_argnums=0)
    return jax.jit(train_step, donate_argnums=0, out_shardings=(shardings, NamedSharding(mesh, P())))


def make_val_loss(policy: DiffusionPolicy, batch_size: int) -> Callable:
    """Returns a jitted `(params, data, rng) -> loss` on one batch of data.windows, without augmentation/dropout."""

    def val_loss(params, data: DeviceData, rng: jax.Array) -> jax.Array:
        batch_rng, loss_rng = jax.random.split(rng)
        batch = sample_batch(policy, data, batch_rng, batch_size)
        return policy.loss(params, batch, loss_rng, train=False)

    return jax.jit(val_loss)


def make_mesh(num_devices: int = 0) -> Mesh:
    """A 1-D mesh with the axis "data" over the first num_devices devices (0: every device of every process)."""
    devices = jax.devices()
    if num_devices:
        if num_devices > len(devices):
            raise ValueError(f"config.train.num_devices={num_devices}, but only {len(devices)} devices exist")
        devices = devices[:num_devices]
    return Mesh(np.array(devices), ("data",))


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, NamedSharding(mesh, P()))


# Leaves smaller than this stay replicated under shard_params: splitting them saves little memory and costs a
# collective each.
MIN_SHARDED_SIZE = 2**14


def leaf_sharding(shape: tuple[int, ...], mesh: Mesh, shard: bool) -> NamedSharding:
    """Replicated, or (shard) split over "data" along the largest axis divisible by the mesh size (FSDP-style)."""
    if shard and mesh.size > 1 and int(np.prod(shape)) >= MIN_SHARDED_SIZE:
        axes = [i for i in np.argsort(shape)[::-1] if shape[i] % mesh.size == 0]
        if axes:
            spec = [None] * len(shape)
            spec[axes[0]] = "data"
            return NamedSharding(mesh, P(*spec))
    return NamedSharding(mesh, P())


def state_shardings(abstract_state: TrainState, mesh: Mesh, shard_params: bool) -> TrainState:
    """Shardings for every leaf of a train state: parameters, EMA and optimizer moments replicated (data
    parallel) or split over devices (shard_params); step and RNG replicated."""
    return jax.tree.map(lambda leaf: leaf_sharding(tuple(leaf.shape), mesh, shard_params), abstract_state)
