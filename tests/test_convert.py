"""The torch → stac-jax converter: the full released key list, strict rejections, file formats, the CLI, values."""
from __future__ import annotations

import collections
import json
import math
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from conftest import FIXTURES, S3R, SVGGT
from convert.__main__ import main as convert_main
from convert.mapping import ConversionError, convert_state_dict, flatten_params
from convert.torch_io import CheckpointReadError, read_state_dict
from stac_jax.checkpoint import param_shapes
from stac_jax.config import ModelConfig

import make_released_keys

REPO = pathlib.Path(__file__).resolve().parent.parent
RELEASED = json.loads((FIXTURES / "released_keys.json").read_text())
TRACK = "track_head."


class Opaque:
    """An arbitrary Python object: torch.load(weights_only=True) must refuse to unpickle it."""


@pytest.fixture(scope="module")
def released_shapes():
    return param_shapes(ModelConfig.released())


@pytest.fixture(scope="module")
def tiny_shapes():
    return param_shapes(ModelConfig.from_json(S3R / "meta.json"))


@pytest.fixture(scope="module")
def tiny_state():
    return read_state_dict(S3R / "model.safetensors")


def _as_structs(entries):
    return {k: jax.ShapeDtypeStruct(tuple(s), np.float32) for k, s in entries}


def _torch_state(state):
    import torch

    return {k: torch.from_numpy(np.array(v)) for k, v in state.items()}


# -- the released key list ------------------------------------------------------------------------------------


def test_released_key_list_counts_and_totals():
    keys = [k for k, _ in RELEASED]
    assert len(keys) == len(set(keys)) == 1797  # StreamVGGT
    assert sum(k.startswith(TRACK) for k in keys) == 394
    assert sum(not k.startswith(TRACK) for k in keys) == 1403  # STream3R
    count, total = collections.Counter(), collections.Counter()
    for k, shape in RELEASED:
        group = "patch_embed" if k.startswith("aggregator.patch_embed.") else k.split(".")[0]
        if k.startswith(("aggregator.frame_blocks.", "aggregator.global_blocks.")):
            group = k.split(".")[1]
        if k.startswith("track_head."):
            count[k.split(".")[1]] += 1
        count[group] += 1
        total[k.split(".")[0]] += math.prod(shape)
        if group == "patch_embed":
            total["patch_embed"] += math.prod(shape)
    # §5.2 heading: per-module tensor counts and parameter totals
    assert count["patch_embed"] == 344 and count["frame_blocks"] == count["global_blocks"] == 432
    assert count["aggregator"] == 2 and count["camera_head"] == 69
    assert count["point_head"] == count["depth_head"] == 62
    assert count["feature_extractor"] == 58 and count["tracker"] == 336
    assert total["patch_embed"] == 304_372_736
    assert total["aggregator"] == 909_112_320
    assert total["camera_head"] == 216_174_610
    assert total["point_head"] == 32_654_628
    assert total["depth_head"] == 32_654_562
    assert total["track_head"] == 65_941_396


SNIPPET = """### 5.2 listing
With `{dpt}` ∈ {left, right}:
```
top.token                        (1, 2, 8)
top.blocks.{i}.norm|ln .weight|bias   (8,)          i = 0..1
top.blocks.{i}.fc.weight         (16, 8)   .bias (16,)
top.{a,b}_x.{i}.attn.in_proj_weight (24, 8) / in_proj_bias (24,)
{dpt}.conv{1,2}.weight (D, 8, 3, 3)    # D = 4 left, 2 right
{dpt}.ref{r}.out.weight (8, 8, 1, 1) .bias (8,)    r = 1..2
(a note without keys)
extra.* = DPT layout above for ref1-2 (same shapes), and then:
  sub.u1.weight (3, 3); u2 (5, 5)
  ref{r}.resConfUnit{1,2} (7, 7)+bias (RCU1 only r=1..1)
```
Layout conversions
"""


