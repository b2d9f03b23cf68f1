"""A model is a static tuple of layer specs plus a dict of arrays; one interpreter runs it in JAX.

The same layer tuple is turned into an ONNX graph by ``onnx_export``, so the JAX model and the exported graph
cannot drift apart. Images are NHWC float32; convolutions use TF ``SAME`` padding (the EfficientNet-Lite
convention; identical to symmetric padding for stride 1 and odd kernels). Weights: conv ``w`` is HWIO (I = 1 for
depthwise), dense ``w`` is (in, out); batch norm is already folded into ``w``/``b``.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

ACTIVATIONS = (None, "relu", "relu6")


@dataclass(frozen=True)
class Normalize:
    """(x - mean) / std per RGB channel; x is raw 0..255 RGB."""

    mean: tuple[float, float, float]
    std: tuple[float, float, float]


@dataclass(frozen=True)
class Conv:
    """2-D convolution ``params[name] = {"w": (kh, kw, cin/groups, cout), "b": (cout,)}``, SAME padding."""

    name: str
    stride: int = 1
    groups: int = 1
    act: str | None = None


@dataclass(frozen=True)
class MaxPool:
    """Non-overlapping max pooling (window = stride = size, floor)."""

    size: int = 2


@dataclass(frozen=True)
class GlobalAvgPool:
    """Mean over H and W: (N, H, W, C) -> (N, C)."""


@dataclass(frozen=True)
class Flatten:
    """(N, H, W, C) -> (N, H*W*C) in NHWC order."""


@dataclass(frozen=True)
class Dense:
    """``x @ w + b`` with ``params[name] = {"w": (in, out), "b": (out,)}``."""

    name: str
    act: str | None = None


@dataclass(frozen=True)
class Dropout:
    """Inverted dropout while training; identity at inference (absent from the ONNX graph)."""

    rate: float


@dataclass(frozen=True)
class Residual:
    """``x + body(x)``."""

    body: tuple


def _act(x, act):
    if act is None:
        return x
    if act == "relu":
        return jax.nn.relu(x)
    if act == "relu6":
        return jnp.clip(x, 0.0, 6.0)
    raise ValueError(f"unknown activation {act!r}")


def _run(layers, params, x, train: bool, rng):
    for layer in layers:
        if isinstance(layer, Normalize):
            x = (x - jnp.asarray(layer.mean, x.dtype)) / jnp.asarray(layer.std, x.dtype)
        elif isinstance(layer, Conv):
            p = params[layer.name]
            x = jax.lax.conv_general_dilated(x, p["w"], (layer.stride, layer.stride), "SAME",
                                             dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                             feature_group_count=layer.groups)
            x = _act(x + p["b"], layer.act)
        elif isinstance(layer, MaxPool):
            s = layer.size
            x = jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, s, s, 1), (1, s, s, 1), "VALID")
        elif isinstance(layer, GlobalAvgPool):
            x = jnp.mean(x, axis=(1, 2))
        elif isinstance(layer, Flatten):
            x = x.reshape(x.shape[0], -1)
        elif isinstance(layer, Dense):
            p = params[layer.name]
            x = _act(x @ p["w"] + p["b"], layer.act)
        elif isinstance(layer, Dropout):
            if train and layer.rate > 0:
                rng, sub = jax.random.split(rng)
                keep = jax.random.bernoulli(sub, 1.0 - layer.rate, x.shape)
                x = jnp.where(keep, x / (1.0 - layer.rate), 0.0)
        elif isinstance(layer, Residual):
            y, rng = _run(layer.body, params, x, train, rng)
            x = x + y
        else:
            raise TypeError(f"unknown layer {layer!r}")
    return x, rng


def apply(layers: tuple, params: dict, x, *, train: bool = False, rng=None):
    """Run ``layers`` on x. Returns (logits, features): the last Dense layer's output and its input
    (the embedding used for open-set rejection). A model without a final Dense returns (x, x)."""
    if train and rng is None:
        rng = jax.random.PRNGKey(0)
    *body, last = layers
    if not isinstance(last, Dense):
        out, _ = _run(layers, params, x, train, rng)
        return out, out
    feats, rng = _run(tuple(body), params, x, train, rng)
    logits, _ = _run((last,), params, feats, train, rng)
    return logits, feats


def he_normal(key, shape, fan_in: int) -> jnp.ndarray:
    """He (Kaiming) normal initialisation for ReLU layers."""
    return jax.random.normal(key, shape, jnp.float32) * np.sqrt(2.0 / fan_in)


def init_conv(key, k: int, cin: int, cout: int) -> dict:
    return {"w": he_normal(key, (k, k, cin, cout), k * k * cin), "b": jnp.zeros((cout,), jnp.float32)}


def init_dense(key, cin: int, cout: int, scale: float = 1.0) -> dict:
    return {"w": he_normal(key, (cin, cout), cin) * scale, "b": jnp.zeros((cout,), jnp.float32)}


def to_numpy(params: dict) -> dict:
    """Deep-copy a params pytree to float32 numpy arrays."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a, dtype=np.float32), params)
