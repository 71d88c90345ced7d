r"""Where the wall time of one batch-1 call on the runtime's "unet_kernels" backend goes (#5): host phases and CUDA
events on the sampler's stream, for five ways of handing the prelude its observations.

  python benchmarks/kernel_call_timeline.py [--calls=200] [--quantize=int8] [--inputs=numpy,fixed_buffer,...]
      [--packs=none,all] [--out=timeline.json] [--commit=SHA]

The policy is infer_latency.py's two-view 96x96 CNN (fresh weights, bf16, im2col), exported for DDIM 16 with
``--unet_kernels``. A call is the runtime's: the prelude (an XLA call: encoders, every step's FiLM, x_T) dispatched
without waiting, its output copied into the sampler's inputs on the sampler's stream (the copy waits for the
prelude on the GPU), the sampler's CUDA graph launched, x_0 back to the host. Per call (p50 ms over --calls):

- host: ``dispatch`` (the prelude call returns), ``launched`` (the graph is launched), ``call`` (x_0 on the host);
- GPU, from an event recorded on the idle sampler stream as the call starts: ``inputs_ready`` (the prelude is done
  and its output copied) and ``graph`` (the sampler graph alone, inputs_ready to its end).

``--inputs`` picks how the prelude gets its observation buffer: ``numpy`` (the runtime's default: a host buffer
that PjRt copies to a new device buffer each call), ``fixed_buffer`` (the runtime's ``obs_transfer="fixed_buffer"``:
the same JAX array every call, its memory written in place by CuPy), ``device_premade`` (a new device buffer each
call, all of them made before the first: none is freed or new when its call starts), ``device_fresh`` (copied to a
new device buffer before the call starts: the copy's cost leaves the figures, the new address stays) and
``device_same`` (one device buffer made once: the same address every call). ``--packs`` times each with the runtime's weight packs (``ExportedPolicy(pack=)``:
282 or 7 weight arrays a call), and ``--batch_views=0,1`` exports the policy twice, its kernel prelude running the two
views' ResNets one after the other or as one vmapped ResNet (``write_artifact(prelude_batch_views=)``). XLA
re-records a command buffer's commands when a buffer they use moves (CommandBufferThunk); run with
``TF_CPP_VMODULE=command_buffer_thunk=3`` to see whether and how long it does.
Per pack and runtime obs_transfer ("buffer", "fixed_buffer") the rows also have ``prelude_alone`` (the prelude
waited on) and ``runtime_call`` (``ExportedPolicy.__call__``); ``tiny_call`` is a jitted ``x + 1`` on a device
scalar: the host's floor for one XLA call.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np
from absl import flags
from two_view_policy import make_policy, p50_ms, random_obs

from dp_jax import cli, train
from dp_jax.export import write_artifact
from dp_jax.runtime import ExportedPolicy

INPUTS = ("numpy", "fixed_buffer", "device_premade", "device_fresh", "device_same")
_CALLS = flags.DEFINE_integer("calls", 200, "Timed calls per setting (after 5 warm-up calls).")
_QUANTIZE = flags.DEFINE_enum("quantize", "int8", ["none", "int8"], "The U-Net's weight format.")
_INPUTS = flags.DEFINE_list("inputs", list(INPUTS), f"How the prelude gets its observations: {', '.join(INPUTS)}.")
_PACKS = flags.DEFINE_list(
    "packs", ["none"], "Runtime weight packs (dp_jax.runtime.PACKS) to time each input with."
)
_BATCH_VIEWS = flags.DEFINE_list(
    "batch_views",
    ["0"],
    "Artifacts: 0 and/or 1 (write_artifact(prelude_batch_views=): one ResNet call, both views).",
)
_OUT = flags.DEFINE_string("out", None, "JSON output path.")
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")


def timeline(exported: ExportedPolicy, obs: dict, inputs: str, calls: int) -> dict:
    """p50 ms of each phase of a call (see the module docstring) with the prelude's observations as ``inputs``
    (numpy and fixed_buffer: exported's obs_transfer)."""
    import cupy as cp

    sampler, step = exported.sampler, exported.sampler.step
    args = exported._arguments(obs, np.array([1, 0], np.uint32))
    compiled, weights = exported._compiled(exported._prelude, args)
    same = jax.device_put(args[1])
    premade = []
    if inputs == "device_premade":
        premade = [jax.device_put(exported._arguments(obs, np.array([1, i], np.uint32))[1]) for i in range(calls)]
        jax.block_until_ready(premade)
    events = [cp.cuda.Event() for _ in range(3)]

    def call(i: int) -> list[float]:
        key = np.array([1, i], np.uint32)
        buffer = None
        if inputs == "device_fresh":
            buffer = jax.device_put(exported._arguments(obs, key)[1])
            buffer.block_until_ready()
        t0 = time.perf_counter()
        with sampler.stream:
            events[0].record(sampler.stream)
            if inputs in ("numpy", "fixed_buffer"):
                outputs = exported.prelude(obs, key, wait=False)
            else:
                if inputs == "device_same":
                    buffer = same
                elif inputs == "device_premade":
                    buffer = premade[i % len(premade)]
                outputs = compiled(weights, buffer)
            t1 = time.perf_counter()
            step.inputs[...] = cp.from_dlpack(outputs)
            events[1].record(sampler.stream)
            sampler.graph.launch(sampler.stream)
            events[2].record(sampler.stream)
            t2 = time.perf_counter()
            cp.asnumpy(step.buffers["sample"], stream=sampler.stream)
            sampler.stream.synchronize()
        t3 = time.perf_counter()
        exported._pending = ()  # as ExportedPolicy.__call__ does: the sampler has read the prelude's outputs
        gpu = [cp.cuda.get_elapsed_time(events[0], e) for e in events[1:]]
        return [(t1 - t0) * 1e3, (t2 - t0) * 1e3, (t3 - t0) * 1e3, gpu[0], gpu[1] - gpu[0]]

    for i in range(5):
        call(i)
    p50 = np.median([call(i) for i in range(calls)], axis=0)
    return dict(zip(("dispatch", "launched", "call", "inputs_ready", "graph"), map(float, p50)))


def main(argv):
    del argv
    for inputs in _INPUTS.value:
        if inputs not in INPUTS:
            raise ValueError(f"--inputs: {inputs!r} is not one of {', '.join(INPUTS)}")
    policy, params, obs_spec, n_obs = make_policy((96, 96), "bfloat16", "im2col", "dot_sums")
    obs = random_obs(obs_spec, 1, n_obs, np.random.default_rng(1))
    result = {**train.provenance(_COMMIT.value), "quantize": _QUANTIZE.value, "calls": _CALLS.value, "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        one = jax.device_put(np.float32(0))
        tiny = jax.jit(lambda x: x + 1)
        result["tiny_call_p50_ms"] = p50_ms(lambda: tiny(one).block_until_ready(), _CALLS.value)
        print(f"tiny call {result['tiny_call_p50_ms']:.3f} ms", flush=True)
        key = np.array([2, 0], np.uint32)
        for batch_views in map(bool, map(int, _BATCH_VIEWS.value)):
            out = write_artifact(
                policy, params, "square", obs_spec, Path(tmp) / f"policy{int(batch_views)}", "ddim", 16, ("cuda",),
                unet_kernels=True, quantize=None if _QUANTIZE.value == "none" else _QUANTIZE.value,
                prelude_batch_views=batch_views,
            )  # fmt: skip
            for pack in _PACKS.value:
                policies = {
                    t: ExportedPolicy(out, "unet_kernels", pack=pack, obs_transfer=t)
                    for t in ("buffer", "fixed_buffer")
                }
                setting = {"batch_views": batch_views, "pack": pack}
                for transfer, exported in policies.items():
                    row = {**setting, "obs_transfer": transfer}
                    row["prelude_alone"] = p50_ms(lambda e=exported: e.prelude(obs, key), _CALLS.value)
                    row["runtime_call"] = p50_ms(lambda e=exported: e(obs, key), _CALLS.value)
                    result["rows"].append(row)
                    print(f"views batched {batch_views:d} pack {pack:4s} {transfer:12s} prelude alone "
                          f"{row['prelude_alone']:.3f} ms, runtime call {row['runtime_call']:.3f} ms",
                          flush=True)  # fmt: skip
                for inputs in _INPUTS.value:
                    exported = policies["fixed_buffer" if inputs == "fixed_buffer" else "buffer"]
                    row = {**setting, "inputs": inputs, **timeline(exported, obs, inputs, _CALLS.value)}
                    result["rows"].append(row)
                    phases = ", ".join(f"{k} {v:.3f}" for k, v in row.items() if k not in ("inputs", *setting))
                    print(f"views batched {batch_views:d} pack {pack:4s} {inputs:14s} {phases}", flush=True)
                    if _OUT.value:
                        train.write_json_atomic(Path(_OUT.value), result)


if __name__ == "__main__":
    cli.run(main)