def test_parser_expands_the_notation():
    got = make_released_keys.parse(make_released_keys.section_5_2(SNIPPET))
    want = [["top.token", [1, 2, 8]]]
    for i in range(2):
        want += [[f"top.blocks.{i}.{n}.{p}", [8]] for n in ("norm", "ln") for p in ("weight", "bias")]
    for i in range(2):
        want += [[f"top.blocks.{i}.fc.weight", [16, 8]]]
    for i in range(2):
        want += [[f"top.blocks.{i}.fc.bias", [16]]]
    for name in ("top.a_x", "top.b_x"):
        want += [[f"{name}.{i}.attn.in_proj_weight", [24, 8]] for i in range(2)]
    for name in ("top.a_x", "top.b_x"):
        want += [[f"{name}.{i}.attn.in_proj_bias", [24]] for i in range(2)]
    want += [[f"{h}.conv{c}.weight", [d, 8, 3, 3]] for h, d in (("left", 4), ("right", 2)) for c in (1, 2)]
    want += [[f"{h}.ref{r}.out.weight", [8, 8, 1, 1]] for h in ("left", "right") for r in (1, 2)]
    want += [[f"{h}.ref{r}.out.bias", [8]] for h in ("left", "right") for r in (1, 2)]
    want += [[f"extra.ref{r}.out.weight", [8, 8, 1, 1]] for r in (1, 2)]
    want += [[f"extra.ref{r}.out.bias", [8]] for r in (1, 2)]
    want += [["extra.sub.u1.weight", [3, 3]], ["extra.sub.u2.weight", [5, 5]]]
    for p, s in (("weight", [7, 7]), ("bias", [7])):
        want += [[f"extra.ref1.resConfUnit1.{p}", s], [f"extra.ref1.resConfUnit2.{p}", s],
                 [f"extra.ref2.resConfUnit2.{p}", s]]
    assert sorted(map(list, got)) == sorted(want)
    assert len(got) == len(want)


def test_parser_rejects_an_index_without_range():
    with pytest.raises(make_released_keys.SpecParseError, match=r"\{j\}"):
        make_released_keys.parse("### 5.2\n```\na.{j}.w (3,)\n```\nLayout conversions\n")


def test_committed_json_is_the_parse_of_the_spec_when_available():
    """The committed JSON must be what the script produces (checked when ../shared exists, e.g. in dev)."""
    spec = make_released_keys.DEFAULT_SPEC
    if spec.is_file():
        parsed = make_released_keys.parse(make_released_keys.section_5_2(spec.read_text()))
        assert [[k, list(s)] for k, s in parsed] == RELEASED
    # without the spec the committed list must at least be well formed
    assert all(isinstance(k, str) and all(isinstance(d, int) and d > 0 for d in s) for k, s in RELEASED)


def test_released_streamvggt_keys_convert_onto_the_model(released_shapes):
    params, ignored = convert_state_dict(_as_structs(RELEASED), released_shapes, shapes_only=True)
    assert sorted(ignored) == sorted(k for k, _ in RELEASED if k.startswith(TRACK))
    assert len(ignored) == 394
    filled = flatten_params(params)
    target = flatten_params(released_shapes)
    assert set(filled) == set(target) and len(target) == 1403
    assert sum(math.prod(v.shape) for v in target.values()) == sum(
        math.prod(s) for k, s in RELEASED if not k.startswith(TRACK))


def test_released_stream3r_keys_convert_with_nothing_ignored(released_shapes):
    stream3r = [(k, s) for k, s in RELEASED if not k.startswith(TRACK)]
    params, ignored = convert_state_dict(_as_structs(stream3r), released_shapes, shapes_only=True)
    assert ignored == []
    assert set(flatten_params(params)) == set(flatten_params(released_shapes))


def test_released_list_with_a_bad_shape_and_a_missing_key_is_rejected(released_shapes):
    entries = [(k, [1, 1369, 1024] if k == "aggregator.patch_embed.pos_embed" else s) for k, s in RELEASED
               if k != "camera_head.pose_branch.fc2.bias"]
    with pytest.raises(ConversionError) as e:
        convert_state_dict(_as_structs(entries), released_shapes, shapes_only=True)
    msg = str(e.value)
    assert "aggregator.patch_embed.pos_embed" in msg and "(1, 1369, 1024)" in msg and "(1, 1370, 1024)" in msg
    assert "camera_head/pose_branch/fc2/bias" in msg and "missing" in msg


# -- strict rejections on real values -------------------------------------------------------------------------


def test_missing_key_is_named(tiny_state, tiny_shapes):
    state = dict(tiny_state)
    del state["camera_head.trunk.0.attn.qkv.weight"]
    with pytest.raises(ConversionError, match=r"missing.*camera_head/trunk_0/attn/qkv/kernel"):
        convert_state_dict(state, tiny_shapes)


def test_extra_unknown_key_is_named(tiny_state, tiny_shapes):
    state = {**tiny_state, "aggregator.extra_token": np.zeros(3, np.float32)}
    with pytest.raises(ConversionError, match=r"unknown.*aggregator\.extra_token"):
        convert_state_dict(state, tiny_shapes)


def test_key_of_a_block_the_config_lacks_is_named(tiny_state, tiny_shapes):
    state = {**tiny_state, "aggregator.frame_blocks.9.ls1.gamma": np.zeros(64, np.float32)}
    with pytest.raises(ConversionError, match=r"aggregator\.frame_blocks\.9\.ls1\.gamma.*no such model param"):
        convert_state_dict(state, tiny_shapes)


