"""bench/quality_vs_memory.py end to end on a random micro model: 16-frame 28x28 held-out loops, a few policies,
a resumed run that adds policies without redoing the finished ones. Checks the output's structure and that the
numbers are finite and sane (not their values: the model is untrained)."""
from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "bench"))

import quality_vs_memory as qvm  # noqa: E402

from stac_jax.checkpoint import save  # noqa: E402
from stac_jax.config import ModelKind  # noqa: E402
from stac_jax.train.loop import init_params  # noqa: E402
from stac_jax.train.sizes import ModelSize, model_config  # noqa: E402

HW = 28
FRAMES = 16


@pytest.fixture(scope="module")
def micro_checkpoint(tmp_path_factory):
    cfg = model_config(ModelSize.MICRO, img_size=HW)
    path = tmp_path_factory.mktemp("qvm") / "micro"
    save(path, init_params(cfg, 0), cfg, ModelKind.STREAM3R)
    return str(path)


def _args(ckpt, tmp_path, policies, *extra):
    return ["--checkpoint", ckpt, "--frames", str(FRAMES), "--loops", "2", "--scenes", "1", "--height", str(HW),
            "--width", str(HW), "--policies", policies, "--out", str(tmp_path / "q.json"), "--png",
            str(tmp_path / "q.png"), "--revisit-frames", "4", "--recon-frame-stride", "2", "--recon-pixel-stride", "2",
            "--jit-cache", "", *extra]


def _finite(run):
    for key in ("acc", "acc_med", "comp", "comp_med", "nc", "ate", "rpe_trans", "rpe_rot", "abs_rel", "delta_125",
                "runtime_s", "fps", "kv_bytes_total_last", "kv_bytes_total_peak"):
        assert math.isfinite(run[key]), key
    assert run["acc"] >= 0 and run["comp"] >= 0 and 0 <= run["nc"] <= 1 and 0 <= run["delta_125"] <= 1
    assert len(run["per_frame"]["depth_abs_rel"]) == FRAMES and len(run["per_frame"]["position_error"]) == FRAMES
    assert np.all(np.isfinite(run["per_frame"]["depth_abs_rel"]))


def test_quality_bench_end_to_end(micro_checkpoint, tmp_path):
    first = qvm.main(_args(micro_checkpoint, tmp_path, "stac,full"))
    runs = first["runs"]
    assert set(runs) == {"stac", "full"}
    seed = str(qvm.synth.HELD_OUT_START)
    st, full = runs["stac"][seed], runs["full"][seed]
    for run in (st, full):
        _finite(run)
    assert st["chunk"] == 4 and full["chunk"] == 1
    kv_full = full["kv_bytes_total_per_frame"]
    assert all(b > a for a, b in zip(kv_full, kv_full[1:]))  # the full cache grows every frame
    assert kv_full[-1] == FRAMES * first["frame_kv_bytes"]
    # STAC: runtime fixed (frame 0 + 8 frames of budget), total = runtime + voxel entries
    assert st["kv_bytes_runtime_last"] == 9 * first["frame_kv_bytes"]
    assert st["kv_bytes_total_last"] == st["kv_bytes_runtime_last"] + st["voxel_bytes_last"]
    assert isinstance(st["revisit_tokens"], int) and 0 <= st["revisit_tokens"] <= st["retrieved_tokens"]
    assert len(st["revisit_per_step"]) == FRAMES // 4
    assert first["ratios"]["stac_total_kv_over_full_last"] == pytest.approx(
        st["kv_bytes_total_last"] / full["kv_bytes_total_last"])

    # resume: the finished runs are kept as they were, the new policies run (window_eq given the size of window8:
    # one compiled step for both; the size STAC's memory buys is still computed and reported)
    second = qvm.main(_args(micro_checkpoint, tmp_path, "stac,full,window8,window_eq", "--resume", "--window-eq", "8"))
    assert second["runs"]["stac"][seed]["runtime_s"] == st["runtime_s"]
    w8 = second["runs"]["window8"][seed]
    _finite(w8)
    kv_w8 = w8["kv_bytes_total_per_frame"]
    assert len(set(kv_w8[9:])) == 1 and kv_w8[-1] == 9 * second["frame_kv_bytes"]  # constant once full
    want_eq = max(1, round(st["kv_bytes_total_last"] / second["frame_kv_bytes"]) - 1)
    assert second["window_eq_size"] == want_eq >= 8  # STAC's total memory buys at least its runtime's 8 frames
    assert second["window_eq"]["size"] == 8 == second["runs"]["window_eq"][seed]["window"]
    assert second["window_eq"]["source"] == "--window-eq"
    assert second["runs"]["window_eq"][seed]["kv_bytes_total_per_frame"] == kv_w8
    saved = json.load(open(tmp_path / "q.json"))
    assert set(saved["runs"]) == {"stac", "full", "window8", "window_eq"}
    assert set(saved["summary"]) == set(saved["runs"])
    assert os.path.getsize(tmp_path / "q.png") > 0
    table = qvm.markdown(saved["summary"], dict(saved["config"], scenes=1, step_deg=saved["step_deg"]))
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    assert len(rows) == 1 + 4  # the header and one row per policy
    for label in ("| STAC |", "| full |", "| W8 |", "| W8 (eq. total) |"):
        assert label in table
    assert "**Revisits" in qvm.revisit_table(saved["summary"], saved["runs"])
    diag = saved["runs"]["stac"][seed]["diagnostics"]
    assert 0 <= diag["conf_pass_fraction"] <= 1 and diag["median_depth_model_units"] > 0
    assert diag["conf_quantiles"]["p10"] <= diag["conf_quantiles"]["p50"] <= diag["conf_quantiles"]["p99"]
    assert math.isfinite(saved["runs"]["stac"][seed]["depth_abs_rel_later_loops"])


