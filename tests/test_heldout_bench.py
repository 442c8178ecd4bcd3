"""bench/heldout_quality.py on the shipped model, one short held-out sequence: the scoring runs and is finite."""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest

import stac_jax
from stac_jax.cli import DEMO_CHECKPOINT
from stac_jax.eval.synthetic.training import HELD_OUT_START

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "bench"))
import heldout_quality as hq  # noqa: E402


def test_heldout_bench_scores_held_out_seeds_only():
    assert hq.FIRST_SEED >= HELD_OUT_START
    model = stac_jax.load(DEMO_CHECKPOINT)
    rows = hq.evaluate(model, [hq.FIRST_SEED], frames=4, size=model.config.img_size)
    assert len(rows) == 1 and rows[0]["seed"] == hq.FIRST_SEED
    summary = hq.summarise(rows)
    for key in ("abs_rel", "delta_125", "ate_percent", "ate_no_motion_percent", "acc_m"):
        assert np.isfinite(summary[f"{key}_mean"]), key
    assert 0.0 < summary["abs_rel_mean"] < 1.0 and 0.0 <= summary["delta_125_mean"] <= 1.0


def test_heldout_bench_renders_the_texture_and_camera_steps_it_is_told(monkeypatch):
    from stac_jax.eval.synthetic.scene import TexturePattern
    asked = []

    def refuse(*args):  # record what evaluate asks for, then stop before any model runs
        asked.append(args)
        raise StopIteration

    monkeypatch.setattr(hq, "make_sequence", refuse)
    for pattern, step in ((TexturePattern.PERIODIC, 60.0), (TexturePattern.NOISE, 20.0)):
        try:
            hq.evaluate(None, [hq.FIRST_SEED], 3, 28, pattern, step)
        except StopIteration:
            pass
    assert [a[-2:] for a in asked] == [(60.0, TexturePattern.PERIODIC), (20.0, TexturePattern.NOISE)]
    # the sample's rooms and the full cache in chunks of 1 by default
    assert hq.evaluate.__defaults__ == (hq.SAMPLE_PATTERN, hq.SAMPLE_MAX_STEP_DEG, "full")


def test_heldout_bench_streams_with_the_cache_it_is_told(monkeypatch):
    from stac_jax.config import CachePolicy
    model = stac_jax.load(DEMO_CHECKPOINT)
    asked = []
    real_stream = stac_jax.stream

    def recording_stream(frames, model, cache, chunk_size):
        asked.append((cache.policy, chunk_size))
        return real_stream(frames, model, cache, chunk_size)

    monkeypatch.setattr(stac_jax, "stream", recording_stream)
    rows = {cache: hq.evaluate(model, [hq.FIRST_SEED], 4, model.config.img_size, cache=cache)[0]
            for cache in ("full", "stac")}
    assert asked == [(CachePolicy.FULL, 1), (CachePolicy.STAC, None)]  # STAC in its own (4-frame) chunks
    assert all(np.isfinite(rows[c]["abs_rel"]) for c in rows)
    assert rows["full"]["abs_rel"] != rows["stac"]["abs_rel"]  # one 4-frame chunk sees its own later frames
    with pytest.raises(ValueError, match="unknown cache spec 'bogus'"):
        hq.stream_setup("bogus", 4)


def test_heldout_bench_seeds_start_where_asked_and_refuse_training_seeds():
    assert hq.held_out_seeds(HELD_OUT_START + 5000, 3) == [HELD_OUT_START + 5000 + i for i in range(3)]
    with pytest.raises(ValueError, match="training seed"):
        hq.held_out_seeds(HELD_OUT_START - 1, 2)
    with pytest.raises(ValueError, match="sequences must be >= 1"):
        hq.held_out_seeds(HELD_OUT_START, 0)
    with pytest.raises(ValueError, match="last seed"):
        hq.held_out_seeds(hq.HELD_OUT_END - 1, 2)


def test_heldout_bench_training_seeds_are_training_seeds_only():
    from stac_jax.eval.synthetic.training import Split, split_of
    seeds = hq.training_seeds(5, 3)
    assert seeds == [5, 6, 7] and all(split_of(s) is Split.TRAIN for s in seeds)
    assert hq.training_seeds(HELD_OUT_START - 2, 2)[-1] == HELD_OUT_START - 1
    with pytest.raises(ValueError, match="last training seed"):
        hq.training_seeds(HELD_OUT_START - 2, 3)
    with pytest.raises(ValueError, match=">= 0"):
        hq.training_seeds(-1, 2)
    with pytest.raises(ValueError, match="sequences must be >= 1"):
        hq.training_seeds(0, 0)


