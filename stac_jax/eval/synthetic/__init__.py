"""Synthetic evaluation data: a ray-cast room, looping camera paths, dataset-layout writers."""
from stac_jax.eval.synthetic.paths import loop_path
from stac_jax.eval.synthetic.scene import Box, Rendered, Scene, SceneConfig
from stac_jax.eval.synthetic.writers import (WrittenSequence, default_intrinsic, write_dataset,
                                             write_sequence)

__all__ = ["Box", "Rendered", "Scene", "SceneConfig", "WrittenSequence", "default_intrinsic",
           "loop_path", "write_dataset", "write_sequence"]
