"""Compile time of one streaming step at the released size, from abstract params (no weights needed).

    python bench/compile_step.py                                 # released config, STAC, 518x392, chunk 4
    python bench/compile_step.py --cache full --frames 300 --chunk 1
    PYTHONPATH=/path/to/other/checkout python bench/compile_step.py --tag before   # another tree, same script

Lowers `make_step(...)` with `jax.ShapeDtypeStruct`s for the params, the cache and the frames, and compiles it:
`jax.jit(step).lower(...).compile()`. Prints and saves (bench/out/compile_step-<tag>.json) the lowering and
compile times, the peak resident memory of the process (ru_maxrss) and the size of the lowered program. Nothing
is run and no weights are allocated. Works on trees from before the layer scan (their param_shapes has no
`stacked` argument) so the two can be compared with one script.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import resource
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(ROOT))

OUT = ROOT / "bench" / "out"


def abstract_params(cfg):
    from stac_jax.checkpoint import param_shapes

    try:
        return param_shapes(cfg, stacked=True)  # the model's layer-stacked layout
    except TypeError:  # a tree from before the layer scan: its model layout is the per-layer one
        return param_shapes(cfg)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", default="stac", help="stac, full or window:N")
    ap.add_argument("--frames", type=int, default=300, help="full cache capacity")
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--tiny", action="store_true", help="the tiny fixture config instead of the released one")
    ap.add_argument("--tag", default="", help="name of this measurement (e.g. before / after)")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import stac_jax
    from stac_jax.config import CacheConfig, CameraCacheMode, ModelConfig
    from stac_jax.step import StreamShape, make_policy, make_step

    cfg = ModelConfig.tiny() if args.tiny else ModelConfig.released()
    dtype = jnp.dtype(args.dtype)
    cache_cfg = CacheConfig.parse(args.cache, max_frames=args.frames)
    mode = CameraCacheMode.PER_ITERATION
    policy = make_policy(cfg, cache_cfg, mode, dtype)
    shape = StreamShape(1, args.chunk, args.height, args.width)
    step = make_step(cfg, policy, shape, dtype, mode)
    params = abstract_params(cfg)
    cache = jax.eval_shape(lambda: policy.init(shape))
    frames = jax.ShapeDtypeStruct((1, args.chunk, args.height, args.width, 3), jnp.float32)

    start = time.perf_counter()
    lowered = step.lower(params, cache, frames)
    lower_s = time.perf_counter() - start
    text_mb = len(lowered.as_text()) / 1e6
    start = time.perf_counter()
    lowered.compile()
    compile_s = time.perf_counter() - start
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    result = {"tag": args.tag, "cache": args.cache, "config": "tiny" if args.tiny else "released",
              "height": args.height, "width": args.width, "chunk": args.chunk, "dtype": args.dtype,
              "tokens_per_frame": cfg.tokens_per_frame(args.height, args.width), "depth": cfg.depth,
              "lower_s": round(lower_s, 2), "compile_s": round(compile_s, 2), "lowered_mb": round(text_mb, 2),
              "peak_rss_gb": round(rss_gb, 2), "stac_jax": os.path.dirname(stac_jax.__file__),
              "jax": jax.__version__, "machine": platform.machine(), "cpus": os.cpu_count(),
              "load_average": os.getloadavg()}
    print(json.dumps(result, indent=1))
    OUT.mkdir(parents=True, exist_ok=True)
    name = f"compile_step-{args.tag or 'run'}.json"
    with open(OUT / name, "w") as f:
        json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