def _heldout_file(tmp_path, base_rows, cand_rows):
    import json
    data = dict(results={"base": dict(sequences=base_rows), "cand": dict(sequences=cand_rows)})
    path = tmp_path / "heldout.json"
    path.write_text(json.dumps(data))
    return path, data


def _row(seed, rng):
    return dict(seed=seed, abs_rel=rng.uniform(0.1, 0.3), delta_125=rng.uniform(0.6, 0.9),
                ate_percent=rng.uniform(2, 9), rpe_rot_deg=rng.uniform(1, 15), acc_m=rng.uniform(0.2, 0.5))


def test_heldout_compare_is_the_paired_statistics_of_the_two_checkpoints_and_checks_the_rule(tmp_path):
    import heldout_compare as hc
    rng = np.random.default_rng(3)
    base = [_row(1000 + i, rng) for i in range(24)]
    cand = [dict(r, abs_rel=r["abs_rel"] * (1.02 if i % 3 else 0.9), ate_percent=r["ate_percent"] + 0.8 * (i % 2))
            for i, r in enumerate(base)]
    path, data = _heldout_file(tmp_path, base, cand)
    out = hc.main([str(path), "--out", str(tmp_path / "out.json")])
    b = np.array([r["abs_rel"] for r in base]); c = np.array([r["abs_rel"] for r in cand])
    assert out["abs_rel"]["ratio"] == pytest.approx(c.mean() / b.mean())
    assert out["abs_rel"]["better"] == 8  # every third sequence is 0.9x, the rest 1.02x
    lo, hi = out["abs_rel"]["ratio_90pct"]
    assert lo < out["abs_rel"]["ratio"] < hi
    assert out["ate_percent"]["difference"] == pytest.approx(0.4)  # +0.8 on half of them
    lo, hi = out["ate_percent"]["difference_90pct"]
    assert lo < 0.4 < hi and out["ate_percent"]["better"] == 0
    assert out["rpe_rot_deg"]["difference"] == pytest.approx(0.0) and out["delta_125"]["better"] == 0
    assert out["rule"]["met"] and (tmp_path / "out.json").exists()
    strict = hc.main([str(path), "--max-ate-points", "0.3", "--out", str(tmp_path / "strict.json")])
    assert (strict["rule"]["abs_rel_met"], strict["rule"]["ate_met"], strict["rule"]["met"]) == (True, False, False)
    swapped = hc.compare(data, "cand", "base")
    assert swapped["ate_percent"]["difference"] == pytest.approx(-0.4) and swapped["ate_percent"]["better"] == 12


def test_heldout_compare_refuses_unpaired_or_missing_checkpoints(tmp_path):
    import heldout_compare as hc
    rng = np.random.default_rng(4)
    base = [_row(1000 + i, rng) for i in range(4)]
    path, data = _heldout_file(tmp_path, base, [dict(r, seed=r["seed"] + 1) for r in base])
    with pytest.raises(ValueError, match="different sequences"):
        hc.compare(data, "base", "cand")
    with pytest.raises(ValueError, match="'other' is not in the file"):
        hc.compare(data, "base", "other")
    with pytest.raises(SystemExit):
        hc.main([str(tmp_path / "missing.json")])


def test_heldout_compare_refuses_a_missing_or_non_finite_metric(tmp_path):
    import heldout_compare as hc
    rng = np.random.default_rng(5)
    base = [_row(1000 + i, rng) for i in range(4)]
    nan_row = [dict(r, ate_percent=float("nan")) if i == 2 else r for i, r in enumerate(base)]
    _, data = _heldout_file(tmp_path, base, nan_row)
    with pytest.raises(ValueError, match="'cand', sequence 1002: ate_percent is nan, not a finite number"):
        hc.compare(data, "base", "cand")
    no_acc = [{k: v for k, v in r.items() if k != "acc_m"} for r in base]
    path, data = _heldout_file(tmp_path, no_acc, base)
    with pytest.raises(ValueError, match="'base', sequence 1000: acc_m is None"):
        hc.compare(data, "base", "cand")
    with pytest.raises(SystemExit):
        hc.main([str(path), "--out", str(tmp_path / "out.json")])
    assert not (tmp_path / "out.json").exists()  # a refused comparison writes nothing
