"""Converted checkpoint directories: strict loading, exact save/load round trip, the bundled demo checkpoint."""
from __future__ import annotations

import json
import os
import pathlib
import shutil

import jax
import numpy as np
import pytest

import stac_jax
from conftest import S3R
from stac_jax import checkpoint
from stac_jax.checkpoint import CheckpointError
from stac_jax.config import ModelConfig, ModelKind

BUNDLED = pathlib.Path(stac_jax.__file__).parent / "assets" / "tiny_stream3r"


def _copy(src, tmp_path, name="ckpt") -> pathlib.Path:
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def _edit_meta(path: pathlib.Path, edit):
    meta_path = path / checkpoint.META
    meta = json.loads(meta_path.read_text())
    edit(meta)
    meta_path.write_text(json.dumps(meta))


def _assert_trees_equal(a, b):
    fa, ta = jax.tree_util.tree_flatten_with_path(a)
    fb, tb = jax.tree_util.tree_flatten_with_path(b)
    assert ta == tb
    for (ka, va), (_, vb) in zip(fa, fb):
        va, vb = np.asarray(va), np.asarray(vb)
        assert va.dtype == vb.dtype and va.shape == vb.shape, jax.tree_util.keystr(ka)
        assert np.array_equal(va, vb), jax.tree_util.keystr(ka)


def test_missing_directory(tmp_path):
    with pytest.raises(CheckpointError, match=r"not found: .*nowhere"):
        stac_jax.load(tmp_path / "nowhere")


def test_directory_without_meta(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match=r"no stac_jax\.json.*python -m convert"):
        stac_jax.load(tmp_path / "empty")


def test_foreign_directory(tmp_path):
    d = tmp_path / "foreign"
    d.mkdir()
    (d / "model.safetensors").write_bytes(os.urandom(256))
    (d / "config.json").write_text('{"hidden_size": 1024}')
    (d / "params").mkdir()
    with pytest.raises(CheckpointError, match=r"not a stac-jax checkpoint \(no stac_jax\.json\)"):
        stac_jax.load(d)


def test_corrupt_meta_json(s3r_checkpoint, tmp_path):
    d = _copy(s3r_checkpoint, tmp_path)
    (d / checkpoint.META).write_text('{"format": "stac-jax-checkpoint", "version": 1, "config": {')
    with pytest.raises(CheckpointError, match=r"stac_jax\.json is unreadable"):
        stac_jax.load(d)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(format="some-other-format"), r"not a stac-jax checkpoint description"),
    (lambda m: m.update(version=2), r"unsupported checkpoint version 2"),
    (lambda m: m.pop("version"), r"unsupported checkpoint version None"),
    (lambda m: m.update(model="dust3r"), r"bad model description.*dust3r"),
    (lambda m: m["config"].update(heads_of_hydra=3), r"bad model description.*heads_of_hydra"),
    (lambda m: m.pop("config"), r"bad model description.*config"),
])
def test_meta_of_another_format_or_version(s3r_checkpoint, tmp_path, edit, message):
    d = _copy(s3r_checkpoint, tmp_path)
    _edit_meta(d, edit)
    with pytest.raises(CheckpointError, match=message):
        stac_jax.load(d)


def test_meta_json_that_is_a_list(s3r_checkpoint, tmp_path):
    d = _copy(s3r_checkpoint, tmp_path)
    (d / checkpoint.META).write_text("[1, 2, 3]")
    with pytest.raises(CheckpointError, match="not a stac-jax checkpoint description"):
        stac_jax.load(d)


def test_config_that_does_not_match_the_params(s3r_checkpoint, tmp_path):
    d = _copy(s3r_checkpoint, tmp_path)
    _edit_meta(d, lambda m: m["config"].update(embed_dim=128))
    with pytest.raises(CheckpointError, match=r"do not match the model config") as e:
        stac_jax.load(d)
    msg = str(e.value)
    assert "camera_token" in msg and "(1, 2, 1, 64)" in msg and "(1, 2, 1, 128)" in msg


