"""bench/heldout_quality.py on the shipped model, one short held-out sequence: the scoring runs and is finite."""
from __future__ import annotations

import os
import sys

import numpy as np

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
