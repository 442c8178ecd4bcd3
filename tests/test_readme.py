"""The README's Python example runs as written, for each cache policy it names, with the bundled tiny model and
sample frames in place of `ckpt/stream3r` and `my_frames/`, and float32 in place of bfloat16 (bfloat16 steps
compile several times slower on the CPU; the compiled float32 steps are shared with tests/test_resume.py)."""
from __future__ import annotations

import contextlib
import io
import pathlib
import re

import pytest

from stac_jax.cli import DEMO_CHECKPOINT, DEMO_FRAMES

README = pathlib.Path(__file__).parent.parent / "README.md"


def _example() -> str:
    text = README.read_text()
    section = text[text.index("## Use from Python"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.parametrize("cache", [".stac()", ".full(max_frames=300)", ".window(size=5)"])
def test_readme_python_example_runs_for_every_policy(cache):
    code = _example()
    assert '"ckpt/stream3r"' in code and '"my_frames/"' in code and "CacheConfig.stac()" in code
    assert cache == ".stac()" or cache in code  # the alternatives the README's comment names
    code = code.replace('"ckpt/stream3r"', repr(DEMO_CHECKPOINT)).replace('"my_frames/"', repr(DEMO_FRAMES))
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
