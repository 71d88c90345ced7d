"""The diffusion policy: observation encoding, the training loss and action sampling as pure functions.

A `DiffusionPolicy` holds what is fixed for a trained policy (architecture, normalizer statistics, noise schedule,
horizons) and exposes pure functions of parameters and arrays:

  params = policy.init(rng, example_obs)
  loss = policy.loss(params, batch, rng)                  # batch: raw observations (B, To, ...) + action (B, Tp, Da)
  out = policy.predict_action(params, obs, rng)           # obs: raw observations (B, To, ...)
  out["action"]       (B, Ta, Da)  the executed slice actions[To-1 : To-1+Ta], in dataset units
  out["action_pred"]  (B, Tp, Da)  the whole predicted sequence

Raw observations are what the dataset and the simulator give: images as uint8 (B, To, H, W, 3), low-dimensional
observations in their own units (pixels for Push-T). Normalization happens inside, on the device.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from dp_jax import diffusion, normalizer
from dp_jax.models.transformer import TransformerDenoiser
from dp_jax.models.unet1d import CONV_IMPLS, NORM_IMPLS, ConditionalUnet1D, int8_conv_kernels
from dp_jax.models.vision import CONV_IMPLS as ENCODER_CONV_IMPLS
from dp_jax.models.vision import ResNet18Encoder, center_crop, random_crop

Params = Any
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


class PolicyNet(nn.Module):
    """Observation encoders (one ResNet-18 per camera view) and the denoiser.

    The U-Net takes the observation features flattened over To as one global condition (B, To*F); the transformer
    takes them as To condition tokens (B, To, F).
    """

    denoiser: nn.Module
    image_keys: tuple[str, ...] = ()
    lowdim_keys: tuple[str, ...] = ()
    dtype: Any = jnp.float32
    encoder_norm_impl: str = "flax"  # the ResNets' GroupNorm gradient (vision.ResNet18Encoder.norm_impl)
    encoder_conv_impl: str = "xla"  # how the ResNets' convolutions run (vision.CONV_IMPLS)

    def setup(self):
        self.encoders = {
            k: ResNet18Encoder(
                dtype=self.dtype, norm_impl=self.encoder_norm_impl, conv_impl=self.encoder_conv_impl
            )
            for k in self.image_keys
        }

    @property
    def flat_condition(self) -> bool:
        return isinstance(self.denoiser, ConditionalUnet1D)

    def encode(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        """Normalized observations {key: (B, To, ...)} -> condition (B, To*F) or (B, To, F)."""
        features = []
        for k in self.image_keys:
            images = obs[k]
            b, t = images.shape[:2]
            features.append(self.encoders[k](images.reshape(b * t, *images.shape[2:])).reshape(b, t, -1))
        features += [obs[k].astype(self.dtype) for k in self.lowdim_keys]
        cond = jnp.concatenate(features, axis=-1)
        return cond.reshape(cond.shape[0], -1) if self.flat_condition else cond

    def denoise(
        self, x: jax.Array, t: jax.Array, cond: jax.Array, train: bool = False, films: dict | None = None
    ) -> jax.Array:
        """Noisy actions x (B, Tp, Da), steps t (B,), condition -> predicted noise (B, Tp, Da) in float32.
        films: the U-Net's precomputed FiLM for these steps (``ConditionalUnet1D.films``), or None."""
        if self.flat_condition:
            eps = self.denoiser(x, t, cond, films=films)
        else:
            eps = self.denoiser(x, t, cond, train=train)
        return eps.astype(jnp.float32)

    def __call__(self, obs, x, t, train: bool = False):
        return self.denoise(x, t, self.encode(obs), train=train)


