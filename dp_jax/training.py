"""Train state, optimizer, EMA and the compiled training step. Pure functions; the loop lives in `dp_jax.train`.

The dataset lives on the device (`DeviceData`): every array of the replay buffer plus a table of padded windows
(`dp_jax.data.sequence.window_index_table`). Each optimizer step draws window indices on the device and gathers
its batch with one indexing op, so no host work sits between steps.

Parameters, their EMA and the AdamW moments are stored as a few flat float32 vectors (`ParamLayout`), so the
optimizer and EMA update is one elementwise pass over each vector. Kept as a tree of hundreds of leaves, XLA on the
GPU emits one update kernel per leaf (it does not fuse them horizontally), most of them for biases and norm scales
of a few hundred floats (benchmarks/NOTES.md, session 8). The model sees the tree: `TrainState.params` and
`TrainState.ema_params` slice it out of the flat vectors.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from dp_jax.models.transformer import TransformerDenoiser, weight_decay_mask
from dp_jax.policy import DiffusionPolicy

# Flat vectors are padded to a multiple of this, so that shard_params splits them evenly over a mesh of 1-8 devices
# (or any power of two up to 128).
FLAT_PAD_MULTIPLE = 2**7 * 3 * 5 * 7
# Leaves per flat vector. The backward pass yields one gradient per leaf, and XLA fuses their concatenation into
# the update kernel only up to about this many operands; past it (a 96-leaf vector of the Push-T image CNN) it
# writes the concatenated gradient to memory first, a GB more traffic per step. Seen in the step compiled for an
# H100 (benchmarks/gpu_kernel_count.py).
LEAVES_PER_VECTOR = 64


@dataclasses.dataclass(frozen=True)
class ParamLayout:
    """Where each leaf of a float32 parameter tree lives in flat vectors (chunks of each weight-decay group).

    groups: ((name, leaf indices), ...), names "decay_<k>" / "no_decay_<k>" for chunks of at most LEAVES_PER_VECTOR
    leaves of each weight-decay group; each group's vector holds its leaves raveled in this order, then zeros up to
    `sizes[name]` (a multiple of FLAT_PAD_MULTIPLE). Static and hashable, so it rides in the train state as
    metadata.
    """

    treedef: Any
    shapes: tuple[tuple[int, ...], ...]
    groups: tuple[tuple[str, tuple[int, ...]], ...]

    @property
    def n_params(self) -> int:
        """Parameters in the tree (the vectors' padding not counted)."""
        return sum(math.prod(shape) for shape in self.shapes)

    @property
    def sizes(self) -> tuple[tuple[str, int], ...]:
        """((name, padded vector length), ...) in the order of groups."""
        return tuple(
            (name, -(-sum(math.prod(self.shapes[i]) for i in idx) // FLAT_PAD_MULTIPLE) * FLAT_PAD_MULTIPLE)
            for name, idx in self.groups
        )

    @classmethod
    def of(cls, params, decay_mask) -> ParamLayout:
        """decay_mask: a tree of bools like params (True: the leaf gets weight decay)."""
        leaves, treedef = jax.tree.flatten(params)
        mask = jax.tree.leaves(decay_mask)
        groups = []
        for prefix, flag in (("decay", True), ("no_decay", False)):
            idx = [i for i, m in enumerate(mask) if bool(m) == flag]
            for k in range(0, len(idx), LEAVES_PER_VECTOR):
                groups.append((f"{prefix}_{k // LEAVES_PER_VECTOR}", tuple(idx[k : k + LEAVES_PER_VECTOR])))
        return cls(treedef, tuple(tuple(x.shape) for x in leaves), tuple(groups))

    def ravel(self, params) -> dict[str, jax.Array]:
        """Tree -> {name: (size,) float32}, zero-padded."""
        leaves = jax.tree.leaves(params)
        flat = {}
        for (name, idx), (_, size) in zip(self.groups, self.sizes):
            parts = [jnp.ravel(leaves[i]).astype(jnp.float32) for i in idx]
            n = sum(p.size for p in parts)
            flat[name] = jnp.concatenate([*parts, jnp.zeros((size - n,), jnp.float32)])
        return flat

    def unravel(self, flat: Mapping[str, jax.Array]):
        """{name: (size,)} -> the parameter tree (slices of the vectors; the padding is dropped)."""
        leaves = [None] * len(self.shapes)
        for name, idx in self.groups:
            offset = 0
            for i in idx:
                n = int(np.prod(self.shapes[i]))
                leaves[i] = flat[name][offset : offset + n].reshape(self.shapes[i])
                offset += n
        return jax.tree.unflatten(self.treedef, leaves)


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # () int32, optimizer updates done
    flat_params: dict[str, jax.Array]  # {name: (size,) float32}, see ParamLayout
    flat_ema: dict[str, jax.Array]  # the EMA of flat_params, used for evaluation, checkpoints and export
    opt_state: Any  # AdamW's state over flat_params
    rng: jax.Array  # (2,) uint32 raw key data, so checkpoints hold plain arrays
    layout: ParamLayout = flax.struct.field(pytree_node=False)

    @property
    def params(self):
        """The parameter tree the model takes."""
        return self.layout.unravel(self.flat_params)

    @property
    def ema_params(self):
        """The EMA parameter tree (evaluation, export)."""
        return self.layout.unravel(self.flat_ema)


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
    """AdamW (config.optim) on the warmup-cosine schedule, over a train state's flat parameter vectors: weight
    decay on the "decay_*" vectors only (`decay_mask` says which leaves are in them). config.optim.mu_dtype stores
    the first moment in that dtype ("bfloat16" halves its bytes; the second moment stays float32)."""
    o = config.optim
    schedule = learning_rate_schedule(config)

    def mask(flat):
        return {name: name.startswith("decay_") for name in flat}

    mu_dtype = jnp.dtype(o.get("mu_dtype", "float32"))  # absent from the configs of workdirs written before it
    return optax.adamw(
        schedule, b1=o.b1, b2=o.b2, eps=o.eps, weight_decay=o.weight_decay, mask=mask, mu_dtype=mu_dtype
    )


def decay_mask(policy: DiffusionPolicy, params):
    """Which parameters get weight decay: all for the U-Net; for the transformer, as in the reference, Dense
    kernels only (no decay on biases, norms or position embeddings)."""
    if isinstance(policy.net.denoiser, TransformerDenoiser):
        return weight_decay_mask(params)
    return jax.tree.map(lambda _: True, params)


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
    return train_state_of(params, decay_mask(policy, params), optimizer, state_rng)


def train_state_of(params, mask, optimizer: optax.GradientTransformation, rng: jax.Array) -> TrainState:
    """The step-0 train state of a float32 parameter tree; mask: like params, True where weight decay applies."""
    layout = ParamLayout.of(params, mask)
    flat = layout.ravel(params)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        flat_params=flat,
        flat_ema=jax.tree.map(lambda p: jnp.array(p, copy=True), flat),  # own buffers: the state is donated
        opt_state=optimizer.init(flat),
        rng=jax.random.key_data(rng),
        layout=layout,
    )


def sample_batch(policy: DiffusionPolicy, data: DeviceData, rng: jax.Array, batch_size: int) -> dict:
    """Draws batch_size windows uniformly (with replacement). Observations (B, To, ...), action (B, Tp, Da)."""
    idx = jax.random.randint(rng, (batch_size,), 0, data.windows.shape[0])
    rows = data.windows[idx]
    obs_rows = rows[:, : policy.n_obs_steps]
    batch = {k: data.arrays[k][obs_rows] for k in policy.obs_keys}
    batch["action"] = data.arrays["action"][rows]
    return batch


def apply_gradients(state: TrainState, grads, optimizer: optax.GradientTransformation) -> TrainState:
    """One AdamW update of the parameters from grads (a tree like state.params); step + 1. The EMA is
    `update_ema`'s; in one compiled step the two are elementwise over the same flat vectors, so XLA fuses them
    into one pass per vector."""
    flat_grads = state.layout.ravel(grads)
    updates, opt_state = optimizer.update(flat_grads, state.opt_state, state.flat_params)
    flat = optax.apply_updates(state.flat_params, updates)
    return state.replace(step=state.step + 1, flat_params=flat, opt_state=opt_state)


def update_ema(state: TrainState, power: float, max_decay: float, every: int = 1) -> TrainState:
    """The EMA update after the last of `every` optimizer updates: ema <- d^every * ema + (1 - d^every) * params,
    with d = ema_decay of that last update (state.step - 1 updates before it). every=1 is the reference's update
    after each step. every=N touches the EMA once per N steps, as ema_pytorch's `update_every` does, but with the
    decay raised to the N so that the average spans as many steps as the reference's; it saves the EMA's bytes
    (a read and a write of every parameter) on N - 1 of N steps."""
    decay = ema_decay(state.step - 1, power, max_decay) ** every
    ema = jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, state.flat_ema, state.flat_params)
    return state.replace(flat_ema=ema)


def make_train_step(
    policy: DiffusionPolicy,
    optimizer: optax.GradientTransformation,
    config: ml_collections.ConfigDict,
    mesh: Mesh,
    shardings: TrainState | None = None,
) -> Callable:
    """Returns a jitted `(state, data) -> (state, metrics)` running config.train.steps_per_call updates.

    The batch is sharded over the mesh's "data" axis; the state keeps `shardings` (`state_shardings`; None: as
    given), so the same program runs on one device or many, replicated or FSDP-style. With None, place the state on
    the mesh first (`replicate`): one not yet on it comes back on it, and the second call compiles again. Every
    device draws the same window indices from the replicated RNG and gathers only its own slice of the batch: the
    global batch and its samples do not depend on the device count. The state's buffers are donated.
    metrics["loss"] is (steps_per_call,).
    """
    batch_size, steps_per_call = config.train.batch_size, config.train.steps_per_call
    power, max_decay = config.ema.power, config.ema.max_decay
    every = config.ema.every
    if every < 1 or steps_per_call % every:
        raise ValueError(
            f"config.ema.every ({every}) must be >= 1 and divide config.train.steps_per_call ({steps_per_call})"
        )
    batch_sharding = NamedSharding(mesh, P("data"))

    def one_step(state: TrainState, data: DeviceData):
        rng = jax.random.wrap_key_data(state.rng)
        rng, batch_rng, loss_rng = jax.random.split(rng, 3)
        batch = sample_batch(policy, data, batch_rng, batch_size)
        batch = jax.lax.with_sharding_constraint(batch, batch_sharding)
        loss, grads = jax.value_and_grad(policy.loss)(state.params, batch, loss_rng)
        new_state = apply_gradients(state, grads, optimizer)
        return new_state.replace(rng=jax.random.key_data(rng)), loss

    def steps_then_ema(state: TrainState, data: DeviceData):
        """`every` optimizer steps, then one EMA update standing for them (with every=1 XLA drops the inner loop
        of one trip, so AdamW and the EMA fuse as in a single step)."""
        state, losses = jax.lax.scan(lambda s, _: one_step(s, data), state, None, length=every)
        return update_ema(state, power, max_decay, every), losses

    def train_step(state: TrainState, data: DeviceData):
        state, losses = jax.lax.scan(
            lambda s, _: steps_then_ema(s, data), state, None, length=steps_per_call // every
        )
        return state, {"loss": losses.reshape(steps_per_call)}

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
