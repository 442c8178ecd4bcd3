"""How fast is the biased-attention kernel against XLA and jax.nn.dot_product_attention?

    python bench/kernel_attention.py            # small shapes, any backend (CPU: interpret mode)
    python bench/kernel_attention.py --real     # STAC shapes: T = 4 x 1041, S = 9..13 x 1041, H=16, D=64, bf16
    python bench/kernel_attention.py --real --sweep   # also try a few block-size configs (GPU)

Implementations timed per key count S (median of --repeats runs after a warm-up, jitted):
  pallas            the kernel: out + lse + colsum (native on GPU, interpret mode elsewhere)
  pallas_no_colsum  the kernel's forward pass only: out + lse
  xla               stac_jax's XLA path: out + lse + colsum (query-chunked)
  dpa_xla           jax.nn.dot_product_attention(implementation="xla"): out only
  dpa_cudnn         jax.nn.dot_product_attention(implementation="cudnn"): out only (GPU)
  dpa_cudnn_nobias  the same without bias: a lower bound for any attention kernel (GPU)
TFLOP/s counts matmul FLOPs only: 4·B·H·T·S·D for out (+ 2·B·H·T·S·D for the colsum pass's
recomputed q·kᵀ). `ratio` is the row's time over the `pallas` time at the same S.
Prints a table and writes JSON to bench/out/.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from pallas_kernels import BlockSizes  # noqa: E402
from stac_jax.attention import AttentionImpl, biased_attention  # noqa: E402

TOKENS_PER_FRAME = 1041  # 518x392 input: 37x28 patches + 1 camera + 4 register tokens
SWEEP = [
    BlockSizes(64, 64, 64, 64),
    BlockSizes(128, 64, 64, 128),
    BlockSizes(128, 128, 64, 128, num_warps=8),
    BlockSizes(64, 128, 128, 64, num_stages=3),
]


@dataclasses.dataclass(frozen=True)
class Shape:
    b: int
    t: int
    s: int
    h: int
    d: int
    dtype: str


def make_inputs(shape: Shape, seed: int = 0):
    rng = np.random.default_rng(seed)
    dtype = jnp.dtype(shape.dtype)
    q = jnp.asarray(rng.standard_normal((shape.b, shape.t, shape.h, shape.d)), dtype)
    k = jnp.asarray(rng.standard_normal((shape.b, shape.s, shape.h, shape.d)), dtype)
    v = jnp.asarray(rng.standard_normal((shape.b, shape.s, shape.h, shape.d)), dtype)
    counts = rng.integers(1, 8, size=(shape.b, shape.h, shape.s))
    bias = np.log(counts).astype(np.float32)
    bias[:, :, -shape.s // 10:] = -np.inf  # empty cache slots at the end
    return q, k, v, jnp.asarray(bias)


def time_fn(fn, args, repeats: int) -> tuple[float, object]:
    result = jax.block_until_ready(fn(*args))  # compile + warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3, result


def implementations(on_gpu: bool, blocks: BlockSizes):
    kernel = AttentionImpl.PALLAS if on_gpu else AttentionImpl.PALLAS_INTERPRET

    def pallas(q, k, v, bias):
        return biased_attention(q, k, v, bias, impl=kernel, block_sizes=blocks)

    def pallas_no_colsum(q, k, v, bias):
        return biased_attention(q, k, v, bias, impl=kernel, block_sizes=blocks, return_colsum=False)[:2]

    def xla(q, k, v, bias):
        return biased_attention(q, k, v, bias, impl=AttentionImpl.XLA)

    def dpa(implementation, with_bias=True):
        def run(q, k, v, bias):
            dense = bias[:, :, None, :].astype(q.dtype) if with_bias else None  # [B, H, 1, S]
            return jax.nn.dot_product_attention(q, k, v, bias=dense, implementation=implementation)
        return run

    impls = {"pallas": (pallas, True), "pallas_no_colsum": (pallas_no_colsum, False),
             "xla": (xla, True), "dpa_xla": (dpa("xla"), False)}
    if on_gpu:
        impls["dpa_cudnn"] = (dpa("cudnn"), False)
        impls["dpa_cudnn_nobias"] = (dpa("cudnn", with_bias=False), False)  # speed-of-light reference
    return impls


def matmul_flops(shape: Shape, with_colsum: bool) -> float:
    per_dot = 2.0 * shape.b * shape.h * shape.t * shape.s * shape.d
    return per_dot * (3 if with_colsum else 2)


def bench_shape(shape: Shape, on_gpu: bool, blocks: BlockSizes, repeats: int) -> list[dict]:
    args = make_inputs(shape)
    rows, results = [], {}
    for name, (fn, with_colsum) in implementations(on_gpu, blocks).items():
        row = dict(shape=dataclasses.asdict(shape), impl=name, with_colsum=with_colsum,
                   blocks=dataclasses.asdict(blocks) if name.startswith("pallas") else None)
        try:
            ms, result = time_fn(jax.jit(fn), args, repeats)
        except Exception as error:  # e.g. cuDNN refusing a bias layout: record it, keep going
            row.update(ms=None, tflops=None, error=f"{type(error).__name__}: {error}"[:300])
        else:
            results[name] = result
            row.update(ms=ms, tflops=matmul_flops(shape, with_colsum) / (ms * 1e-3) / 1e12)
        rows.append(row)
    base = next((r["ms"] for r in rows if r["impl"] == "pallas"), None)
    for row in rows:
        row["ratio"] = (row["ms"] / base) if (base and row["ms"]) else None
    if "pallas" in results and "xla" in results:  # agreement, so a fast wrong kernel shows up
        for i, name in enumerate(("out", "lse", "colsum")):
            a = np.asarray(results["pallas"][i], np.float32)
            b = np.asarray(results["xla"][i], np.float32)
            finite = np.isfinite(b)
            rows[0][f"max_abs_diff_{name}_vs_xla"] = float(np.max(np.abs(a[finite] - b[finite])))
    return rows


def print_table(rows: list[dict]) -> None:
    print(f"{'T':>6} {'S':>6} {'impl':<17} {'ms':>10} {'TFLOP/s':>9} {'ratio':>7}")
    for r in rows:
        sh = r["shape"]
        if r["ms"] is None:
            print(f"{sh['t']:>6} {sh['s']:>6} {r['impl']:<17} {'error':>10}  {r['error'][:60]}")
            continue
        print(f"{sh['t']:>6} {sh['s']:>6} {r['impl']:<17} {r['ms']:>10.3f} {r['tflops']:>9.3f} "
              f"{r['ratio']:>7.2f}")


def parse_blocks(text: str) -> BlockSizes:
    values = [int(x) for x in text.split(",")]
    if len(values) not in (4, 6):
        raise argparse.ArgumentTypeError("--blocks wants bq,bk,bq_colsum,bk_colsum[,num_warps,num_stages]")
    return BlockSizes(*values)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--real", action="store_true", help="STAC shapes (needs a GPU to be quick)")
    parser.add_argument("--frames", type=int, nargs="+", default=None,
                        help="cache sizes in frames (default: 9..13 with --real, 9 13 otherwise)")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--blocks", type=parse_blocks, default=BlockSizes())
    parser.add_argument("--sweep", action="store_true", help="also time the kernel with other blocks")
    parser.add_argument("--out", type=pathlib.Path, default=None)
    args = parser.parse_args(argv)

    on_gpu = jax.default_backend() == "gpu"
    if args.real:
        p, heads, dtype, frames = TOKENS_PER_FRAME, 16, "bfloat16", args.frames or [9, 10, 11, 12, 13]
        repeats = args.repeats or 20
    else:
        p, heads, dtype, frames = 37, 2, "bfloat16", args.frames or [9, 13]
        repeats = args.repeats or (20 if on_gpu else 2)
    if args.real and not on_gpu:
        print("warning: --real without a GPU runs the kernel in interpret mode; this is very slow")

    rows = []
    for f in frames:
        shape = Shape(b=1, t=4 * p, s=f * p, h=heads, d=64, dtype=dtype)
        rows += bench_shape(shape, on_gpu, args.blocks, repeats)
        if args.sweep:
            for blocks in SWEEP:
                sweep_rows = bench_shape(shape, on_gpu, blocks, repeats)
                rows += [dict(r, impl=f"{r['impl']}@sweep") for r in sweep_rows if r["impl"] == "pallas"]
    print_table(rows)

    device = jax.devices()[0]
    report = dict(
        backend=jax.default_backend(), device=getattr(device, "device_kind", str(device)),
        jax=jax.__version__, kernel_mode="native" if on_gpu else "interpret",
        real_shapes=args.real, repeats=repeats, rows=rows,
    )
    out = args.out or pathlib.Path(__file__).parent / "out" / (
        f"kernel_attention-{jax.default_backend()}-{'real' if args.real else 'small'}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
