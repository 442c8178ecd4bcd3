"""bench/compare_runs.py: paired ratios across quality_vs_memory result files, checked against numbers worked out
by hand, and its refusals (a missing policy, other scenes, other streams, an unreadable file)."""
from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "bench"))

import compare_runs as cr  # noqa: E402

CONFIG = dict(frames=300, loops=3.0, height=112, width=112, texture="noise", recon_frame_stride=2,
              recon_pixel_stride=4, checkpoint="any")


def write(path, policy, values, config=CONFIG):
    """A result file whose `policy` has one scene per (acc, comp, abs_rel) triple, seeds 7, 8, ..."""
    runs = {policy: {str(7 + i): dict(acc=a, comp=c, abs_rel=d) for i, (a, c, d) in enumerate(values)}}
    with open(path, "w") as f:
        json.dump(dict(config=config, runs=runs), f)
    return str(path)


def test_ratios_are_of_the_means_per_scene_and_paired(tmp_path):
    base = write(tmp_path / "a.json", "window8", [(1.0, 2.0, 0.2), (3.0, 2.0, 0.4)])
    other = write(tmp_path / "b.json", "stac", [(0.5, 1.0, 0.3), (4.5, 2.0, 0.3)])
    out = tmp_path / "cmp.json"
    rows = cr.main([f"{base}:window8", f"{other}:stac", "--out", str(out)])
    (row,) = rows
    assert row["acc"] == pytest.approx(2.5) and row["acc_ratio"] == pytest.approx(2.5 / 2.0)
    assert row["acc_per_scene_ratio"] == pytest.approx([0.5, 1.5]) and row["acc_better_scenes"] == 1
    assert row["comp_ratio"] == pytest.approx(1.5 / 2.0) and row["comp_better_scenes"] == 1
    assert row["abs_rel_ratio"] == pytest.approx(1.0) and row["abs_rel_better_scenes"] == 1
    lo, hi = row["acc_ratio_90pct"]
    # two scenes: resampled means are of (1, 0.5), (3, 4.5) or both: ratios 0.5, 1.5 or 1.25
    assert 0.5 - 1e-9 <= lo <= 1.25 <= hi <= 1.5 + 1e-9
    saved = json.loads(out.read_text())
    assert saved["baseline"]["acc"] == pytest.approx(2.0) and saved["compared"][0]["policy"] == "stac"


def test_a_run_equal_to_its_baseline_has_ratio_one(tmp_path):
    values = [(0.6, 0.3, 0.2), (0.4, 0.2, 0.1), (0.9, 0.5, 0.3)]
    a = write(tmp_path / "a.json", "stac", values)
    (row,) = cr.compare(cr.load_run(a, "stac"), [cr.load_run(a, "stac")])
    assert row["acc_ratio"] == 1.0 and row["acc_better_scenes"] == 0
    np.testing.assert_allclose(row["acc_ratio_90pct"], [1.0, 1.0])


def test_refuses_a_missing_policy_other_scenes_other_streams_and_unreadable_files(tmp_path):
    a = write(tmp_path / "a.json", "window8", [(1.0, 1.0, 0.1), (2.0, 1.0, 0.1)])
    with pytest.raises(ValueError, match="no runs of policy 'stac'"):
        cr.load_run(a, "stac")
    fewer = write(tmp_path / "b.json", "stac", [(1.0, 1.0, 0.1)])
    with pytest.raises(ValueError, match="different scenes"):
        cr.compare(cr.load_run(a, "window8"), [cr.load_run(fewer, "stac")])
    other_stream = write(tmp_path / "c.json", "stac", [(1.0, 1.0, 0.1), (2.0, 1.0, 0.1)], {**CONFIG, "frames": 200})
    with pytest.raises(ValueError, match="different streams"):
        cr.compare(cr.load_run(a, "window8"), [cr.load_run(other_stream, "stac")])
    nan = write(tmp_path / "d.json", "stac", [(1.0, 1.0, 0.1), (float("nan"), 1.0, 0.1)])
    with pytest.raises(ValueError, match="no finite acc"):
        cr.compare(cr.load_run(a, "window8"), [cr.load_run(nan, "stac")])
    zero = write(tmp_path / "e.json", "window8", [(0.0, 1.0, 0.1), (2.0, 1.0, 0.1)])
    with pytest.raises(ValueError, match="baseline's acc is 0.0"):
        cr.compare(cr.load_run(zero, "window8"), [cr.load_run(a, "window8")])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not a readable"):
        cr.load_run(str(bad), "stac")
    with pytest.raises(SystemExit):
        cr.main([f"{a}:window8"])  # nothing to compare with
