"""DPT dense heads for depth and world points (architecture.md §1.9), NHWC, always float32."""
from __future__ import annotations

import functools

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from stac_jax.model.layers import F32, layer_norm


def _torch_linspace_f32(start: float, end: float, n: int) -> np.ndarray:
    """torch.linspace in float32: forward steps for the first half, backward from `end` for the rest."""
    if n == 1:
        return np.asarray([start], np.float32)
    start32, end32 = np.float32(start), np.float32(end)
    step = (end32 - start32) / np.float32(n - 1)
    i = np.arange(n, dtype=np.float32)
    half = n // 2
    return np.where(i < half, start32 + step * i, end32 - step * (np.float32(n - 1) - i)).astype(np.float32)


@functools.lru_cache(maxsize=64)
def _uv_tables(h: int, w: int, channels: int, aspect: float) -> tuple[np.ndarray, np.ndarray]:
    """The two separable halves of the [h, w, channels] sinusoidal embedding of the normalised uv grid (upstream's
    `position_grid_to_embed`; float64 maths, float32 result): ([w, channels/2] of u, [h, channels/2] of v)."""
    diag = (aspect ** 2 + 1) ** 0.5
    sx, sy = aspect / diag, 1.0 / diag
    xs = _torch_linspace_f32(-sx * (w - 1) / w, sx * (w - 1) / w, w)
    ys = _torch_linspace_f32(-sy * (h - 1) / h, sy * (h - 1) / h, h)

    def sincos(dim, p):
        omega = 1.0 / 100.0 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
        out = p.astype(np.float64)[:, None] * omega[None]
        return np.concatenate([np.sin(out), np.cos(out)], axis=1).astype(np.float32)

    return sincos(channels // 2, xs), sincos(channels // 2, ys)


def uv_embed(h: int, w: int, channels: int, aspect: float):
    """[h, w, channels] uv embedding, built inside the graph from its two small separable tables, so a 518×392
    frame does not put a [H, W, C] constant (~100 MB) into the compiled program (it made the released step's
    lowered program 229 MB)."""
    u, v = (jnp.asarray(t) for t in _uv_tables(h, w, channels, aspect))
    half = channels // 2
    return jnp.concatenate([jnp.broadcast_to(u[None], (h, w, half)), jnp.broadcast_to(v[:, None], (h, w, half))],
                           axis=-1)  # [h, w, channels]


def _align_corners_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] linear interpolation weights with align_corners=True."""
    m = np.zeros((n_out, n_in), np.float64)
    if n_out == 1 or n_in == 1:
        src = np.zeros(n_out)
    else:
        src = np.arange(n_out) * (n_in - 1) / (n_out - 1)
    i0 = np.clip(np.floor(src).astype(int), 0, n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    frac = src - i0
    m[np.arange(n_out), i0] += 1 - frac
    m[np.arange(n_out), i1] += frac
    return m.astype(np.float32)


def resize_align_corners(x, out_hw):
    """Bilinear resize of [N, h, w, C] with align_corners=True (torch semantics), separable."""
    _, h, w, _ = x.shape
    my = jnp.asarray(_align_corners_matrix(h, out_hw[0]))
    mx = jnp.asarray(_align_corners_matrix(w, out_hw[1]))
    x = jnp.einsum("oh,nhwc->nowc", my, x)
    return jnp.einsum("pw,nowc->nopc", mx, x)


def conv(features, k, name, stride=1, pad=None, bias=True):
    p = (k // 2) if pad is None else pad
    return nn.Conv(features, (k, k), strides=(stride, stride), padding=((p, p), (p, p)), use_bias=bias,
                   param_dtype=F32, name=name)


class ConvTranspose(nn.Module):
    """ConvTranspose2d with stride == kernel: out[s*i+p, s*j+q, o] = Σ_c x[i, j, c] W[p, q, c, o] + b[o]."""

    features: int
    k: int

    @nn.compact
    def __call__(self, x):
        n, h, w, c = x.shape
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (self.k, self.k, c, self.features), F32)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), F32)
        y = jnp.einsum("nijc,pqco->nipjqo", x, kernel)
        return y.reshape(n, h * self.k, w * self.k, self.features) + bias


class ResidualConvUnit(nn.Module):
    """relu(x) + conv2(relu(conv1(relu(x)))): upstream's in-place ReLU makes the skip branch relu(x)."""

    features: int

    @nn.compact
    def __call__(self, x):
        x = nn.relu(x)
        y = conv(self.features, 3, "conv1")(x)
        y = conv(self.features, 3, "conv2")(nn.relu(y))
        return x + y


