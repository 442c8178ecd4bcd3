"""Streams sharded over 4 CPU devices (a subprocess: XLA_FLAGS must be set before jax is imported) equal the same
streams run one by one; the cache stays split along its stream axis, the parameters replicated."""
from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent('''
    import sys
    import jax
    import numpy as np
    import stac_jax
    from stac_jax import api
    from stac_jax.session import _jitted_step

    assert len(jax.devices()) == 4, jax.devices()
    model = stac_jax.load(sys.argv[1])
    base = np.load(sys.argv[2])["images"].transpose(0, 2, 3, 1)  # [8, 56, 70, 3]
    videos = [np.roll(base, 5 * i, axis=2)[:n] for i, n in enumerate((5, 4, 3, 5))]  # ragged ends
    cfg = stac_jax.CacheConfig.full(6)

    # placement: every cache leaf split over the 4 devices along its stream axis, one stream per device
    cache = stac_jax.init_cache(model, cfg, batch=4, chunk=2, height=56, width=70, devices=4)
    for leaf, axis in zip(jax.tree.leaves(cache), jax.tree.leaves(api.batch_axes(cache))):
        assert leaf.sharding.spec[axis] == "streams" and len(leaf.sharding.device_set) == 4, leaf.sharding
        assert leaf.addressable_shards[0].data.shape[axis] == 1
    frames = np.stack([v[:2] for v in videos])
    out, cache = _jitted_step(cache)(api.replicate(model.params, cache), cache, api.shard_streams(frames, cache),
                                     api.shard_streams(np.ones((4, 2), bool), cache))
    assert cache.agg.k.sharding.spec[1] == "streams" and out.depth.sharding.spec[0] == "streams"

    sharded = {i: [] for i in range(4)}
    for i, r in stac_jax.stream_many(videos, model, cache=cfg, chunk_size=2, devices=4):
        sharded[i].append(r)
    worst = 0.0
    for i, v in enumerate(videos):
        alone = list(stac_jax.stream(iter(v), model, cache=cfg, chunk_size=2))
        assert [r.index for r in sharded[i]] == [r.index for r in alone] == list(range(len(v)))
        for a, b in zip(sharded[i], alone):
            for f in ("depth", "world_points", "pose_enc"):
                x, y = getattr(a, f), getattr(b, f)
                worst = max(worst, float(np.abs(x - y).max() / max(1.0, np.abs(y).max())))
            assert a.stats["kv_bytes_total"] == b.stats["kv_bytes_total"]
    assert worst <= 1e-5, worst

    # another configuration on the same devices gets its own sharded step (outputs pinned to its own cache)
    second = list(stac_jax.stream_many(videos[:2], model, cache=stac_jax.CacheConfig.window(3), chunk_size=2,
                                       devices=4))
    assert [r.index for i, r in second if i == 0] == list(range(5))
    assert all(np.isfinite(r.depth).all() for _, r in second)
    print("OK", worst)
''')


def test_four_streams_on_four_devices_equal_one_by_one(s3r_checkpoint):
    root = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(root))
    if os.environ.get("STAC_JAX_TEST_CACHE", "off") != "off":  # the per-run cache of conftest.py
        env.update(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5", JAX_COMPILATION_CACHE_DIR=env["STAC_JAX_TEST_CACHE"])
    ref = root / "tests" / "fixtures" / "stream3r_tiny" / "reference.npz"
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(s3r_checkpoint), str(ref)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.strip().startswith("OK")
