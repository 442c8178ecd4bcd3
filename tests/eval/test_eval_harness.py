"""The eval harness end to end with an oracle stream (GT fed as the model's output): zero recon /
pose error, near-zero depth error, the JSON and Markdown it writes, and its command line."""
import argparse
import json
from types import SimpleNamespace

import numpy as np
import pytest

from stac_jax.eval.datasets import DatasetName, Task, list_sequences
from stac_jax.eval.geometry import invert_se3
from stac_jax.eval.harness import (CacheKind, CacheSpec, EvalConfig, PointSource,
                                   add_eval_subparser, config_from_args, prepare_sequence, run_eval)
from stac_jax.eval.resize import resize_nearest
from stac_jax.eval.synthetic import write_dataset
from stac_jax.eval.table import RunSummary, markdown_table, markdown_tables


def oracle(config, kv_step=1000):
    """A stand-in for `stac_jax.stream` that yields the GT of each sequence, in order."""
    task = config.resolved_task
    seqs = list_sequences(config.dataset, config.root, task=task, stride=config.resolved_stride,
                          names=config.sequences)
    prepared = [prepare_sequence(s, task, config.size, config.max_frames) for s in seqs]
    calls = []

    def stream_fn(frames, model, cache, chunk_size, dtype):
        assert model == "MODEL" and cache == ("CACHE", config.cache) and dtype == config.dtype
        prep = prepared[len(calls)]
        calls.append(prep.name)
        gt = prep.gt
        for i, frame in enumerate(frames):
            np.testing.assert_array_equal(frame, prep.frames[i] / np.float32(255))
            h, w = frame.shape[:2]
            if task is Task.DEPTH:
                depth = resize_nearest(gt.depth[i], (w, h))
                c2w_rel, k = np.eye(4), np.eye(3)
            else:
                c2w_rel = invert_se3(gt.c2w[0]) @ gt.c2w[i]
                depth = gt.depth[i] if task is Task.RECON else np.ones((h, w))
                k = gt.intrinsic[i] if task is Task.RECON else np.eye(3)
            w2c = invert_se3(c2w_rel)[:3]
            points = np.zeros((h, w, 3))
            if task is Task.RECON:
                inv = invert_se3(gt.c2w[0])
                points = gt.points[i] @ inv[:3, :3].T + inv[:3, 3]
            yield SimpleNamespace(index=i, depth=depth, extrinsic=w2c, intrinsic=k,
                                  world_points=points,
                                  stats={"kv_bytes": kv_step * (i + 1), "step_ms": 1.0})

    return stream_fn, calls


def cache_factory(spec, max_frames):
    return ("CACHE", spec)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("harness")
    write_dataset(DatasetName.SEVEN_SCENES, root / "7scenes", num_frames=3,
                  names=("chess/seq-03", "office/seq-02"), loops=0.2)
    write_dataset(DatasetName.TUM, root / "tum", num_frames=6, size=(128, 96), loops=0.5,
                  names=("freiburg3_sitting_xyz", "freiburg3_walking_rpy"))
    write_dataset(DatasetName.BONN, root / "bonn", num_frames=3, size=(128, 96), loops=0.2,
                  names=("balloon2",))
    return root


def test_recon_oracle_scores_perfectly_and_writes_outputs(data, tmp_path):
    config = EvalConfig(DatasetName.SEVEN_SCENES, data / "7scenes", CacheSpec.parse("window:8"),
                        stride=1, size=112, window=56, progress=False)
    stream_fn, calls = oracle(config)
    report = run_eval(config, "MODEL", tmp_path / "out", stream_fn, cache_factory)
    assert calls == ["chess/seq-03", "office/seq-02"]
    mean = report.summary.metrics
    assert mean["acc"] < 1e-6 and mean["comp"] < 1e-6 and mean["nc"] > 0.9999
    assert report.summary.kv_bytes_total == 3000.0  # peak of the per-frame stats
    assert report.summary.label == "W8" and report.summary.stride == 1  # no model kind: policy only
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert saved["config"]["cache"] == "window:8" and saved["config"]["task"] == "recon"
    assert [s["sequence"] for s in saved["per_sequence"]] == calls
    assert all(s["frames"] == 3 and s["fps"] > 0 for s in saved["per_sequence"])
    table = (tmp_path / "out" / "table.md").read_text()
    assert "7-Scenes (stride 1) Acc↓ mean" in table and "| W8 | 0.000 |" in table
    assert "| chess/seq-03 |" in table


