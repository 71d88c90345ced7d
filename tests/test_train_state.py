"""The flat train state (training.ParamLayout): round trips, grouping, and AdamW + EMA equal to the per-leaf
update it replaces (optax.adamw on the parameter tree, with the reference's weight-decay mask)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import pusht
from dp_jax import normalizer, training
from dp_jax.models.transformer import weight_decay_mask
from dp_jax.policy import DiffusionPolicy

TO = 2


def test_layout_round_trips_pads_and_chunks_the_leaves():
    rng = np.random.default_rng(0)
    tree = {f"w{i:03d}": rng.normal(size=(i % 7 + 1, 3)).astype(np.float32) for i in range(150)}
    mask = {k: int(k[1:]) % 3 != 0 for k in tree}  # a third without decay
    layout = training.ParamLayout.of(tree, mask)
    flat = layout.ravel(tree)
    back = layout.unravel(flat)
    for k, leaf in tree.items():
        np.testing.assert_array_equal(back[k], leaf)
    sizes = dict(layout.sizes)
    groups = dict(layout.groups)
    assert all(len(idx) <= training.LEAVES_PER_VECTOR for idx in groups.values())
    assert sum(len(idx) for idx in groups.values()) == len(tree)
    assert [n for n in groups if n.startswith("decay_")] == ["decay_0", "decay_1"]  # 100 leaves, 64 per vector
    leaves = list(tree.values())  # dict leaves are in key order
    for name, idx in groups.items():
        assert all(mask[f"w{i:03d}"] == name.startswith("decay_") for i in idx)
        n = sum(leaves[i].size for i in idx)
        assert flat[name].shape == (sizes[name],) and sizes[name] % training.FLAT_PAD_MULTIPLE == 0
        assert sizes[name] - n < training.FLAT_PAD_MULTIPLE and not np.any(np.asarray(flat[name][n:]))


@pytest.mark.parametrize("backbone", ["unet", "transformer"])
def test_flat_update_equals_per_leaf_adamw_and_ema(backbone):
    config = pusht.get_config("smoke")
    rng = np.random.default_rng(1)
    # 160 leaves named like flax's: the vectors come in several chunks, and the transformer's mask has both groups.
    params = {
        f"layer{i}": {"kernel": rng.normal(size=(8, i % 5 + 1)), "bias": rng.normal(size=(i % 5 + 1,))}
        for i in range(80)
    }
    params = jax.tree.map(lambda x: x.astype(np.float32), params)
    mask = weight_decay_mask(params) if backbone == "transformer" else jax.tree.map(lambda _: True, params)
    optimizer = training.make_optimizer(config)
    state = training.train_state_of(params, mask, optimizer, jax.random.PRNGKey(0))
    # The reference: optax.adamw over the tree with the same mask (the transformer's is the reference code's).
    o = config.optim
    tree_opt = optax.adamw(
        training.learning_rate_schedule(config), o.b1, o.b2, o.eps, weight_decay=o.weight_decay, mask=mask
    )
    tree_state, ema = tree_opt.init(params), params
    update = jax.jit(
        lambda s, g: training.update_ema(
            training.apply_gradients(s, g, optimizer), config.ema.power, config.ema.max_decay
        )
    )
    for step in range(3):
        grads = jax.tree.map(lambda p: rng.normal(size=p.shape).astype(np.float32), params)
        state = update(state, grads)
        updates, tree_state = tree_opt.update(grads, tree_state, params)
        params = optax.apply_updates(params, updates)
        d = float(training.ema_decay(jnp.asarray(step), config.ema.power, config.ema.max_decay))
        ema = jax.tree.map(lambda e, p, d=d: d * e + (1 - d) * p, ema, params)
    for got, want in ((state.params, params), (state.ema_params, ema)):
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-7)
    names = [name for name, _ in state.layout.groups]
    assert len(names) >= 2 and any(n.startswith("no_decay_") for n in names) == (backbone == "transformer")
    assert not any(np.any(np.asarray(v[-1])) for v in state.flat_params.values())  # the padding stays zero


def test_train_state_decays_what_the_reference_decays():
    config = pusht.get_config("smoke")
    stats = {"obs": normalizer.fit_limits(np.zeros((2, 20))), "action": normalizer.fit_limits(np.zeros((2, 2)))}
    for backbone, no_decay in (("unet", False), ("transformer", True)):
        config.policy.backbone = backbone
        policy = DiffusionPolicy.from_config(config, stats, action_dim=2)
        params = jax.eval_shape(policy.init, jax.random.PRNGKey(0), {"obs": jnp.zeros((1, TO, 20))})
        mask = jax.tree.leaves(training.decay_mask(policy, params))
        assert any(not m for m in mask) == no_decay, backbone
