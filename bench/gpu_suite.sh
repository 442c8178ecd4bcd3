#!/usr/bin/env bash
# The GPU checks of issue 12 in one run (< 8 minutes on one H100), results in one JSON file.
#
#   bash bench/gpu_suite.sh                       # on a machine whose JAX default backend is a GPU
#   bash bench/gpu_suite.sh --cpu-smoke           # the same parts at tiny sizes on the CPU (a dry run of the script)
#   bash bench/gpu_suite.sh --out FILE            # default: bench/out/gpu_suite.json (smoke: gpu_suite-cpu-smoke.json)
#
# Parts, each under its own time limit (GPU / smoke), each recorded with its exit status, seconds and log tail:
#   kernel_tests   pytest of the Pallas kernel and the attention dispatch, native on the GPU
#                  (smoke: only the XLA cases of tests/test_context_attention.py)
#   kernel_bench   bench/kernel_attention.py --real (H=16, D=64, bf16, T = 4 x 1041, S = 9..13 x 1041)
#                  (smoke: its small default shapes, 1 repeat)
#   stac_update    bench/stac_update.py --dtype bfloat16 --steps 6 at the released dims, if that script exists
#                  (smoke: --help only)
#   stream         bench/random_stream.py: 40 frames, STAC, chunk 4, 518x392, bf16, random released-size model:
#                  ms per frame and jax.devices()[0].memory_stats() (smoke: tiny model, 8 frames, 56x70, f32)
#   store_memory   tests/test_stac_memory.py on the GPU: the compiled STAC update's temporaries do not grow with
#                  the voxel store (float32, bfloat16, float16) (smoke: not run; the CPU CI runs it)
# A failing part does not stop the others; the script exits non-zero if any part failed.
set -u

MODE=gpu
OUT=""
while [ $# -gt 0 ]; do
  case "$1" in
    --cpu-smoke) MODE=cpu-smoke; shift ;;
    --out) OUT="${2:?--out needs a file name}"; shift 2 ;;
    -h|--help) sed -n '2,19p' "$0"; exit 0 ;;
    *) echo "gpu_suite.sh: unknown argument $1 (use --cpu-smoke, --out FILE)" >&2; exit 2 ;;
  esac
done

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT" || exit 2
PY="${PYTHON:-python}"
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
[ -n "$OUT" ] || OUT="bench/out/gpu_suite$([ "$MODE" = cpu-smoke ] && echo -cpu-smoke).json"
mkdir -p "$(dirname "$OUT")"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
START=$(date +%s)
BUDGET_S=470  # the whole suite, GPU mode: stays under 8 minutes

BACKEND="$("$PY" -c 'import jax; print(jax.default_backend())' 2>/dev/null)"
if [ "$MODE" = gpu ] && [ "$BACKEND" != gpu ]; then
  echo "gpu_suite.sh: JAX's default backend is '${BACKEND:-unavailable}', not a GPU; run with --cpu-smoke for a dry run" >&2
  exit 2
fi

# run_part NAME LIMIT_S COMMAND...: runs under the smaller of LIMIT_S and the suite's remaining budget
run_part() {
  local name="$1" limit="$2"; shift 2
  local left=$(( BUDGET_S - ($(date +%s) - START) ))
  [ "$MODE" = gpu ] && [ "$left" -lt "$limit" ] && limit="$left"
  if [ "$limit" -le 5 ]; then
    printf '{"rc": null, "seconds": 0, "skipped": "the suite ran out of its %s s budget"}' "$BUDGET_S" > "$WORK/$name.meta"
    echo "== $name: skipped (no time left)"; return
  fi
  echo "== $name (limit ${limit} s): $*"
  local t0=$(date +%s)
  timeout -k 10 "$limit" "$@" > "$WORK/$name.log" 2>&1
  local rc=$?
  local dt=$(( $(date +%s) - t0 ))
  printf '{"rc": %d, "seconds": %d, "limit_s": %d, "timed_out": %s}' "$rc" "$dt" "$limit" \
    "$([ $rc -eq 124 ] || [ $rc -eq 137 ] && echo true || echo false)" > "$WORK/$name.meta"
  tail -n 3 "$WORK/$name.log"
  echo "   -> rc $rc in ${dt} s"
}