def test_point_head_route_equals_depth_route(data):
    base = dict(stride=1, size=112, window=56, progress=False)
    config = EvalConfig(DatasetName.SEVEN_SCENES, data / "7scenes", CacheSpec.parse("full"),
                        points=PointSource.HEAD, sequences=("chess/seq-03",), **base)
    stream_fn, _ = oracle(config)
    report = run_eval(config, "MODEL", None, stream_fn, cache_factory)
    assert report.summary.metrics["acc"] < 1e-6


def test_pose_oracle_scores_zero(data, tmp_path):
    config = EvalConfig(DatasetName.TUM, data / "tum", CacheSpec.parse("stac"), size=112,
                        progress=False, label="STream3R-STAC")
    stream_fn, calls = oracle(config)
    report = run_eval(config, "MODEL", tmp_path / "pose", stream_fn, cache_factory)
    assert len(calls) == 2
    m = report.summary.metrics
    assert m["ate"] < 1e-6 and m["rpe_trans"] < 1e-6 and m["rpe_rot"] < 1e-4
    trajs = sorted((tmp_path / "pose" / "trajectories").iterdir())
    assert [t.name for t in trajs] == ["freiburg3_sitting_xyz.txt", "freiburg3_walking_rpy.txt"]
    assert "| STream3R-STAC | 0.000 | 0.000 | 0.000 | 0.01 MB |" in markdown_table([report.summary])


def test_depth_oracle_scores_near_zero(data):
    config = EvalConfig(DatasetName.BONN, data / "bonn", CacheSpec.parse("full"), size=112,
                        sequences=("balloon2",), progress=False)
    stream_fn, _ = oracle(config)
    report = run_eval(config, "MODEL", None, stream_fn, cache_factory)
    m = report.summary.metrics
    # GT downsampled to the model size and brought back with bicubic: only resampling error
    assert m["abs_rel"] < 0.05 and m["delta_125"] > 0.95
    assert report.per_sequence[0]["valid_pixels"] == m["valid_pixels"] == 3 * 96 * 128


def test_cache_spec_parsing():
    assert CacheSpec.parse("full") == CacheSpec(CacheKind.FULL)
    assert CacheSpec.parse("window:8") == CacheSpec(CacheKind.WINDOW, 8)
    assert str(CacheSpec.parse("window:26")) == "window:26" and CacheSpec.parse("stac").label == "STAC"
    for bad in ("window", "window:0", "window:x", "h2o", "", "stac:voxel=1", "stac:gamma=2", "stac:score_decay=x"):
        with pytest.raises(ValueError):
            CacheSpec.parse(bad)
    spec = CacheSpec.parse("stac:score_decay=per_frame,voxel_size=0.1")
    assert spec.label == "STAC(score_decay=per_frame,voxel_size=0.1)" and CacheSpec.parse(str(spec)) == spec
    options = spec.to_cache_config(10).stac_options
    assert options.score_decay.value == "per_frame" and options.voxel_size == 0.1
    assert CacheSpec.parse("stac").to_cache_config(10).stac_options.voxel_size == 0.05


def test_config_validation():
    with pytest.raises(ValueError, match="multiple of 14"):
        EvalConfig(DatasetName.TUM, "x", CacheSpec.parse("full"), size=100)
    with pytest.raises(TypeError, match="CacheSpec"):
        EvalConfig(DatasetName.TUM, "x", "full")


def test_command_line():
    parser = argparse.ArgumentParser(prog="stac-jax")
    sub = parser.add_subparsers(dest="command")
    add_eval_subparser(sub)
    args = parser.parse_args(["eval", "--dataset", "nrgbd", "--root", "data/neural_rgbd",
                              "--checkpoint", "ck", "--cache", "window:8", "--stride", "5",
                              "--out", "o", "--size", "140", "--no-progress"])
    config = config_from_args(args)
    assert config.dataset is DatasetName.NRGBD and config.cache == CacheSpec(CacheKind.WINDOW, 8)
    assert config.resolved_task is Task.RECON and config.resolved_stride == 5
    assert config.size == 140 and config.progress is False
    with pytest.raises(SystemExit):
        parser.parse_args(["eval", "--dataset", "nrgbd", "--root", "r", "--checkpoint", "c",
                           "--cache", "lru", "--out", "o"])


