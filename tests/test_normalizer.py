"""dp_jax.normalizer: limits fit, small-range and identity rules, round trips (numpy, jax under jit, JSON)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dp_jax import normalizer as nz


def _samples(seed=0):
    """(1000, 4) samples with very different per-dim ranges (pixels, radians, tiny, negative)."""
    rng = np.random.default_rng(seed)
    return np.stack(
        [
            rng.uniform(12.0, 511.0, 1000),
            rng.uniform(-np.pi, np.pi, 1000),
            rng.uniform(0.0, 1e-2, 1000),
            rng.normal(-50.0, 3.0, 1000),
        ],
        axis=-1,
    ).astype(np.float32)


def test_fit_limits_maps_min_max_to_output_range():
    x = _samples()
    stats = nz.fit_limits(x)
    assert set(stats) == {"scale", "offset", "input_min", "input_max"}
    assert all(v.shape == (4,) and v.dtype == np.float32 for v in stats.values())
    np.testing.assert_array_equal(stats["input_min"], x.min(0))
    np.testing.assert_array_equal(stats["input_max"], x.max(0))
    y = nz.normalize(x, stats)
    np.testing.assert_allclose(y.min(0), -1.0, atol=1e-6)
    np.testing.assert_allclose(y.max(0), 1.0, atol=1e-6)

    stats01 = nz.fit_limits(x, output_min=0.0, output_max=1.0)
    y01 = nz.normalize(x, stats01)
    np.testing.assert_allclose(y01.min(0), 0.0, atol=1e-6)
    np.testing.assert_allclose(y01.max(0), 1.0, atol=1e-6)


def test_small_range_dims_are_only_shifted():
    x = _samples()
    x[:, 1] = 5.0  # constant
    x[:, 2] = 7.0 + np.linspace(0.0, 5e-5, len(x), dtype=np.float32)  # range below range_eps=1e-4
    stats = nz.fit_limits(x)
    np.testing.assert_array_equal(stats["scale"][1:3], [1.0, 1.0])
    # offset = (omax + omin) / 2 - min = -min: the dimension's minimum lands at 0, the middle of [-1, 1].
    np.testing.assert_allclose(stats["offset"][1:3], [-5.0, -7.0], rtol=1e-6)
    y = nz.normalize(x, stats)
    np.testing.assert_allclose(y[:, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(y[:, 2], x[:, 2] - 7.0, atol=1e-5)
    # Other dims are still fitted normally.
    np.testing.assert_allclose(y[:, 0].min(), -1.0, atol=1e-6)
    # A wider range_eps switches the 1e-2-wide dim off too.
    x2 = _samples()
    assert nz.fit_limits(x2)["scale"][2] > 100
    assert nz.fit_limits(x2, range_eps=0.1)["scale"][2] == 1.0


def test_identity_dims_are_left_as_is():
    x = _samples()
    stats = nz.fit_limits(x, identity_dims=[1, 3])
    np.testing.assert_array_equal(stats["scale"][[1, 3]], [1.0, 1.0])
    np.testing.assert_array_equal(stats["offset"][[1, 3]], [0.0, 0.0])
    y = nz.normalize(x, stats)
    np.testing.assert_array_equal(y[:, [1, 3]], x[:, [1, 3]])
    np.testing.assert_allclose(y[:, 0].max(), 1.0, atol=1e-6)


def test_round_trip_numpy_and_jit():
    x = _samples()
    stats = nz.fit_limits(x)
    # (B, T, D): broadcasting over the last axis.
    xb = x.reshape(10, 100, 4)
    np.testing.assert_allclose(nz.unnormalize(nz.normalize(xb, stats), stats), xb, rtol=1e-5, atol=1e-4)

    jstats = jax.tree_util.tree_map(jnp.asarray, stats)
    y_jit = jax.jit(nz.normalize)(jnp.asarray(xb), jstats)
    np.testing.assert_allclose(np.asarray(y_jit), nz.normalize(xb, stats), rtol=1e-6, atol=1e-6)
    back = jax.jit(nz.unnormalize)(y_jit, jstats)
    np.testing.assert_allclose(np.asarray(back), xb, rtol=1e-5, atol=1e-4)


def test_image_stats():
    stats = nz.image_stats()
    img = np.array([[0.0, 0.5, 1.0]], np.float32)
    np.testing.assert_allclose(nz.normalize(img, stats), [[-1.0, 0.0, 1.0]])
    np.testing.assert_allclose(nz.unnormalize(np.array([[-1.0, 0.0, 1.0]]), stats), img)
    assert nz.image_stats(channels=1)["scale"].shape == (1,)


def test_json_round_trip():
    stats = {
        "action": nz.fit_limits(_samples(1)[:, :2]),
        "obs": nz.fit_limits(_samples(2)),
        "image": nz.image_stats(),
    }
    text = json.dumps(nz.stats_to_json(stats))
    back = nz.stats_from_json(json.loads(text))
    assert back.keys() == stats.keys()
    for key in stats:
        assert back[key].keys() == stats[key].keys()
        for name in stats[key]:
            assert back[key][name].dtype == np.float32
            np.testing.assert_array_equal(back[key][name], stats[key][name])


def test_fit_limits_rejects_bad_shape():
    with pytest.raises(ValueError, match="fit_limits"):
        nz.fit_limits(np.zeros((3, 4, 5)))