def test_wrong_shape_is_named(tiny_state, tiny_shapes):
    state = {**tiny_state, "point_head.projects.1.weight": np.zeros((32, 64, 1, 1), np.float32)}
    with pytest.raises(ConversionError, match=r"point_head\.projects\.1\.weight.*\(32, 64, 1, 1\).*\(1, 1, 128, 32\)"):
        convert_state_dict(state, tiny_shapes)


def test_non_floating_tensor_is_named(tiny_state, tiny_shapes):
    w = tiny_state["depth_head.norm.weight"]
    state = {**tiny_state, "depth_head.norm.weight": np.ones(w.shape, np.int64)}
    with pytest.raises(ConversionError, match=r"depth_head\.norm\.weight: dtype int64 is not floating"):
        convert_state_dict(state, tiny_shapes)


def test_track_head_keys_are_reported_as_ignored(tiny_state, tiny_shapes):
    state = {**tiny_state, "track_head.tracker.query_ref_token": np.zeros((1, 2, 388), np.float32)}
    _, ignored = convert_state_dict(state, tiny_shapes)
    assert ignored == ["track_head.tracker.query_ref_token"]


# -- reading files ----------------------------------------------------------------------------------------------


def _same_state(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k


def test_pth_with_a_python_object_is_refused(tmp_path):
    import torch

    path = tmp_path / "evil.pth"
    torch.save({"w": torch.zeros(3), "obj": Opaque()}, path)
    with pytest.raises(CheckpointReadError, match=r"evil\.pth.*weights_only=True"):
        read_state_dict(path)


@pytest.mark.parametrize("value, kind", [([1, 2, 3], "list"), (7, "int"), ({"x": 1}, "dict")])
def test_pth_with_a_non_tensor_entry_is_refused(tmp_path, value, kind):
    import torch

    path = tmp_path / "odd.pth"
    torch.save({"w": torch.zeros(3), "odd_entry": value}, path)
    with pytest.raises(CheckpointReadError, match=rf"'odd_entry' is a {kind}, not a tensor"):
        read_state_dict(path)


def test_pth_whose_top_level_is_not_a_dict_is_refused(tmp_path):
    import torch

    path = tmp_path / "list.pth"
    torch.save([torch.zeros(3)], path)
    with pytest.raises(CheckpointReadError, match="not a state dict"):
        read_state_dict(path)


def test_missing_and_garbage_files_are_refused(tmp_path):
    with pytest.raises(CheckpointReadError, match="not found"):
        read_state_dict(tmp_path / "absent.pth")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointReadError, match=r"bad\.safetensors"):
        read_state_dict(bad)
    bad_pth = tmp_path / "bad.pth"
    bad_pth.write_bytes(b"not a zip pickle")
    with pytest.raises(CheckpointReadError, match=r"bad\.pth"):
        read_state_dict(bad_pth)


@pytest.mark.parametrize("wrap", ["model", "state_dict", "module.", "net.", "net.module."])
def test_nested_and_prefixed_pth_are_accepted(tmp_path, tiny_state, wrap):
    import torch

    sd = _torch_state(tiny_state)
    obj = {wrap: sd, "epoch": 3} if not wrap.endswith(".") else {wrap + k: v for k, v in sd.items()}
    path = tmp_path / "wrapped.pth"
    torch.save(obj, path)
    _same_state(read_state_dict(path), tiny_state)


def test_plain_pth_equals_the_safetensors_fixture():
    """The two fixture formats hold the same key set; the .pth reads as float32 numpy."""
    pth = read_state_dict(SVGGT / "checkpoints.pth")
    assert sorted(pth) == sorted(read_state_dict(S3R / "model.safetensors"))
    assert all(v.dtype == np.float32 for v in pth.values())


def test_safetensors_round_trip(tmp_path, tiny_state):
    from safetensors.numpy import save_file

    path = tmp_path / "copy.safetensors"
    save_file({"net." + k: v for k, v in tiny_state.items()}, str(path))
    _same_state(read_state_dict(path), tiny_state)
    half = tmp_path / "half.safetensors"
    save_file({"a": np.array([0.5, -2.0, 3.25], np.float16)}, str(half))
    got = read_state_dict(half)["a"]
    assert got.dtype == np.float32 and np.array_equal(got, [0.5, -2.0, 3.25])


# -- the command line -------------------------------------------------------------------------------------------


