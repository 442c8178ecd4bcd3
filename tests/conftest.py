"""Shared test set-up: fast CPU compiles, a per-run persistent compilation cache, converted fixture checkpoints."""
from __future__ import annotations

import atexit
import os
import pathlib
import shutil
import tempfile

import jax

# Compiling, not running, is most of the suite's time (tiny models). On CPU-only JAX 0.10 (the line CI pins; newer
# JAX on the GPU machine never sees these flags): the classic runtime (the thunk runtime compiles this model ~4x
# slower on 2 cores) and LLVM's -O0 (backend compile time 405 s against 697 s on five test modules: README).
if jax.__version__.startswith("0.10.") and "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = "--xla_cpu_use_thunk_runtime=false --xla_backend_optimization_level=0"
# A persistent compilation cache in a fresh directory of this run (removed at exit), so that a program compiled by
# one test module is not compiled again by the next (conftest clears the in-memory caches after each module).
# STAC_JAX_TEST_CACHE=DIR keeps one in DIR instead; =off runs without. A directory shared with other runs once
# served entries compiled from other flags and code: share one only between runs of the same checkout.
_CACHE = os.environ.get("STAC_JAX_TEST_CACHE", "")
if _CACHE != "off":
    if not _CACHE:
        _CACHE = tempfile.mkdtemp(prefix="stac_jax_test_jit_")
        atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
        os.environ["STAC_JAX_TEST_CACHE"] = _CACHE  # subprocesses of the tests (test_sharding) share it
    jax.config.update("jax_compilation_cache_dir", _CACHE)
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
