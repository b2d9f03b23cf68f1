"""Adam with decoupled weight decay (AdamW) over parameter pytrees, as plain functions."""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class AdamConfig:
    """lr: step size; b1, b2: moment decay rates; eps: denominator guard; weight_decay: decoupled L2 factor
    applied to weight matrices only (``w`` leaves), per step, times lr."""

    lr: float = 1e-3
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 1e-4


def init(params) -> dict:
    """Optimizer state: step count and first/second moments shaped like params."""
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    return {"t": jnp.zeros((), jnp.int32), "m": zeros, "v": jax.tree_util.tree_map(jnp.zeros_like, params)}


def update(params, grads, state: dict, cfg: AdamConfig, lr_scale=1.0):
    """One AdamW step; returns (new params, new state). lr_scale multiplies lr (for schedules)."""
    t = state["t"] + 1
    m = jax.tree_util.tree_map(lambda m, g: cfg.b1 * m + (1 - cfg.b1) * g, state["m"], grads)
    v = jax.tree_util.tree_map(lambda v, g: cfg.b2 * v + (1 - cfg.b2) * g * g, state["v"], grads)
    c1 = 1 - cfg.b1 ** t.astype(jnp.float32)
    c2 = 1 - cfg.b2 ** t.astype(jnp.float32)
    lr = cfg.lr * lr_scale

    def step(path, p, m, v):
        decay = cfg.weight_decay * p if path and getattr(path[-1], "key", None) == "w" else 0.0
        return p - lr * ((m / c1) / (jnp.sqrt(v / c2) + cfg.eps) + decay)

    new = jax.tree_util.tree_map_with_path(step, params, m, v)
    return new, {"t": t, "m": m, "v": v}
