r"""How fast the GPU runs the U-Net's per-channel reductions, one jitted function per case, kernel time traced.

  python benchmarks/reduction_probe.py [--shapes=256x16x256,64x16x512] [--cases=colsum,...] [--calls=20] \
      [--out=probe.json]

The training step's slowest reductions (benchmarks/NOTES.md, sessions 31-32) sum an activation of shape (B, T, C)
over B and T into one value per channel, fused with GroupNorm's and Mish's recomputed forward and gradient. Each
case below is one such computation on a bf16 (B, T, C) activation, timed alone as XLA compiles it:
  copy           2 * h: one read and one write, the bandwidth reference
  colsum         h summed over (B, T) in float32: a plain column reduction
  colsum_dot     a column sum weighted by a vector, written as a (B*T,) x (B*T, C) product (XLA emits it as an
                 f32 multiply and a reduction)
  block_jax_mish GroupNorm(8) -> Mish forward and the gradient of h, scale and bias, as autodiff gives it
  block_unet1d_mish  the same with dp_jax's one-exp Mish (unet1d.mish) instead of jax.nn.mish
  block_dot_sums the same gradients from unet1d.group_norm_act, whose hand-written backward makes the
                 per-channel sums over B*T GEMMs with a (16, B*T) matrix of ones (session 33's probe: XLA's column sums take time in proportion
                 to the rows, ~4 us per 1000 rows whatever C, so a (4096, 256) sum is 8x a copy of it)
For each: device time per call (sum of its kernels' traced time), kernels per call, the bytes h and the gradient
take to read once, and the GB/s that makes.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import flax.linen as nn
import jax
import jax.numpy as jnp
from absl import app, flags
from trace_summary import trace_summary

from dp_jax import train
from dp_jax.models import unet1d

_SHAPES = flags.DEFINE_list(
    "shapes",
    # Push-T keypoint U-Net at batch 256 (T = 16, 8, 4 at its three levels), the image U-Net at batch 64.
    ["256x16x256", "256x8x512", "256x4x1024", "64x16x512", "64x8x1024", "64x4x2048"],
    "Activation shapes BxTxC.",
)
_CASES = flags.DEFINE_list("cases", [], "Cases to run (default: all, in the order listed above).")
_CALLS = flags.DEFINE_integer("calls", 20, "Traced calls per case.")
_OUT = flags.DEFINE_string("out", "", "Write the result JSON here.")
_COMMIT = flags.DEFINE_string("commit", "unknown", "Git commit of the code that ran.")


def block_vjp(activation):
    """(h (B, T, C) bf16, upstream gradient g, GroupNorm params) -> gradients of activation(GroupNorm(8)(h)) wrt
    the params (scale, bias: (C,)) and h."""

    def case(h, g, params):
        def forward(p, x):
            return activation(NORM.apply(p, x))

        _, pullback = jax.vjp(forward, params, h)
        return pullback(g)

    return case


def block_vjp_dot_sums(h, g, params):
    """block_vjp's gradients from unet1d.group_norm_act (config.policy.unet.norm_impl = "dot_sums")."""
    p = params["params"]
    _, pullback = jax.vjp(
        lambda s, b, x: unet1d.group_norm_act(x, s, b, 8, 1e-5, "mish"), p["scale"], p["bias"], h
    )
    ds, db, dh = pullback(g)
    return {"params": {"bias": db, "scale": ds}}, dh


NORM = nn.GroupNorm(num_groups=8, epsilon=1e-5, dtype=jnp.bfloat16)  # as in unet1d.Conv1dBlock
CASES = {
    "copy": lambda h, g, p: 2 * h,
    "colsum": lambda h, g, p: h.astype(jnp.float32).sum((0, 1)),
    "colsum_dot": lambda h, g, p: jnp.einsum(
        "n,nc->c", g.reshape(-1, h.shape[-1])[:, 0], h.reshape(-1, h.shape[-1]), preferred_element_type=jnp.float32
    ),
    "block_jax_mish": block_vjp(jax.nn.mish),
    "block_unet1d_mish": block_vjp(unet1d.mish),
    "block_dot_sums": block_vjp_dot_sums,
}


def probe(shape: tuple[int, ...], name: str) -> dict:
    kh, kg = jax.random.split(jax.random.PRNGKey(0))
    h = jax.random.normal(kh, shape, jnp.bfloat16)
    g = jax.random.normal(kg, shape, jnp.bfloat16)
    params = NORM.init(jax.random.PRNGKey(1), h)  # an argument, so XLA cannot fold scale 1 and bias 0 away
    fn = jax.jit(CASES[name])
    jax.block_until_ready(fn(h, g, params))
    summary = trace_summary(lambda: fn(h, g, params), calls=_CALLS.value, top=50)
    device_ms = sum(summary["lines"].values())
    kernels = sum(summary["events"].values())
    read_bytes = 2 * h.size * (2 if name.startswith("block") else 1)  # h (and g) read once, bf16
    return {
        "shape": list(shape),
        "case": name,
        "device_us": device_ms * 1e3,
        "kernels": kernels,
        "read_mb": read_bytes / 1e6,
        "gb_per_s": read_bytes / (device_ms * 1e-3) / 1e9 if device_ms else None,
        "top": [{"name": k["name"], "us": k["ms"] * 1e3, "count": k["count"]} for k in summary["top"][:6]],
    }


def main(argv):
    del argv
    cases = _CASES.value or list(CASES)
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        raise app.UsageError(f"--cases: unknown {', '.join(unknown)}; expected some of {', '.join(CASES)}")
    rows = []
    provenance = {"device": jax.devices()[0].device_kind, "jax_version": jax.__version__, "commit": _COMMIT.value}
    print(f"{provenance['device']}, JAX {jax.__version__}")
    for text in _SHAPES.value:
        try:
            shape = tuple(int(v) for v in text.split("x"))
        except ValueError:
            raise app.UsageError(f"--shapes: {text!r} is not BxTxC") from None
        for name in cases:
            row = probe(shape, name)
            rows.append(row)
            gbs = f"{row['gb_per_s']:7.0f} GB/s" if row["gb_per_s"] else ""
            print(
                f"{text:12s} {name:17s} {row['device_us']:8.1f} us {row['kernels']:3d} kernels {gbs}", flush=True
            )
            if _OUT.value:  # after every row, so a run cut off keeps what it measured
                train.write_json_atomic(Path(_OUT.value), {**provenance, "rows": rows})


if __name__ == "__main__":
    app.run(main)
