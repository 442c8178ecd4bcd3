"""Shared test set-up: fast CPU compiles, an opt-in persistent compilation cache, converted fixture checkpoints."""
from __future__ import annotations

import os
import pathlib

import jax

# The XLA CPU thunk runtime compiles this model ~4x slower on 2 cores; the classic runtime is still available in
# the JAX line CI pins (0.10.x). Only set on CPU-only JAX 0.10 so newer JAX (GPU machine) never sees the flag.
if jax.__version__.startswith("0.10.") and "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = "--xla_cpu_use_thunk_runtime=false"
# A persistent compilation cache only where STAC_JAX_TEST_CACHE names a directory for one (a cache shared with
# other runs once served entries from other flags and code).
if os.environ.get("STAC_JAX_TEST_CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["STAC_JAX_TEST_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

FIXTURES = pathlib.Path(__file__).parent / "fixtures"
S3R = FIXTURES / "stream3r_tiny"
SVGGT = FIXTURES / "streamvggt_tiny"


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_code():
    """Drop every compiled executable after each test module. XLA:CPU maps each kernel's code and data as their
    own pages, and a whole suite's worth of live executables passed vm.max_map_count (65530): LLVM's section
    allocator then hit report_fatal_error -> abort, or deadlocked in pycolmap's fault handler (py-spy, gdb)."""
    yield
    jax.clear_caches()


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