if [ "$MODE" = gpu ]; then
  run_part kernel_tests 90 "$PY" -m pytest -q -x tests/test_biased_attention.py tests/test_attention_dispatch.py \
    tests/test_context_attention.py
  run_part kernel_bench 80 "$PY" bench/kernel_attention.py --real --out "$WORK/kernel_bench.json"
else
  run_part kernel_tests 120 "$PY" -m pytest -q -x tests/test_context_attention.py -k "xla or filled"
  run_part kernel_bench 300 "$PY" bench/kernel_attention.py --repeats 1 --frames 9 --out "$WORK/kernel_bench.json"
fi

if [ -f bench/stac_update.py ]; then
  if [ "$MODE" = gpu ]; then
    args=(--dtype bfloat16 --steps 6)
    "$PY" bench/stac_update.py --help 2>/dev/null | grep -q -- "--out" && args+=(--out "$WORK/stac_update.json")
    run_part stac_update 110 "$PY" bench/stac_update.py "${args[@]}"
  else
    run_part stac_update 60 "$PY" bench/stac_update.py --help
  fi
else
  echo "== stac_update: bench/stac_update.py is not in this tree (helper S's benchmark, issue 12); part skipped"
  printf '{"rc": null, "seconds": 0, "skipped": "bench/stac_update.py not found"}' > "$WORK/stac_update.meta"
  : > "$WORK/stac_update.log"
fi

if [ "$MODE" = gpu ]; then
  run_part stream 190 "$PY" bench/random_stream.py --frames 40 --height 392 --width 518 --chunk 4 --cache stac \
    --dtype bfloat16 --out "$WORK/stream.json"
  run_part store_memory 60 "$PY" -m pytest -q -x tests/test_stac_memory.py  # last: what the budget leaves
else
  run_part stream 300 "$PY" bench/random_stream.py --tiny --frames 8 --height 56 --width 70 --chunk 4 --cache stac \
    --dtype float32 --out "$WORK/stream.json"
fi

"$PY" - "$WORK" "$OUT" "$MODE" "$START" <<'EOF'
import json, os, pathlib, platform, sys, time

work, out, mode, start = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4])
try:
    import jax
    dev = jax.devices()[0]
    device = {"backend": jax.default_backend(), "kind": dev.device_kind, "name": str(dev), "jax": jax.__version__}
except Exception as e:  # the suite still writes what it has
    device = {"error": repr(e)}
parts = {}
for meta in sorted(work.glob("*.meta")):
    name = meta.stem
    part = json.loads(meta.read_text())
    log = work / f"{name}.log"
    part["log_tail"] = log.read_text(errors="replace").splitlines()[-15:] if log.exists() else []
    res = work / f"{name}.json"
    if res.exists():
        try:
            part["result"] = json.loads(res.read_text())
        except json.JSONDecodeError as e:
            part["result_error"] = f"unreadable {res.name}: {e}"
    parts[name] = part
summary = {"suite": "bench/gpu_suite.sh", "mode": mode, "device": device, "host": platform.node(),
           "total_s": int(time.time()) - start, "parts": parts,
           # a part skipped for want of time is not a pass; only a part whose script is absent may be skipped
           "ok": all(p.get("rc") == 0 or (p.get("rc") is None and "budget" not in p.get("skipped", ""))
                     for p in parts.values())}
tmp = out + ".tmp"
with open(tmp, "w") as f:
    json.dump(summary, f, indent=1)
os.replace(tmp, out)  # never a half-written file
print(f"wrote {out}: {summary['total_s']} s, ok={summary['ok']}")
sys.exit(0 if summary["ok"] else 1)
EOF
