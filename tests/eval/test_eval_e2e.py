"""`stac-jax eval` end to end (through `stac_jax.cli.main`) with the bundled tiny STream3R model on
a small synthetic 7-Scenes-layout sequence, for the `full`, `window:8` and `stac` cache policies."""
import json
import math

import pytest

from stac_jax.cli import TINY_CHECKPOINT, main
from stac_jax.eval.datasets import DatasetName
from stac_jax.eval.synthetic import write_dataset

NUM_FRAMES = 10  # > 1 + 8: the window policy evicts


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    write_dataset(DatasetName.SEVEN_SCENES, root / "7scenes", num_frames=NUM_FRAMES,
                  names=("chess/seq-03",), loops=0.5)
    return root


@pytest.mark.parametrize("cache", ["full", "window:8", "stac"])
def test_eval_cli_runs_end_to_end(root, cache, capsys):
    out = root / f"out_{cache.replace(':', '_')}"
    status = main(["eval", "--dataset", "7scenes", "--root", str(root / "7scenes"),
                   "--checkpoint", TINY_CHECKPOINT, "--cache", cache, "--stride", "1",
                   "--size", "70", "--window", "42", "--out", str(out), "--no-progress"])
    assert status == 0
    saved = json.loads((out / "metrics.json").read_text())
    seq = saved["per_sequence"][0]
    assert seq["frames"] == NUM_FRAMES and seq["sequence"] == "chess/seq-03"
    for key in ("acc", "comp", "nc", "acc_med", "comp_med", "nc_med"):
        assert math.isfinite(seq[key])
    assert 0.0 < seq["nc"] <= 1.0 and seq["acc"] >= 0.0
    assert seq["kv_bytes_total"] > 0 and seq["fps"] > 0
    label = {"full": "STream3R", "window:8": "STream3R-W8", "stac": "STream3R-STAC"}[cache]
    table = (out / "table.md").read_text()
    assert "7-Scenes (stride 1) Acc↓ mean" in table and f"| {label} |" in table
    assert f"| {label} |" in capsys.readouterr().out  # the table is printed too


def test_window_cache_holds_less_than_full(root):
    full = json.loads((root / "out_full" / "metrics.json").read_text())["summary"]
    window = json.loads((root / "out_window_8" / "metrics.json").read_text())["summary"]
    # 10 frames in the full cache versus frame 0 + 8 in the window
    assert window["kv_bytes_total"] == pytest.approx(full["kv_bytes_total"] * 9 / NUM_FRAMES)


def test_missing_dataset_is_a_clear_cli_error(tmp_path, capsys):
    status = main(["eval", "--dataset", "nrgbd", "--root", str(tmp_path / "nothing"),
                   "--checkpoint", TINY_CHECKPOINT, "--cache", "full", "--out", str(tmp_path / "o"),
                   "--no-progress"])
    assert status == 2
    assert "nothing" in capsys.readouterr().err