def test_results_section_is_replaced_not_duplicated(tmp_path):
    md = tmp_path / "RESULTS.md"
    md.write_text("# Benchmark results\n\n## A\n\na\n\n## B\n\nb\n")
    qvm.write_results_md("first", str(md))
    qvm.write_results_md("second", str(md))
    text = md.read_text()
    assert text.count(qvm.SECTION) == 1 and "second" in text and "first" not in text
    assert "## A\n\na" in text and "## B\n\nb" in text
    md.write_text(f"# R\n\n{qvm.SECTION}\n\nold\n\n## Later\n\nkeep\n")
    qvm.write_results_md("new", str(md))
    assert md.read_text() == f"# R\n\n{qvm.SECTION}\n\nnew\n\n## Later\n\nkeep\n"
    # the section's ### subsections (earlier runs, written by hand) are kept
    md.write_text(f"# R\n\n{qvm.SECTION}\n\nold\n\n### Run 1\n\nkept\n\n## Later\n\nkeep\n")
    qvm.write_results_md("new", str(md))
    assert md.read_text() == f"# R\n\n{qvm.SECTION}\n\nnew\n\n### Run 1\n\nkept\n\n## Later\n\nkeep\n"


def test_bad_arguments_are_refused():
    with pytest.raises(SystemExit):
        qvm.parse_args(["--policies", "stac,lru"])
    with pytest.raises(SystemExit, match="multiples of 14"):
        qvm.parse_args(["--height", "100"])
    with pytest.raises(SystemExit):
        qvm.parse_args(["--stac-option", "conf_threshold"])
    with pytest.raises(SystemExit):
        qvm.parse_args(["--stac-option", "use_anchors=maybe"])
    args = qvm.parse_args(["--stac-option", "conf_threshold=1.5", "--stac-option", "use_spatial=false"])
    assert args.stac_option == {"conf_threshold": 1.5, "use_spatial": False}
    chunk1 = qvm.BY_NAME["stac_chunk1"].cache_config(10, None, 30, {"conf_threshold": 1.5, "chunk_size": 2})
    assert chunk1.stac_options.conf_threshold == 1.5 and chunk1.stac_options.chunk_size == 1  # the ablation wins
    with pytest.raises(ValueError, match="training split"):
        qvm.make_long_stream(5, 4, 28, 28, 1.0)


def test_long_stream_texture_changes_the_surfaces_only():
    from stac_jax.eval.synthetic.scene import TexturePattern
    periodic = qvm.make_long_stream(1_000_000, 3, 28, 28, 1.0, TexturePattern.PERIODIC)
    noise = qvm.make_long_stream(1_000_000, 3, 28, 28, 1.0, TexturePattern.NOISE)
    np.testing.assert_array_equal(periodic.c2w, noise.c2w)
    np.testing.assert_array_equal(periodic.depth, noise.depth)
    assert np.abs(periodic.frames.astype(int) - noise.frames.astype(int)).mean() > 5
    assert qvm.parse_args([]).texture == qvm.SAMPLE_PATTERN.value  # the sample's rooms by default


def test_scene_bootstrap_interval():
    # two scenes: a resample is (a, a), (a, b), (b, a) or (b, b) with chances 1/4, 1/2, 1/4, so the 5% and 95%
    # quantiles are the all-a and all-b ratios
    low, high = qvm.bootstrap_ratio_interval([1.0, 3.0], [1.0, 2.0])
    assert (low, high) == (pytest.approx(1.0), pytest.approx(1.5))
    # equal per-scene ratios: every resample gives that ratio
    assert qvm.bootstrap_ratio_interval([2.0, 4.0, 6.0], [1.0, 2.0, 3.0]) == (pytest.approx(2.0), pytest.approx(2.0))
    # the interval holds the ratio of means and narrows as the same spread is seen on more scenes
    rng = np.random.default_rng(3)
    den = rng.uniform(0.3, 0.5, 6)
    num = den * rng.uniform(0.9, 1.3, 6)
    few = qvm.bootstrap_ratio_interval(num, den)
    many = qvm.bootstrap_ratio_interval(np.tile(num, 8), np.tile(den, 8))
    assert few[0] < num.mean() / den.mean() < few[1]
    assert many[1] - many[0] < 0.6 * (few[1] - few[0])
    with pytest.raises(ValueError, match="paired"):
        qvm.bootstrap_ratio_interval([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="draws"):
        qvm.bootstrap_ratio_interval([1.0, 2.0], [1.0, 2.0], draws=0)
    runs = {name: {str(k): {"acc": a} for k, a in enumerate(accs)}
            for name, accs in (("stac", num), ("full", den))}
    summary = {name: {"acc": float(np.mean([r["acc"] for r in by.values()])), "kv_bytes_total_last": 1.0,
                      "voxel_bytes_last": 1.0} for name, by in runs.items()}
    out = qvm.ratios(summary, runs)
    assert out["stac_acc_over_full_90pct"] == list(few)
    assert "90% scene-bootstrap interval" in qvm.ratio_lines(out, {"frames": 6})