def test_config_with_more_blocks_than_the_params(s3r_checkpoint, tmp_path):
    d = _copy(s3r_checkpoint, tmp_path)
    _edit_meta(d, lambda m: m["config"].update(depth=5))
    with pytest.raises(CheckpointError, match=r"frame_blocks_4"):
        stac_jax.load(d)


def test_params_directory_deleted(s3r_checkpoint, tmp_path):
    d = _copy(s3r_checkpoint, tmp_path)
    shutil.rmtree(d / "params")
    with pytest.raises(CheckpointError, match=r"params/ directory is missing"):
        stac_jax.load(d)


def test_params_truncated(s3r_checkpoint, tmp_path):
    d = _copy(s3r_checkpoint, tmp_path)
    data = [p for p in (d / "params").rglob("*") if p.is_file() and p.parent.name == "d"]
    assert data, "expected orbax OCDBT data files under params/"
    for p in data:
        with open(p, "r+b") as f:
            f.truncate(p.stat().st_size // 2)
    with pytest.raises(CheckpointError, match=r"params do not restore"):
        stac_jax.load(d)


def test_params_emptied(s3r_checkpoint, tmp_path):
    d = _copy(s3r_checkpoint, tmp_path)
    shutil.rmtree(d / "params")
    (d / "params").mkdir()
    with pytest.raises(CheckpointError, match=r"params do not restore.*_METADATA"):
        stac_jax.load(d)


def test_save_load_round_trip_is_exact(s3r_model, tmp_path):
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda x: rng.standard_normal(x.shape).astype(np.float32), s3r_model.params)
    out = tmp_path / "saved"
    checkpoint.save(out, params, s3r_model.config, ModelKind.STREAMVGGT, extra={"note": "round trip"})
    loaded = stac_jax.load(out)
    assert loaded.config == s3r_model.config and loaded.kind is ModelKind.STREAMVGGT
    _assert_trees_equal(loaded.params, params)
    meta = json.loads((out / checkpoint.META).read_text())
    assert meta["note"] == "round trip" and meta["format"] == checkpoint.FORMAT


def test_save_refuses_to_overwrite(s3r_model, s3r_checkpoint, tmp_path):
    d = _copy(s3r_checkpoint, tmp_path)
    before = sorted(str(p.relative_to(d)) for p in d.rglob("*"))
    with pytest.raises(FileExistsError, match="already exists"):
        checkpoint.save(d, s3r_model.params, s3r_model.config, ModelKind.STREAM3R)
    assert sorted(str(p.relative_to(d)) for p in d.rglob("*")) == before
    other = tmp_path / "not_a_checkpoint"
    other.mkdir()
    (other / "data.bin").write_bytes(b"keep")
    with pytest.raises(CheckpointError, match="refusing to overwrite"):
        checkpoint.save(other, s3r_model.params, s3r_model.config, ModelKind.STREAM3R, overwrite=True)
    assert (other / "data.bin").read_bytes() == b"keep"


def test_nan_params_are_refused(s3r_model, tmp_path):
    params = jax.tree.map(np.asarray, s3r_model.params)
    params["aggregator"]["camera_token"] = np.full_like(params["aggregator"]["camera_token"], np.nan)
    out = tmp_path / "nan"
    checkpoint.save(out, params, s3r_model.config, ModelKind.STREAM3R)
    with pytest.raises(CheckpointError, match="NaN or inf"):
        stac_jax.load(out)


def test_bundled_demo_checkpoint_equals_a_fresh_conversion(s3r_model):
    """The bundled `assets/tiny_stream3r` must never go stale against the fixture it was converted from."""
    demo = stac_jax.load(BUNDLED)
    assert demo.kind is ModelKind.STREAM3R
    assert demo.config == ModelConfig.from_json(S3R / "meta.json") == s3r_model.config
    _assert_trees_equal(demo.params, s3r_model.params)
