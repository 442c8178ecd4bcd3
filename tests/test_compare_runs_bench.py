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


def write(path, policy, values, config=CONFIG, first_seed=7):
    """A result file whose `policy` has one scene per (acc, comp, abs_rel) triple, seeds 7, 8, ..."""
    runs = {policy: {str(first_seed + i): dict(acc=a, comp=c, abs_rel=d) for i, (a, c, d) in enumerate(values)}}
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


def test_pooled_files_equal_one_file_of_all_their_scenes_and_refuse_overlaps(tmp_path):
    base = [(1.0, 2.0, 0.2), (3.0, 2.0, 0.4), (2.0, 1.0, 0.3)]
    other = [(0.5, 1.0, 0.3), (4.5, 2.0, 0.3), (1.0, 3.0, 0.1)]
    whole = [write(tmp_path / f"{n}.json", p, v) for n, p, v in (("wa", "window8", base), ("wb", "stac", other))]
    first = [write(tmp_path / f"{n}1.json", p, v[:2]) for n, p, v in (("a", "window8", base), ("b", "stac", other))]
    second = [write(tmp_path / f"{n}2.json", p, v[2:], first_seed=9)
              for n, p, v in (("a", "window8", base), ("b", "stac", other))]
    (expected,) = cr.compare(cr.load_run(whole[0], "window8"), [cr.load_run(whole[1], "stac")])
    (pooled,) = cr.main([f"{first[0]}+{second[0]}:window8", f"{first[1]}+{second[1]}:stac",
                         "--out", str(tmp_path / "cmp.json")])
    for key in ("acc_ratio", "comp_ratio", "abs_rel_ratio", "acc_better_scenes", "acc_ratio_90pct", "scenes"):
        assert pooled[key] == expected[key], key
    assert pooled["acc_ratio"] == pytest.approx((6.0 / 3) / (6.0 / 3)) and len(pooled["scenes"]) == 3
    with pytest.raises(ValueError, match=r"scene seeds \['7', '8'\] are in more than one"):
        cr.load_run(f"{first[0]}+{first[0]}", "window8")
    named = write(tmp_path / "2700+loop16.json", "window8", base)  # a file with "+" in its name is one file
    assert cr.load_run(named, "window8")["scenes"] == cr.load_run(whole[0], "window8")["scenes"]
    longer = write(tmp_path / "c2.json", "window8", base[2:], {**CONFIG, "frames": 200}, first_seed=9)
    with pytest.raises(ValueError, match="different streams pooled"):
        cr.load_run(f"{first[0]}+{longer}", "window8")
