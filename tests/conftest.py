"""Shared test set-up: fast CPU compiles, an opt-in persistent compilation cache, converted fixture checkpoints."""
from __future__ import annotations

import os
import pathlib

import jax

# The XLA CPU thunk runtime compiles this model ~4x slower on 2 cores; the classic runtime is still available in
# the JAX line CI pins (0.10.x). Only set on CPU-only JAX 0.10 so newer JAX (GPU machine) never sees the flag.
if jax.__version__.startswith("0.10.") and "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = "--xla_cpu_use_thunk_runtime=false"
# No persistent compilation cache unless STAC_JAX_TEST_CACHE names a directory for one. With it, jaxlib once
# threw from executable.serialize() while writing a train step's entry late in the suite, and the C++ unwind
# faulted into pycolmap's glog failure handler, which deadlocked (py-spy: _Unwind_Find_FDE -> backtrace ->
# pthread_mutex_lock); twice before it hung in deserialize or aborted. Without the cache nothing is serialised.
if os.environ.get("STAC_JAX_TEST_CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["STAC_JAX_TEST_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

FIXTURES = pathlib.Path(__file__).parent / "fixtures"
S3R = FIXTURES / "stream3r_tiny"
SVGGT = FIXTURES / "streamvggt_tiny"


def _convert(tmp_path_factory, src, model, meta, name):
    from convert.__main__ import convert_file

    out = tmp_path_factory.mktemp("ckpt") / name
    convert_file(str(src), str(out), model, str(meta), log=lambda *_: None)
    return out


@pytest.fixture(scope="session")
def s3r_checkpoint(tmp_path_factory):
    return _convert(tmp_path_factory, S3R / "model.safetensors", "stream3r", S3R / "meta.json", "s3r")


@pytest.fixture(scope="session")
def svggt_checkpoint(tmp_path_factory):
    return _convert(tmp_path_factory, SVGGT / "checkpoints.pth", "streamvggt", SVGGT / "meta.json", "svggt")


@pytest.fixture(scope="session")
def s3r_model(s3r_checkpoint):
    import stac_jax

    return stac_jax.load(s3r_checkpoint)


@pytest.fixture(scope="session")
def svggt_model(svggt_checkpoint):
    import stac_jax

    return stac_jax.load(svggt_checkpoint)


@pytest.fixture(scope="session")
def s3r_ref():
    return dict(np.load(S3R / "reference.npz"))


@pytest.fixture(scope="session")
def svggt_ref():
    return dict(np.load(SVGGT / "reference.npz"))


def frames_of(ref) -> np.ndarray:
    """[S, 3, H, W] fixture images -> [S, H, W, 3]."""
    return ref["images"].transpose(0, 2, 3, 1)
