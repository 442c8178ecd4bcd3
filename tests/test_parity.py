"""Parity with the upstream torch models (fixtures from tests/fixtures, float32 on the CPU).

Tolerance: every field's max abs error <= 1e-4 (measured: <= 2e-5 on points, <= 7e-6 elsewhere).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stac_jax
from conftest import frames_of
from stac_jax.config import CameraCacheMode
from stac_jax.model.vggt import encoder_tokens
from stac_jax.step import StreamShape, make_policy, make_step

TOL = 1e-4
FIELDS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def run_stream(model, frames, cache, camera="per_iteration", return_layers=False):
    """Stream frames one at a time through a raw step (so aggregator layers can be returned)."""
    mode = CameraCacheMode(camera)
    policy = make_policy(model.config, cache, mode, jnp.float32)
    shape = StreamShape(1, 1, frames.shape[1], frames.shape[2])
    step = make_step(model.config, policy, shape, jnp.float32, mode, return_layers=return_layers)
    state = policy.init(shape)
    outs = []
    for f in frames:
        o, state = step(model.params, state, jnp.asarray(f[None, None]))
        outs.append(jax.tree.map(np.asarray, o))
    return outs


def stacked(outs, field):
    x = np.concatenate([getattr(o, field)[0] for o in outs])
    return x


def compare(outs, ref, prefix):
    for f in FIELDS:
        want = ref[prefix + f]
        if f == "depth":
            want = want[..., 0]
        got = stacked(outs, f)
        assert got.shape == want.shape, f
        err = np.abs(got - want).max()
        assert err <= TOL, f"{prefix}{f}: max abs error {err:.3g} > {TOL}"


@pytest.fixture(scope="module")
def s3r_full(s3r_model, s3r_ref):
    return run_stream(s3r_model, frames_of(s3r_ref), stac_jax.CacheConfig.full(8), return_layers=True)


@pytest.fixture(scope="module")
def svggt_full(svggt_model, svggt_ref):
    return run_stream(svggt_model, frames_of(svggt_ref), stac_jax.CacheConfig.full(8), return_layers=True)


def test_encoder_tokens_match_streamvggt(svggt_model, svggt_ref):
    got = np.asarray(encoder_tokens(svggt_model.params, svggt_model.config, jnp.asarray(frames_of(svggt_ref)[:1])))
    err = np.abs(got[0] - svggt_ref["patch_embed_frame0"]).max()
    assert err <= TOL, err


@pytest.mark.parametrize("which", ["s3r", "svggt"])
def test_aggregator_layers_match_causal_forward(which, s3r_full, svggt_full, s3r_ref, svggt_ref):
    outs, ref = (s3r_full, s3r_ref) if which == "s3r" else (svggt_full, svggt_ref)
    for i in range(4):
        got = np.concatenate([o.layers[i][0] for o in outs])
        err = np.abs(got - ref[f"aggregator_layer{i}"]).max()
        assert err <= TOL, f"layer {i}: {err}"


def test_stream3r_full_cache_matches_causal_forward(s3r_full, s3r_ref):
    compare(s3r_full, s3r_ref, "causal_")


def test_stream3r_full_cache_matches_causal_session(s3r_full, s3r_ref):
    compare(s3r_full, s3r_ref, "stream_causal_")


def test_streamvggt_full_cache_matches_causal_forward(svggt_full, svggt_ref):
    compare(svggt_full, svggt_ref, "causal_")


def test_streamvggt_shared_camera_cache_matches_upstream_inference(svggt_model, svggt_ref):
    outs = run_stream(svggt_model, frames_of(svggt_ref), stac_jax.CacheConfig.full(8), camera="shared")
    compare(outs, svggt_ref, "stream_")
    # and the quirk is real: shared-cache poses differ from the causal forward
    assert np.abs(stacked(outs, "pose_enc") - svggt_ref["causal_pose_enc"]).max() > 1e-3


def test_stream3r_window5_matches_window_session(s3r_model, s3r_ref):
    outs = run_stream(s3r_model, frames_of(s3r_ref), stac_jax.CacheConfig.window(5))
    compare(outs, s3r_ref, "stream_window_")
    # frames 6, 7 really left the window: they differ from the full-cache outputs
    assert np.abs(stacked(outs, "pose_enc")[6:] - s3r_ref["causal_pose_enc"][6:]).max() > 1e-4


def test_public_stream_api_matches_fixture(s3r_model, s3r_ref):
    results = list(stac_jax.stream(iter(frames_of(s3r_ref)), s3r_model, cache=stac_jax.CacheConfig.full(8)))
    assert [r.index for r in results] == list(range(8))
    for r in results:
        assert r.depth.shape == (56, 70) and r.world_points.shape == (56, 70, 3)
        assert r.extrinsic.shape == (3, 4) and r.intrinsic.shape == (3, 3)
        assert np.abs(r.world_points - s3r_ref["stream_causal_world_points"][r.index]).max() <= TOL
        assert np.abs(r.pose_enc - s3r_ref["stream_causal_pose_enc"][r.index]).max() <= TOL


def test_a_mostly_empty_full_cache_changes_nothing(s3r_model, s3r_ref, s3r_full):
    """Capacity 300 frames holding 1..8 (issue 13: only the filled key blocks are attended): one compilation,
    the same predictions as the capacity-8 cache (float32, 5e-5: a 2048-key block of mostly masked slots against
    one 200-key block sums in another order; measured 1.4e-5 on world points of magnitude ~1) and so the upstream
    causal forward."""
    from stac_jax.session import clear_step_cache

    clear_step_cache()
    session = stac_jax.Session(s3r_model, cache=stac_jax.CacheConfig.full(300), chunk_size=1)
    outs = [r for f in frames_of(s3r_ref) for r in session.push(f)]
    assert session.traces == 1
    for f in FIELDS:
        got = np.stack([getattr(r, f) for r in outs])
        want = stacked(s3r_full, f)
        assert np.abs(got - want).max() <= 5e-5, (f, np.abs(got - want).max())