def test_tables_in_paper_layout():
    gb = float(1 << 30)
    runs = [
        RunSummary("STream3R", DatasetName.NRGBD, Task.RECON,
                   dict(acc=0.0531, acc_med=0.023, comp=0.013, comp_med=0.005, nc=0.703, nc_med=0.85),
                   19.75 * gb, 19.75 * gb, 2.52, 9, stride=5),
        RunSummary("STream3R-STAC", DatasetName.NRGBD, Task.RECON,
                   dict(acc=0.065, acc_med=0.026, comp=0.014, comp_med=0.004, nc=0.7, nc_med=0.847),
                   2.2 * gb, 0.86 * gb, 10.53, 9, stride=5),
        RunSummary("STream3R-STAC", DatasetName.SEVEN_SCENES, Task.RECON,
                   dict(acc=0.047, acc_med=0.013, comp=0.024, comp_med=0.006, nc=0.606, nc_med=0.666),
                   2.2 * gb, 0.86 * gb, 10.53, 18, stride=5),
        RunSummary("STream3R", DatasetName.BONN, Task.DEPTH, dict(abs_rel=0.0704, delta_125=0.952),
                   1 * gb, 1 * gb, 3.0, 5),
    ]
    text = markdown_tables(runs)
    header = [ln for ln in text.splitlines() if ln.startswith("| Method")]
    assert header[0].split(" | ")[1] == "NRGBD (stride 5) Acc↓ mean"  # NRGBD first, as in the paper
    assert "| STream3R | 0.053 | 0.023 | 0.013 | 0.005 | 0.703 | 0.850 | – | – | – | – | – | – " \
           "| 19.75 | 2.52 |" in text
    assert "| 2.20 (0.86) | 10.53 |" in text
    assert "| STream3R | 0.070 | 95.2 | 1.00 | 3.00 |" in text  # δ in percent
    assert RunSummary.from_json(runs[1].to_json()) == runs[1]
    with pytest.raises(ValueError, match="two runs"):
        markdown_table([runs[0], runs[0]])


def test_method_labels_follow_the_paper():
    from stac_jax.eval.harness import method_label

    model = SimpleNamespace(kind=SimpleNamespace(value="streamvggt"))
    assert method_label(model, CacheSpec.parse("full")) == "StreamVGGT"
    assert method_label(model, CacheSpec.parse("window:26")) == "StreamVGGT-W26"
    assert method_label(model, CacheSpec.parse("stac")) == "StreamVGGT-STAC"
    assert method_label("no kind", CacheSpec.parse("stac")) == "STAC"


def test_fps_leaves_the_compiling_chunk_out():
    import time

    from stac_jax.eval.harness import stream_sequence

    def slow_first(frames, model, cache, chunk_size, dtype):
        for i, f in enumerate(frames):
            if i == 0:
                time.sleep(0.3)  # "compilation"
            yield SimpleNamespace(depth=np.zeros(f.shape[:2]), extrinsic=np.eye(4)[:3],
                                  intrinsic=np.eye(3), world_points=None,
                                  stats={"kv_bytes_runtime": 5.0, "kv_bytes_total": 7.0 + i})

    frames = np.zeros((6, 4, 4, 3), np.uint8)
    out = stream_sequence(frames, None, None, slow_first, warmup=1)
    assert out.timed_frames == 5 and out.fps > 100 and out.fps_with_compile <= 6 / 0.3
    assert (out.kv_bytes_total, out.kv_bytes_runtime) == (12.0, 5.0)
    all_frames = stream_sequence(frames, None, None, slow_first, warmup=0)
    assert all_frames.timed_frames == 6 and all_frames.fps <= 6 / 0.3
    with pytest.raises(KeyError, match="kv_bytes"):
        stream_sequence(frames, None, None, lambda fr, m, **kw: (
            SimpleNamespace(depth=np.zeros((4, 4)), extrinsic=np.eye(4)[:3], intrinsic=np.eye(3),
                            stats={}) for _ in fr))
