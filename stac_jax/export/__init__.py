"""Writers of the reconstruction job's results: the bounded point accumulator, per-frame npz, COLMAP text,
glTF binary scene, preview picture. Each module has one format; `stac_jax.reconstruct` calls them."""