@dataclasses.dataclass(frozen=True)
class DiffusionPolicy:
    """A diffusion policy with fixed architecture, statistics and horizons. See the module docstring."""

    net: PolicyNet
    stats: Mapping[str, Mapping[str, np.ndarray]]  # normalizer statistics per key ("action" and low-dim obs keys)
    schedule: diffusion.NoiseSchedule
    action_dim: int
    horizon: int  # Tp
    n_obs_steps: int  # To
    n_action_steps: int  # Ta
    crop_shape: tuple[int, int] | None
    sampler: str
    num_inference_steps: int
    clip_sample: bool

    @classmethod
    def from_config(cls, config: ml_collections.ConfigDict, stats, action_dim: int) -> DiffusionPolicy:
        p = config.policy
        dtype = DTYPES[p.compute_dtype]
        if p.backbone == "unet":
            conv_impl = p.unet.get("conv_impl", "im2col")  # runs saved before the options have none
            norm_impl = p.unet.get("norm_impl", "flax")
            for name, value, allowed in (
                ("conv_impl", conv_impl, CONV_IMPLS),
                ("norm_impl", norm_impl, NORM_IMPLS),
            ):
                if value not in allowed:
                    raise ValueError(f"config.policy.unet.{name}={value!r}: expected one of {', '.join(allowed)}")
            denoiser = ConditionalUnet1D(
                down_dims=tuple(p.unet.down_dims),
                kernel_size=p.unet.kernel_size,
                n_groups=p.unet.n_groups,
                diffusion_step_embed_dim=p.unet.diffusion_step_embed_dim,
                dtype=dtype,
                conv_impl=conv_impl,
                norm_impl=norm_impl,
            )
        elif p.backbone == "transformer":
            t = p.transformer
            if t.get("norm_impl", "flax") not in NORM_IMPLS:
                raise ValueError(
                    f"config.policy.transformer.norm_impl={t.norm_impl!r}: expected one of {', '.join(NORM_IMPLS)}"
                )
            denoiser = TransformerDenoiser(
                horizon=config.horizon,
                n_obs_steps=config.n_obs_steps,
                n_layer=t.n_layer,
                n_head=t.n_head,
                n_emb=t.n_emb,
                p_drop_emb=t.p_drop_emb,
                p_drop_attn=t.p_drop_attn,
                causal_attn=t.causal_attn,
                dtype=dtype,
                norm_impl=t.get("norm_impl", "flax"),
            )
        else:
            raise ValueError(
                f"config.policy.backbone: unknown backbone {p.backbone!r} (use 'unet' or 'transformer')"
            )
        known = {"encoder_norm_impl": ("flax", NORM_IMPLS), "encoder_conv_impl": ("xla", ENCODER_CONV_IMPLS)}
        encoder_impls = {name: p.get(name, default) for name, (default, _) in known.items()}
        for name, value in encoder_impls.items():
            if value not in known[name][1]:
                raise ValueError(f"config.policy.{name}={value!r}: expected one of {', '.join(known[name][1])}")
        net = PolicyNet(
            denoiser=denoiser,
            image_keys=tuple(p.image_keys),
            lowdim_keys=tuple(p.lowdim_keys),
            dtype=dtype,
            **encoder_impls,
        )
        d = config.diffusion
        return cls(
            net=net,
            stats=stats,
            schedule=diffusion.make_schedule(d.beta_schedule, d.num_train_steps),
            action_dim=action_dim,
            horizon=config.horizon,
            n_obs_steps=config.n_obs_steps,
            n_action_steps=config.n_action_steps,
            crop_shape=tuple(p.crop_shape) if p.image_keys else None,
            sampler=d.sampler,
            num_inference_steps=d.num_inference_steps,
            clip_sample=d.clip_sample,
        )

    # Observations ---------------------------------------------------------------------------------------------------

    def normalize_obs(self, obs: Mapping[str, jax.Array], crop_rng: jax.Array | None = None) -> dict:
        """Raw observations (B, To, ...) -> normalized ones. Images: crop (random if crop_rng, else center), [-1, 1]."""
        out = {}
        for k in self.net.lowdim_keys:
            out[k] = normalizer.normalize(obs[k].astype(jnp.float32), self.stats[k])
        for i, k in enumerate(self.net.image_keys):
            images = obs[k]
            b, t = images.shape[:2]
            flat = images.reshape(b * t, *images.shape[2:])
            if crop_rng is not None:
                flat = random_crop(jax.random.fold_in(crop_rng, i), flat, *self.crop_shape)
            else:
                flat = center_crop(flat, *self.crop_shape)
            flat = normalizer.normalize(flat.astype(jnp.float32) / 255.0, normalizer.image_stats())
            out[k] = flat.reshape(b, t, *flat.shape[1:]).astype(self.net.dtype)
        return out

    # Parameters -----------------------------------------------------------------------------------------------------

    def init(self, rng: jax.Array, example_obs: Mapping[str, jax.Array]) -> Params:
        """Initial parameters, from raw example observations (B, To, ...)."""
        obs = self.normalize_obs(example_obs)
        b = next(iter(obs.values())).shape[0]
        x = jnp.zeros((b, self.horizon, self.action_dim), jnp.float32)
        t = jnp.zeros((b,), jnp.int32)
        return self.net.init({"params": rng}, obs, x, t)["params"]

    # Training -------------------------------------------------------------------------------------------------------

    def loss(
        self, params: Params, batch: Mapping[str, jax.Array], rng: jax.Array, train: bool = True
    ) -> jax.Array:
        """Epsilon-prediction MSE. batch: raw obs {key: (B, To, ...)} and "action" (B, Tp, Da). Returns a scalar.

        train=False (validation) uses center crops and no dropout.
        """
        crop_rng, noise_rng, step_rng, dropout_rng = jax.random.split(rng, 4)
        obs = self.normalize_obs({k: batch[k] for k in self.obs_keys}, crop_rng=crop_rng if train else None)
        actions = normalizer.normalize(batch["action"], self.stats["action"])
        b = actions.shape[0]
        noise = jax.random.normal(noise_rng, actions.shape, jnp.float32)
        t = jax.random.randint(step_rng, (b,), 0, self.schedule.num_train_steps)
        noisy = diffusion.add_noise(self.schedule, actions, noise, t)
        eps = self.net.apply({"params": params}, obs, noisy, t, train=train, rngs={"dropout": dropout_rng})
        return jnp.mean(jnp.square(eps - noise))

    # Inference ------------------------------------------------------------------------------------------------------

    @property
    def obs_keys(self) -> tuple[str, ...]:
        return tuple(self.net.image_keys) + tuple(self.net.lowdim_keys)

    def quantize_params(self, params: Params, quantize: str | None) -> Params:
        """params as they are (quantize None), or with the U-Net's convolution kernels in int8, a float32 scale
        per output channel beside each ("int8": `dp_jax.models.unet1d.int8_conv_kernels`); predict_action runs on
        either."""
        if quantize is None:
            return params
        if quantize != "int8":
            raise ValueError(f"quantize={quantize!r}: expected None or 'int8'")
        if not self.net.flat_condition:
            raise ValueError("int8 quantizes U-Net convolution kernels; this policy's denoiser is not a U-Net")
        return {**params, "denoiser": int8_conv_kernels(params["denoiser"])}

    def predict_action(
        self,
        params: Params,
        obs: Mapping[str, jax.Array],
        rng: jax.Array,
        sampler: str | None = None,
        num_inference_steps: int | None = None,
        unroll: int = 1,
    ) -> dict:
        """Samples an action sequence for raw observations {key: (B, To, ...)}. Pure; jit- and vmap-able.

        The observation features are computed once, and for the U-Net so is every step's FiLM conditioning (one
        batched pass over all N steps); only the rest of the denoiser runs inside the sampler's scan (``unroll``
        denoising steps per iteration, see :func:`dp_jax.diffusion.sample`).
        """
        obs = self.normalize_obs({k: obs[k] for k in self.obs_keys})
        cond = self.net.apply({"params": params}, obs, method=PolicyNet.encode)
        b = cond.shape[0]

        def all_films(steps):  # (N,) timesteps -> every step's U-Net FiLM in one pass, {block: (N, B, 2C)}
            n = steps.shape[0]
            flat = self.net.denoiser.films(params["denoiser"], jnp.repeat(steps, b), jnp.tile(cond, (n, 1)))
            return {name: f.reshape(n, b, -1) for name, f in flat.items()}

        def denoise_fn(x, t, step_films=None):
            return self.net.apply({"params": params}, x, t, cond, films=step_films, method=PolicyNet.denoise)

        step_inputs_fn = all_films if self.net.flat_condition else None
        sample = diffusion.sample(
            denoise_fn,
            self.schedule,
            (b, self.horizon, self.action_dim),
            rng,
            method=sampler or self.sampler,
            num_inference_steps=num_inference_steps or self.num_inference_steps,
            clip_sample=self.clip_sample,
            unroll=unroll,
            step_inputs_fn=step_inputs_fn,
        )
        action_pred = normalizer.unnormalize(sample, self.stats["action"])
        start = self.n_obs_steps - 1
        return {"action": action_pred[:, start : start + self.n_action_steps], "action_pred": action_pred}
