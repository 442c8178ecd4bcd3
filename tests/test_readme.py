"""The README's first command runs as written on the bundled model and sample, and prints the error against the
sample's ground truth that the README quotes. The README's Python example runs as written, for each cache policy
it names, with the tiny random model and its frames in place of `ckpt/stream3r` and `my_frames/`, and float32 in
place of bfloat16 (bfloat16 steps compile several times slower on the CPU; the compiled float32 steps are shared
with tests/test_resume.py)."""
from __future__ import annotations

import contextlib
import io
import json
import pathlib
import re

import pytest

from stac_jax.cli import TINY_CHECKPOINT, TINY_FRAMES, main

README = pathlib.Path(__file__).parent.parent / "README.md"


def _first_command() -> list[str]:
    text = README.read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S).group(1)
    line = next(line for line in block.splitlines() if "stac-jax reconstruct" in line)
    return line.split("#")[0].split("&&")[-1].split()


def _quoted(pattern: str) -> float:
    """A number the README's explanation of the first command quotes (before its first section)."""
    intro = README.read_text().split("\n## ")[0]
    return float(re.search(pattern, intro).group(1))


def test_readme_first_command_reconstructs_the_sample_and_prints_the_quoted_error(tmp_path, capsys):
    cmd = _first_command()
    assert cmd[:2] == ["stac-jax", "reconstruct"] and "--checkpoint" not in cmd  # the defaults: the shipped demo
    args = cmd[2:]
    args[args.index("--out") + 1] = str(tmp_path / "demo")
    assert main(["reconstruct", *args, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    lines = printed.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("error against the ground truth ("))
    assert "sample_frames/ground_truth.npz, 16 frames" in lines[head]
    assert [line.split()[0] for line in lines[head + 1:head + 4]] == ["depth", "camera", "points"]
    err = json.loads((tmp_path / "demo" / "stats.json").read_text())["ground_truth"]
    d, c = err["depth"], err["camera"]
    assert f"AbsRel {d['abs_rel']:.3f}  delta<1.25 {d['delta_125']:.3f}" in lines[head + 1]
    ate = f"ATE {c['ate_m']:.3f} m = {c['ate_percent']:.1f}% of the {c['path_length_m']:.2f} m path"
    assert ate in lines[head + 2]
    # what the README says the command prints is what it prints (update the README when the model changes)
    assert _quoted(r"AbsRel (\d+\.\d+)") == pytest.approx(d["abs_rel"], abs=0.01)
    assert _quoted(r"δ<1\.25 (\d+\.\d+)") == pytest.approx(d["delta_125"], abs=0.01)
    assert _quoted(r"ATE (\d+(?:\.\d+)?)%") == pytest.approx(c["ate_percent"], abs=0.5)


def _example() -> str:
    text = README.read_text()
    section = text[text.index("## Use from Python"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.parametrize("cache", [".stac()", ".full(max_frames=300)", ".window(size=5)"])
def test_readme_python_example_runs_for_every_policy(cache):
    code = _example()
    assert '"ckpt/stream3r"' in code and '"my_frames/"' in code and "CacheConfig.stac()" in code
    assert cache == ".stac()" or cache in code  # the alternatives the README's comment names
    code = code.replace('"ckpt/stream3r"', repr(TINY_CHECKPOINT)).replace('"my_frames/"', repr(TINY_FRAMES))
    code = code.replace("CacheConfig.stac()", "CacheConfig" + cache, 1)
    assert 'dtype="bfloat16"' in code
    code = code.replace('dtype="bfloat16"', 'dtype="float32"')
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code, "README.md", "exec"), {})
    lines = [line for line in printed.getvalue().splitlines() if re.match(r"^\d+ \(", line)]
    assert [int(line.split()[0]) for line in lines] == list(range(8))  # one line per sample frame
    kv_bytes = int(printed.getvalue().rstrip().split()[-1])
    assert kv_bytes > 0
