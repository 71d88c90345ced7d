"""Load and run an exported policy (see `dp_jax.export`) with jax and numpy alone: no Flax, no model code.

  policy = ExportedPolicy("policy/")
  actions = policy(obs, key_data)     # obs {name: (B, To, ...)}, key_data (2,) uint32 -> (B, Ta, Da) float32

The artifact directory holds manifest.json (specs, horizons, sampler, hashes), policy.jaxexport (the serialized
StableHLO of the whole inference: normalization, encoders, the sampler loop, unnormalization) and weights.npz.

``ExportedPolicy(path, backend="unet_kernels")`` runs an artifact exported with ``--unet_kernels`` at batch 1 with
its denoising loop on the hand-written CUDA kernels of `dp_jax.unet_kernels` (CuPy, the ``cuda-kernels`` extra):
prelude.jaxexport computes the observation features, every step's FiLM and x_T (`ExportedPolicy.prelude`), one
CUDA graph runs the DDIM loop (`ExportedPolicy.sampler`, a `unet_kernels.CudaSampler`); each can be timed alone.
An artifact exported with ``prelude_batch_views`` (the default for two or more camera views of one shape) also holds
prelude_weights.jaxexport, run once at load to make the prelude's own weights (the views' encoder kernels stacked,
the FiLM kernels side by side, the vectors as one), so the prelude runs the views' ResNets as one. On an H100 the
int8 two-view DDIM-16 call took 4.86 ms with both against 5.24 without (96x96; 5.52 against 5.86 at 240x320;
benchmarks/NOTES.md, session 46).

Weights: with ``pack="all"`` (the default on a GPU) every weight travels in one flat buffer per dtype that the call
slices (7 arrays a call instead of 282 for the two-view policy); ``pack="vectors"`` packs only the vectors (biases,
norm scales: 183 of its 276 weight arrays); ``pack="none"`` (the default elsewhere) passes each array on its own. On
an H100 "all" took 0.2-1.1 ms off the int8 two-view DDIM-16 call on both backends and both camera sizes (and on an
H200 0.1-1.3 ms; benchmarks/NOTES.md, session 44): PjRt's GPU client spends ~1.4 us an argument. On a CPU the slices
may be copied out at every call, and the call's host time is a small part of it, so nothing is packed there.

Observations: by default (``obs_transfer="buffer"``) a call's observations and key go to the device as one uint8
buffer (one host-to-device copy instead of one per array; the call bit-casts them back): on an H100 0.2-0.8 ms
faster than one copy per array in 5 of 6 settings (benchmarks/NOTES.md, session 41). ``obs_transfer="arrays"``
sends each array on its own, which suits observations already on the device. ``obs_transfer="pinned_buffer"`` (an
experiment) puts the buffer in pinned host memory for the call to copy as its first operation: 0.1-1.1 ms slower
than "buffer" on an H100 (session 42). ``obs_transfer="fixed_buffer"``, backend "unet_kernels"'s default (it has
CuPy), writes the buffer through pinned host memory into one device array made at the first call, which every
prelude call then reads: PjRt's call took ~0.4-0.6 ms longer to return given a device buffer it had just made than
given one made long before (benchmarks/kernel_call_timeline.py), and on an H100 the whole call was 0.2-0.5 ms faster
this way (session 44). The same actions every way.

The call also writes its actions straight into pinned host memory where the device has it (``out_shardings``
with ``memory_kind="pinned_host"``), so no copy is set up after the GPU finishes: on an H100 the DDIM-16 call took
7.52 against 8.17 ms, the actions reaching numpy 0.06 instead of 0.69 ms after they were computed
(benchmarks/fetch_latency.py, NOTES.md session 41). ``host_output=False`` leaves them on the device until
``np.asarray`` copies them.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import numpy as np
from jax.experimental.layout import Format, Layout

MANIFEST = "manifest.json"
PACKS = ("none", "vectors", "all")  # ExportedPolicy(pack=): which weights travel in flat buffers
# ExportedPolicy(obs_transfer=): how observations travel
OBS_TRANSFERS = ("arrays", "buffer", "pinned_buffer", "fixed_buffer")


class ArtifactError(ValueError):
    """An exported policy directory that is incomplete, altered or fed the wrong observations."""


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class ExportedPolicy:
    """An exported policy; checks the manifest's hashes on load and every observation's shape and dtype on call."""

    def __init__(
        self,
        path: str | Path,
        backend: str = "xla",
        target_blocks: int = 264,
        pack: str | None = None,
        obs_transfer: str | None = None,
        host_output: bool = True,
        merge_residuals: bool = True,
    ):
        """backend: "xla" (the exported function) or "unet_kernels" (see the module docstring; target_blocks: the
        kernels' grid size per launch). pack: "none", "vectors" or "all" (None: "all" on a GPU, else "none");
        obs_transfer: "buffer" (the observations and key in one transfer), "arrays" (one per array),
        "pinned_buffer" or "fixed_buffer" (backend "unet_kernels" only; None: "fixed_buffer" there, else
        "buffer"); host_output: the call writes the actions into pinned host memory where the device has it (see
        the module docstring); merge_residuals: backend "unet_kernels" computes each residual block's 1x1
        convolution in the launch of the block's first convolution (`unet_kernels.CudaStep`)."""
        if pack is None:
            pack = "all" if jax.default_backend() == "gpu" else "none"
        if obs_transfer is None:
            obs_transfer = "fixed_buffer" if backend == "unet_kernels" else "buffer"
        if backend not in ("xla", "unet_kernels"):
            raise ArtifactError(f"backend {backend!r}: expected 'xla' or 'unet_kernels'")
        if pack not in PACKS:
            raise ArtifactError(f"pack {pack!r}: expected one of {', '.join(PACKS)}")
        if obs_transfer not in OBS_TRANSFERS:
            raise ArtifactError(f"obs_transfer {obs_transfer!r}: expected one of {', '.join(OBS_TRANSFERS)}")
        self._pinned = pinned_host_memory()
        if self._pinned is None and obs_transfer == "pinned_buffer":
            raise ArtifactError(f"obs_transfer 'pinned_buffer': {jax.devices()[0]} has no pinned host memory")
        if obs_transfer == "fixed_buffer" and backend != "unet_kernels":
            raise ArtifactError("obs_transfer 'fixed_buffer': backend 'unet_kernels' only (it copies with CuPy)")
        self.path, self.backend = Path(path), backend
        manifest_path = self.path / MANIFEST
        if not manifest_path.exists():
            raise ArtifactError(f"{self.path}: no {MANIFEST}; not an exported dp_jax policy")
        self.manifest = json.loads(manifest_path.read_text())
        for name, digest in self.manifest["sha256"].items():
            file = self.path / name
            if not file.exists():
                raise ArtifactError(f"{file}: missing (listed in {MANIFEST})")
            if sha256(file) != digest:
                raise ArtifactError(f"{file}: SHA-256 differs from {MANIFEST}; the artifact was altered")
        self._fn = jax.export.deserialize(bytearray((self.path / self.manifest["function"]).read_bytes()))
        # Compiled once per batch size (Exported.call outside jit re-lowers on every call: ~5 ms of host time).
        self._executables: dict = {}  # (function, output sharding, input shapes) -> compiled function, its weights
        self._placements: list = []  # (the weights given, their formats, the weights placed in them)
        self.pack, self.obs_transfer, self.host_output = pack, obs_transfer, host_output
        with np.load(self.path / self.manifest["weights"]) as w:  # in the dtypes the function takes (bf16 kernels)
            avals = self._fn.in_avals[: len(w.files)]  # the weights come first
            self._weights = [jax.device_put(w[f"w{i}"].astype(aval.dtype)) for i, aval in enumerate(avals)]
        self.obs_spec = self.manifest["observations"]
        self.n_obs_steps = self.manifest["n_obs_steps"]
        self._prelude = self._prelude_weights = None  # backend "unet_kernels"'s (_init_kernels)
        if backend == "unet_kernels":
            self._init_kernels(target_blocks, merge_residuals)

    def _init_kernels(self, target_blocks: int, merge_residuals: bool) -> None:
        """The prelude and the CUDA sampler, its U-Net weights from weights.npz as stored (float32 or int8)."""
        from dp_jax import unet_kernels

        spec = self.manifest.get("unet_kernels")
        if not spec:
            raise ArtifactError(f"{self.path}: exported without --unet_kernels; backend='unet_kernels' needs it")
        self._prelude = sampler_inputs(
            jax.export.deserialize(bytearray((self.path / spec["prelude"]).read_bytes())).call
        )
        if spec.get("prelude_weights"):  # the prelude's own weights, made here once from the artifact's
            prepare = jax.export.deserialize(bytearray((self.path / spec["prelude_weights"]).read_bytes()))
            self._prelude_weights = list(jax.jit(prepare.call)(self._weights))
        denoiser: dict = {}
        with np.load(self.path / self.manifest["weights"]) as w:
            for i, path in enumerate(self.manifest["weight_paths"]):
                top, *keys = path.split("/")
                if top == "denoiser":
                    node = denoiser
                    for key in keys[:-1]:
                        node = node.setdefault(key, {})
                    node[keys[-1]] = w[f"w{i}"]
        action = self.manifest["action"]["dim"]
        plan = unet_kernels.unet_plan(tuple(spec["down_dims"]), action, unet_kernels.ROWS, spec["kernel_size"])
        self.sampler = unet_kernels.CudaSampler(
            plan, denoiser, spec["film_widths"], np.asarray(spec["ddim_coefficients"], np.float32),
            (self.manifest["horizon"], action), target_blocks, merge_residuals=merge_residuals,
        )  # fmt: skip
        self._action_offset = np.asarray(spec["action_offset"], np.float32)
        self._action_scale = np.asarray(spec["action_scale"], np.float32)
        self._fixed = None  # obs_transfer "fixed_buffer": (pinned host buffer, the device array, as CuPy and JAX)
        self._pending = ()  # the output of a prelude called without waiting, until it is read

    def check(self, obs: dict) -> None:
        """Raises ArtifactError naming the first observation that does not fit the manifest."""
        missing = [k for k in self.obs_spec if k not in obs]
        if missing:
            raise ArtifactError(
                f"observation {missing[0]!r} missing (the policy reads {', '.join(self.obs_spec)})"
            )
        batch = None
        for name, spec in self.obs_spec.items():
            x = obs[name]
            want = (self.n_obs_steps, *spec["shape"])
            if tuple(x.shape[1:]) != want or x.ndim != len(want) + 1:
                raise ArtifactError(
                    f"observation {name!r}: shape {tuple(x.shape)}, expected (B, {', '.join(map(str, want))})"
                )
            if str(x.dtype) != spec["dtype"]:
                raise ArtifactError(f"observation {name!r}: dtype {x.dtype}, expected {spec['dtype']}")
            if batch is not None and x.shape[0] != batch:
                raise ArtifactError(f"observation {name!r}: batch {x.shape[0]} differs from the others ({batch})")
            batch = x.shape[0]
        fixed = self.manifest.get("batch_size", "any")
        if fixed != "any" and batch != fixed:
            raise ArtifactError(f"batch {batch}: this policy was exported for batch {fixed} only")

    def _arguments(self, obs: dict, key_data) -> list:
        """The exported function's arguments (weights, observations in the manifest's order, key data), checked."""
        self.check(obs)
        key_data = np.asarray(key_data)
        if key_data.shape != (2,) or key_data.dtype != np.uint32:
            raise ArtifactError(f"key_data: shape {key_data.shape} dtype {key_data.dtype}, expected (2,) uint32")
        inputs = [*(obs[k] for k in self.obs_spec), key_data]
        if self.obs_transfer != "arrays":  # one uint8 buffer in the function's argument order
            inputs = [np.concatenate([np.ascontiguousarray(x).reshape(-1).view(np.uint8) for x in inputs])]
        if self.obs_transfer == "pinned_buffer":
            inputs = [jax.device_put(inputs[0], self._pinned)]
        return [self._weights, *inputs]

    def _compiled(self, fn, args: list, to_host: bool = False) -> tuple:
        """(fn compiled for args' shapes, its weight arguments placed in the layouts it takes them in). XLA picks
        the weights' layouts: on a GPU it takes the ResNets' convolution kernels in cuDNN's OHWI order, so the call
        does not transpose them every time (42 kernels a call of the two-view policy; benchmarks/NOTES.md,
        session 38); on a CPU every layout stays the default. Each layout set is placed on the device once. With
        a pack the weight arguments are (the other weights, {dtype: flat buffer}) (see packed_weights). to_host:
        the result goes to pinned host memory if host_output and the device has it. A prelude with weights of its
        own (prelude_weights.jaxexport) takes them unpacked: its matrices whole, its vectors already one array."""
        out_sharding = self._pinned if to_host and self.host_output else None
        key = (fn, out_sharding, *(np.shape(a) for a in args[1:]))
        if key not in self._executables:
            own = self._prelude_weights is not None and fn is self._prelude  # weights of the prelude's own
            pinned_input = self.obs_transfer == "pinned_buffer"
            if self.obs_transfer != "arrays":
                device = self._pinned.with_memory_kind("device") if pinned_input else None
                fn = observations_from_buffer(fn, self._input_avals(args[1].size), device)
            input_shardings = [self._pinned] if pinned_input else [None] * (len(args) - 1)
            source = self._prelude_weights if own else self._weights
            weights, flats = source, None
            if not own and self.pack != "none":
                fn, weights, flats = packed_weights(fn, weights, self.pack)
            auto = [Format(Layout.AUTO)] * len(weights)
            in_formats, weight_args = (
                (auto, weights) if flats is None else ((auto, {d: None for d in flats}), (weights, flats))
            )
            jitted = jax.jit(fn, in_shardings=(in_formats, *input_shardings), out_shardings=out_sharding)
            # Lowered from shapes alone: the layouts are XLA's to pick (prepared weights come with layouts of their own)
            abstract = jax.tree.map(lambda w: jax.ShapeDtypeStruct(w.shape, w.dtype), weight_args)
            compiled = jitted.lower(abstract, *args[1:]).compile()
            formats = compiled.input_formats[0][0] if flats is None else compiled.input_formats[0][0][0]
            placed = next((p for w, f, p in self._placements if w is source and f == formats), None)
            if placed is None:
                placed = [jax.device_put(w, f) for w, f in zip(weights, formats)]
                self._placements.append((source, formats, placed))
            self._executables[key] = compiled, (placed if flats is None else (placed, flats))
        return self._executables[key]

    def _input_avals(self, buffer_bytes: int) -> list:
        """(shape, dtype) of each observation (B, To, ...) and of the key data (2,), B as buffer_bytes implies."""
        frames = [((self.n_obs_steps, *s["shape"]), np.dtype(s["dtype"])) for s in self.obs_spec.values()]
        per_sample = sum(int(np.prod(shape)) * dtype.itemsize for shape, dtype in frames)
        batch = (buffer_bytes - 8) // per_sample
        return [((batch, *shape), dtype) for shape, dtype in frames] + [((2,), np.dtype(np.uint32))]

    def _run(self, fn, args: list, to_host: bool = False):
        compiled, weight_args = self._compiled(fn, args, to_host)
        return compiled(weight_args, *args[1:])

    def __call__(self, obs: dict, key_data) -> np.ndarray:
        """obs {name: (B, To, ...)} in the manifest's dtypes; key_data (2,) uint32 raw PRNG key data.

        Returns the executed action chunk (B, Ta, Da) float32 in the dataset's units.
        """
        if self.backend == "xla":
            return np.asarray(self._run(self._fn.call, self._arguments(obs, key_data), to_host=True))
        x0 = self.sampler(self.prelude(obs, key_data, wait=False))
        self._pending = ()  # the sampler has copied it
        start = self.n_obs_steps - 1
        actions = (x0[start : start + self.manifest["n_action_steps"]] - self._action_offset) / self._action_scale
        return actions[None].astype(np.float32)

    def prelude(self, obs: dict, key_data, wait: bool = True) -> jax.Array:
        """Backend "unet_kernels": the prelude's outputs for a batch-1 observation as the one (S * F + Tp * Da,)
        float32 device array ``sampler`` takes (every step's FiLMs (S, F), then x_T (Tp, Da)), computed (wait) or as
        soon as dispatched: the sampler's DLPack copy then waits for it on the GPU, so the host goes on to launch
        the sampler meanwhile."""
        if self.backend != "unet_kernels":
            raise ArtifactError(f"prelude: backend {self.backend!r} has none (it is the 'unet_kernels' backend's)")
        args = self._arguments(obs, key_data)
        batch = next(iter(obs.values())).shape[0]
        if batch != 1:
            raise ArtifactError(f"batch {batch}: backend 'unet_kernels' runs batch 1 only")
        if self.obs_transfer == "fixed_buffer":
            args[1] = self._fixed_buffer(args[1])
        inputs = self._run(self._prelude, args)
        if wait:
            return inputs.block_until_ready()
        self._pending = inputs  # until the sampler has read it (__call__) or the next prelude waits
        return inputs

    def _fixed_buffer(self, buffer: np.ndarray) -> jax.Array:
        """obs_transfer "fixed_buffer": buffer (n,) uint8 written into the one device array that every call reads
        (made by JAX at the first call; CuPy writes its memory in place, through pinned host memory on the
        sampler's stream, which the host waits for, ~0.1 MB), after the last prelude is done reading it. Returns
        that array. Raises ArtifactError where writing its memory does not change what JAX reads."""
        cp = self.sampler.cp
        if self._fixed is None:
            import cupyx

            array = jax.device_put(np.zeros(buffer.size, np.uint8))
            memory = cp.cuda.UnownedMemory(array.unsafe_buffer_pointer(), buffer.size, array)
            device = cp.ndarray(buffer.shape, cp.uint8, cp.cuda.MemoryPointer(memory, 0))
            count = jax.jit(lambda v: jax.numpy.sum(v, dtype=jax.numpy.int32))
            array.block_until_ready()
            device.fill(1)
            cp.cuda.Device().synchronize()
            if int(count(array)) != buffer.size:
                raise ArtifactError(
                    "obs_transfer 'fixed_buffer': writing the device array's memory did not change it"
                )
            self._fixed = cupyx.empty_pinned(buffer.shape, np.uint8), device, array
        host, device, array = self._fixed
        jax.block_until_ready(self._pending)
        host[...] = buffer
        device.set(host, stream=self.sampler.stream)
        self.sampler.stream.synchronize()
        return array

    def compiled_text(self, obs: dict, key_data) -> str:
        """Optimized HLO text of the call at obs' batch size, as this process compiles it. For profiling: a device
        trace names XLA's kernels after its instructions (benchmarks/trace_summary.top_kernels)."""
        return self._compiled(self._fn.call, self._arguments(obs, key_data), to_host=True)[0].as_text()


def sampler_inputs(prelude):
    """prelude(weights, *inputs) -> (films (S, F), x_T (Tp, Da)) as a function of one output, the (S * F + Tp * Da,)
    array unet_kernels.CudaSampler takes: one DLPack import and one copy a call instead of two."""

    def packed(weights, *inputs):
        films, x_t = prelude(weights, *inputs)
        return jax.numpy.concatenate([films.reshape(-1), x_t.reshape(-1)])

    return packed


def pinned_host_memory() -> jax.sharding.Sharding | None:
    """The default device's pinned host memory as a sharding, or None where the device has none."""
    device = jax.devices()[0]
    if "pinned_host" not in [m.kind for m in device.addressable_memories()]:
        return None
    return jax.sharding.SingleDeviceSharding(device, memory_kind="pinned_host")


def packed_weights(fn, weights: list, pack: str) -> tuple:
    """fn(weights, *rest) as packed((others, flats), *rest): the packed weights (pack "vectors": those of at most
    one dimension; "all": every one) come concatenated per dtype in flats {dtype name: (n,) array} and are sliced
    back out inside the call; others are the rest, in order.

    weights may be jax.ShapeDtypeStructs, to lower the call without data; flats then are too.
    Returns (packed, others, flats on the device)."""
    others, groups = [], {}  # groups: dtype name -> indices of its packed weights
    for i, w in enumerate(weights):
        if pack == "all" or w.ndim <= 1:
            groups.setdefault(str(w.dtype), []).append(i)
        else:
            others.append(w)
    flats, where = {}, {}  # where: weight index -> (dtype name, start, stop, shape)
    for dtype, indices in groups.items():
        starts = np.cumsum([0] + [weights[i].size for i in indices])
        if isinstance(weights[indices[0]], jax.ShapeDtypeStruct):
            flats[dtype] = jax.ShapeDtypeStruct((int(starts[-1]),), weights[indices[0]].dtype)
        else:
            flats[dtype] = jax.device_put(np.concatenate([np.asarray(weights[i]).reshape(-1) for i in indices]))
        where.update(
            {i: (dtype, int(starts[j]), int(starts[j + 1]), weights[i].shape) for j, i in enumerate(indices)}
        )

    def packed(weight_args, *rest):
        other_weights, flat = weight_args
        others_iter = iter(other_weights)
        ws = []
        for i in range(len(weights)):
            if i in where:
                dtype, start, stop, shape = where[i]
                ws.append(jax.lax.slice(flat[dtype], (start,), (stop,)).reshape(shape))
            else:
                ws.append(next(others_iter))
        return fn(ws, *rest)

    return packed, others, flats


def observations_from_buffer(fn, avals: list, device: jax.sharding.Sharding | None = None):
    """fn(weights, *inputs) as unpacked(weights, buffer): buffer (n,) uint8 holds the inputs' bytes one after another
    (avals: their (shape, dtype) in order, little-endian as numpy and XLA both lay them out); each is sliced out
    and bit-cast back inside the call, after the buffer is moved to ``device`` if given (from pinned host memory)."""

    def unpacked(weights, buffer):
        if device is not None:
            buffer = jax.device_put(buffer, device)
        inputs, start = [], 0
        for shape, dtype in avals:
            stop = start + int(np.prod(shape)) * dtype.itemsize
            piece = jax.lax.slice(buffer, (start,), (stop,))
            if dtype.itemsize > 1:
                piece = jax.lax.bitcast_convert_type(piece.reshape(-1, dtype.itemsize), dtype)
            inputs.append(piece.reshape(shape))
            start = stop
        return fn(weights, *inputs)

    return unpacked