def test_cli_rejection_exits_2_with_the_message_on_stderr(tmp_path, tiny_state):
    from safetensors.numpy import save_file

    state = dict(tiny_state)
    del state["aggregator.register_token"]
    src = tmp_path / "broken.safetensors"
    save_file(state, str(src))
    out = tmp_path / "out"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-m", "convert", str(src), str(out), "--config", str(S3R / "meta.json")],
                          cwd=REPO, capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "error:" in proc.stderr and "aggregator/register_token" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_cli_existing_out_is_refused_unless_force(tmp_path, capsys):
    src, meta = str(S3R / "model.safetensors"), str(S3R / "meta.json")
    out = tmp_path / "ckpt"
    assert convert_main([src, str(out), "--config", meta]) == 0
    mtime = (out / "stac_jax.json").stat().st_mtime_ns
    capsys.readouterr()
    assert convert_main([src, str(out), "--config", meta]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "stac_jax.json").stat().st_mtime_ns == mtime
    assert convert_main([src, str(out), "--config", meta, "--force"]) == 0
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("mine")
    assert convert_main([src, str(foreign), "--config", meta, "--force"]) == 2
    assert "not a stac-jax checkpoint" in capsys.readouterr().err
    assert (foreign / "keep.txt").read_text() == "mine"


# -- values -----------------------------------------------------------------------------------------------------


def _layout_checks(params, raw):
    """Hand-written torch → Flax layouts (architecture.md §5.2 'Layout conversions'), in the stored per-layer
    layout; a loaded model holds the blocks stacked along L (model/stacking.py), checked here too."""
    from stac_jax.model.stacking import is_stacked, unstack_layers

    if is_stacked(params):
        stacked = params["aggregator"]["layers"]
        np.testing.assert_array_equal(stacked["frame_blocks"]["attn"]["qkv"]["kernel"][2],
                                      raw["aggregator.frame_blocks.2.attn.qkv.weight"].T)
        np.testing.assert_array_equal(params["aggregator"]["patch_embed"]["blocks"]["mlp"]["fc1"]["bias"][1],
                                      raw["aggregator.patch_embed.blocks.1.mlp.fc1.bias"])
    p = unstack_layers(params)
    qkv = raw["aggregator.frame_blocks.0.attn.qkv.weight"]  # Linear (out, in)
    np.testing.assert_array_equal(p["aggregator"]["frame_blocks_0"]["attn"]["qkv"]["kernel"], qkv.T)
    fc2 = raw["camera_head.trunk.1.mlp.fc2.weight"]
    np.testing.assert_array_equal(p["camera_head"]["trunk_1"]["mlp"]["fc2"]["kernel"], fc2.T)
    proj = raw["aggregator.patch_embed.patch_embed.proj.weight"]  # Conv OIHW -> HWIO
    got = p["aggregator"]["patch_embed"]["patch_embed"]["proj"]["kernel"]
    assert got.shape == (14, 14, 3, proj.shape[0])
    for o, i, y, x in [(0, 0, 0, 0), (5, 2, 13, 1), (proj.shape[0] - 1, 1, 7, 12)]:
        assert got[y, x, i, o] == proj[o, i, y, x]
    rn = raw["depth_head.scratch.layer2_rn.weight"]
    np.testing.assert_array_equal(p["depth_head"]["scratch"]["layer2_rn"]["kernel"], rn.transpose(2, 3, 1, 0))
    ct = raw["point_head.resize_layers.0.weight"]  # ConvTranspose (in, out, kh, kw) -> (kh, kw, in, out)
    got = p["point_head"]["resize_layers_0"]["kernel"]
    assert got.shape == (ct.shape[2], ct.shape[3], ct.shape[0], ct.shape[1])
    for c, o, y, x in [(0, 0, 0, 0), (3, 1, 2, 3), (ct.shape[0] - 1, ct.shape[1] - 1, 1, 0)]:
        assert got[y, x, c, o] == ct[c, o, y, x]
    np.testing.assert_array_equal(p["aggregator"]["global_blocks_3"]["norm2"]["scale"],
                                  raw["aggregator.global_blocks.3.norm2.weight"])
    np.testing.assert_array_equal(p["aggregator"]["camera_token"], raw["aggregator.camera_token"])
    np.testing.assert_array_equal(p["camera_head"]["poseLN_modulation_1"]["bias"],
                                  raw["camera_head.poseLN_modulation.1.bias"])
    n_params = sum(int(np.size(x)) for x in jax.tree.leaves(params))
    assert n_params == sum(v.size for v in raw.values())


def test_stream3r_fixture_values_are_the_torch_tensors(s3r_model):
    from safetensors.numpy import load_file

    _layout_checks(jax.tree.map(np.asarray, s3r_model.params), load_file(str(S3R / "model.safetensors")))


def test_streamvggt_fixture_values_are_the_torch_tensors(svggt_model):
    import torch

    raw = {k: v.numpy() for k, v in torch.load(SVGGT / "checkpoints.pth", weights_only=True).items()}
    _layout_checks(jax.tree.map(np.asarray, svggt_model.params), raw)