class FusionBlock(nn.Module):
    features: int
    has_residual: bool = True

    @nn.compact
    def __call__(self, x0, x1=None, size=None):
        out = x0
        if self.has_residual:
            out = out + ResidualConvUnit(self.features, name="resConfUnit1")(x1)
        out = ResidualConvUnit(self.features, name="resConfUnit2")(out)
        if size is None:
            size = (2 * out.shape[1], 2 * out.shape[2])
        out = resize_align_corners(out, size)
        return conv(self.features, 1, "out_conv")(out)


class Scratch(nn.Module):
    features: int

    @nn.compact
    def __call__(self, feats):
        l1, l2, l3, l4 = [conv(self.features, 3, f"layer{i + 1}_rn", bias=False)(f) for i, f in enumerate(feats)]
        out = FusionBlock(self.features, False, name="refinenet4")(l4, size=l3.shape[1:3])
        out = FusionBlock(self.features, name="refinenet3")(out, l3, size=l2.shape[1:3])
        out = FusionBlock(self.features, name="refinenet2")(out, l2, size=l1.shape[1:3])
        out = FusionBlock(self.features, name="refinenet1")(out, l1)
        return conv(self.features // 2, 3, "output_conv1")(out)


class DPTHead(nn.Module):
    """Returns (pred [N, H, W, output_dim - 1], conf [N, H, W]) from tapped aggregator layers."""

    features: int
    out_channels: tuple
    layers: tuple
    output_dim: int
    activation: str  # "inv_log" (points) or "exp" (depth)
    patch: int = 14
    patch_start_idx: int = 5

    @nn.compact
    def __call__(self, agg_layers, height: int, width: int):
        h, w = height // self.patch, width // self.patch
        norm = layer_norm(1e-5, "norm")
        feats = []
        for j, li in enumerate(self.layers):
            x = agg_layers[li][:, :, self.patch_start_idx:].astype(F32)  # [B, S, h*w, 2C]
            x = norm(x.reshape(-1, h, w, x.shape[-1]))
            x = conv(self.out_channels[j], 1, f"projects_{j}", pad=0)(x)
            x = x + 0.1 * uv_embed(h, w, self.out_channels[j], width / height)
            if j == 0:
                x = ConvTranspose(self.out_channels[0], 4, name="resize_layers_0")(x)
            elif j == 1:
                x = ConvTranspose(self.out_channels[1], 2, name="resize_layers_1")(x)
            elif j == 3:
                x = conv(self.out_channels[3], 3, "resize_layers_3", stride=2, pad=1)(x)
            feats.append(x)
        out = Scratch(self.features, name="scratch")(feats)
        out = resize_align_corners(out, (h * self.patch, w * self.patch))
        out = out + 0.1 * uv_embed(out.shape[1], out.shape[2], out.shape[3], width / height)
        out = conv(32, 3, "output_conv2_0")(out)
        out = conv(self.output_dim, 1, "output_conv2_2", pad=0)(nn.relu(out))
        pred, conf = out[..., :-1], out[..., -1]
        if self.activation == "inv_log":
            pred = jnp.sign(pred) * jnp.expm1(jnp.abs(pred))
        elif self.activation == "exp":
            pred = jnp.exp(pred)
        else:
            raise ValueError(f"unknown DPT activation {self.activation!r}")
        return pred, 1.0 + jnp.exp(conf)
