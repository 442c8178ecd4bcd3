"""Model sizes for training from scratch (small enough for a CPU budget), as `ModelConfig` presets."""
from __future__ import annotations

import enum

from stac_jax.config import ModelConfig


class ModelSize(enum.Enum):
    MICRO = "micro"  # C 32, 2 layers, 1 camera iteration: the quick tests (compiles in seconds)
    TINY = "tiny"  # the bundled fixtures' config (C 64, 4 layers): tests
    SMALL = "small"  # C 128, 6 layers
    BASE = "base"  # C 192, 8 layers


def model_config(size: ModelSize, img_size: int = 518) -> ModelConfig:
    """The `ModelConfig` of a size. `img_size` sizes the encoder's position table (interpolated per frame)."""
    if size is ModelSize.MICRO:
        return ModelConfig(embed_dim=32, depth=2, num_heads=2, enc_depth=1, enc_heads=2, dpt_features=16,
                           dpt_out_channels=(8, 16, 32, 32), dpt_layers=(0, 0, 1, 1), cam_trunk_depth=1,
                           cam_heads=2, cam_iterations=1, img_size=img_size)
    if size is ModelSize.TINY:
        base = ModelConfig.tiny()
        return ModelConfig(**{**base.to_dict(), "img_size": img_size})
    if size is ModelSize.SMALL:
        return ModelConfig(embed_dim=128, depth=6, num_heads=4, enc_depth=4, enc_heads=4, dpt_features=48,
                           dpt_out_channels=(32, 64, 128, 128), dpt_layers=(1, 3, 4, 5), cam_trunk_depth=2,
                           cam_heads=4, img_size=img_size)
    if size is ModelSize.BASE:
        return ModelConfig(embed_dim=192, depth=8, num_heads=6, enc_depth=6, enc_heads=6, dpt_features=64,
                           dpt_out_channels=(48, 96, 192, 192), dpt_layers=(1, 3, 5, 7), cam_trunk_depth=2,
                           cam_heads=6, img_size=img_size)
    raise ValueError(f"unknown model size {size!r}")
