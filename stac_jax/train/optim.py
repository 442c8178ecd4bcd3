"""The optimiser: AdamW with linear warmup and cosine decay, global-norm gradient clipping (optax)."""
from __future__ import annotations

import dataclasses

import optax


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 3e-4
    warmup_steps: int = 100
    end_lr_fraction: float = 0.05  # the cosine ends at lr · this
    weight_decay: float = 0.05
    clip_norm: float = 1.0
    b1: float = 0.9
    b2: float = 0.95

    def __post_init__(self):
        if self.lr <= 0 or self.clip_norm <= 0:
            raise ValueError("lr and clip_norm must be > 0")
        if self.warmup_steps < 0 or not 0 <= self.end_lr_fraction <= 1:
            raise ValueError("warmup_steps must be >= 0 and end_lr_fraction in [0, 1]")


def schedule(cfg: OptimConfig, total_steps: int) -> optax.Schedule:
    warmup = min(cfg.warmup_steps, max(total_steps - 1, 0))
    return optax.warmup_cosine_decay_schedule(0.0 if warmup else cfg.lr, cfg.lr, warmup, max(total_steps, warmup + 1),
                                              cfg.lr * cfg.end_lr_fraction)


def make_optimizer(cfg: OptimConfig, total_steps: int) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.clip_norm),
                       optax.adamw(schedule(cfg, total_steps), b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay))
