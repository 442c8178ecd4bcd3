"""Training a small Causal-VGGT in JAX on randomised synthetic scenes (issue 8).

`data` (batches with VGGT-normalised ground truth), `forward` (the frame-causal sequence forward, equal to
streaming), `losses`, `optim` (optax), `loop` (orbax-resumable run, export), `cli` (`python -m stac_jax.train`).
"""
