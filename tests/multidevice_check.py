"""Run by tests/test_multidevice.py in a process with 8 simulated CPU devices; prints one JSON line.

Trains the smoke Push-T policy for the same steps from the same seed on meshes of 1 and 8 devices (and 8 with
FSDP-style parameter sharding), and restores a checkpoint written from the 8-device state onto 1 and 4 devices.
"""

import json
import sys
import tempfile

import jax
import numpy as np

from configs import pusht
from dp_jax import checkpoint, datasets, training
from dp_jax.policy import DiffusionPolicy


def main(dataset: str) -> None:
    config = pusht.get_config("smoke")
    config.dataset.path = dataset
    config.train.batch_size = 16
    config.policy.unet.down_dims = (16, 32)  # two levels: compiles ~25% faster than three
    config.train.steps_per_call = 4
    config.train.num_steps = config.train.log_every = config.train.checkpoint_every = 12
    data = datasets.load_training_data(config)
    policy = DiffusionPolicy.from_config(config, data.stats, data.action_dim)
    optimizer = training.make_optimizer(config)
    init = lambda r: training.create_train_state(policy, optimizer, r, data.example_obs)
    abstract = jax.eval_shape(init, jax.random.PRNGKey(0))

    def run(n_devices: int, shard: bool):
        mesh = training.make_mesh(n_devices)
        shardings = training.state_shardings(abstract, mesh, shard)
        state = jax.jit(init, out_shardings=shardings)(jax.random.PRNGKey(0))
        step = training.make_train_step(policy, optimizer, config, mesh, shardings)
        device_data = training.replicate(data.device_data, mesh)
        losses = []
        for _ in range(3):
            state, metrics = step(state, device_data)
            losses.append(np.asarray(metrics["loss"]))
        return state, shardings, np.concatenate(losses)

    out = {"devices": len(jax.devices())}
    states = {}
    for name, n, shard in (("1", 1, False), ("8", 8, False), ("8_fsdp", 8, True)):
        state, shardings, losses = run(n, shard)
        states[name] = state
        out[f"loss_{name}"] = losses.tolist()
        out[f"sharded_leaves_{name}"] = sum(
            any(axis is not None for axis in s.spec) for s in jax.tree.leaves(shardings)
        )
        out[f"param_devices_{name}"] = len(state.flat_params["decay_0"].sharding.device_set)

    with tempfile.TemporaryDirectory() as workdir:
        ckpt = checkpoint.Checkpointer(workdir)
        ckpt.save(12, states["8_fsdp"], {}, {})
        ckpt.close()
        saved = jax.tree.map(np.asarray, states["8_fsdp"])
        for n in (1, 4):
            mesh = training.make_mesh(n)
            target = jax.tree.map(
                lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                abstract,
                training.state_shardings(abstract, mesh, False),
            )
            restored = checkpoint.Checkpointer(workdir).restore(target)
            equal = jax.tree.map(lambda a, b: bool(np.array_equal(np.asarray(a), b)), restored, saved)
            out[f"restored_on_{n}_equal"] = all(jax.tree.leaves(equal))
            out[f"restored_on_{n}_devices"] = len(restored.flat_params["decay_0"].sharding.device_set)
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1])
