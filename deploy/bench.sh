#!/usr/bin/env bash
# make bench: the engine's optimisation steps (the jobs' own Step, benches/step/) against the
# PyTorch eager reference of the same steps on the same inputs, at the default bundle's
# resolution and at 512 px with the research topology; a matmul peak; ORT profiles; the
# engine settings; jobs/hour vs workers. Writes docs/benchmark.md (the generated part) and prints
# the tables. Environment: RUNS (10), WARMUP (2), QUICK=1 (skip the research 512 rows),
# SKIP_OPT=1 (skip the settings sweep), SKIP_WORKERS=1, BUNDLE (models/bundles/default),
# RUNS_512 (3) / WARMUP_512 (1) for the research rows (about a minute per step each),
# APPEND=1 (keep earlier results in models/.cache/bench/results.jsonl, e.g. research rows
# measured in a separate run with ONLY=research), ONLY=research|default (one section only).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PY:-$ROOT/.venv/bin/python}
RUNS=${RUNS:-10}
WARMUP=${WARMUP:-2}
BUNDLE=${BUNDLE:-models/bundles/default}
CACHE=models/.cache
RESEARCH=$CACHE/research512
OUT=$CACHE/bench
RESULTS=$OUT/results.jsonl
THREADS=${THREADS:-$(nproc)}
mkdir -p "$OUT"
[ "${APPEND:-0}" = 1 ] || : > "$RESULTS"
ONLY=${ONLY:-}
RUNS_512=${RUNS_512:-3}
WARMUP_512=${WARMUP_512:-1}

[ "$ONLY" = research ] || [ -f "$BUNDLE/manifest.json" ] || { echo "bench: $BUNDLE is not exported (make bundles)" >&2; exit 1; }

# Bench-only bundles (the two step graphs, random weights), exported once and cached: the
# research topology at 512 px, and the default topology at 256 px.
bench_bundle() { # config dir
  if [ -f "$2/manifest.json" ]; then
    # Fresh when it was exported from the graph code of this checkout (same source hash).
    (cd models && "$PY" -c 'import json,sys; from mattransfer.bundle.export import graph_source_sha256 as h
sys.exit(json.load(open(sys.argv[1]))["notes"].get("graph_source_sha256") != h())' "../$2/manifest.json") && return 0
    echo "bench: $2 was exported from other graph code; exporting it again"
  fi
  echo "bench: exporting the bench bundle $1 into $2 (minutes, once)"
  rm -rf "$2.tmp"
  (cd models && "$PY" -m mattransfer.bundle.export --config "$1" --out "../$2.tmp" \
      --only transfer_wasserstein_r1 projection --skip-verify)
  rm -rf "$2"
  mv "$2.tmp" "$2"
}
SCALE128=$CACHE/bench128
SCALE256=$CACHE/bench256
if [ "${QUICK:-0}" != 1 ]; then
  [ "$ONLY" = default ] || bench_bundle configs/research_bench.json "$RESEARCH"
  [ "$ONLY" = research ] || bench_bundle configs/bench128.json "$SCALE128"
  [ "$ONLY" = research ] || bench_bundle configs/bench256.json "$SCALE256"
fi

if [ -n "${STEP_EXE:-}" ]; then echo "$STEP_EXE" > "$OUT/step_exe"; else
echo "bench: building the step bench (release)"
cargo build --release --bench step --message-format=json 2>/dev/null \
  | "$PY" -c 'import sys,json
for l in sys.stdin:
    m=json.loads(l)
    if m.get("reason")=="compiler-artifact" and m.get("target",{}).get("name")=="step" and m.get("executable"): print(m["executable"])' \
  > "$OUT/step_exe"
fi
STEP=$(tail -1 "$OUT/step_exe")
[ -x "$STEP" ] || { echo "bench: could not build benches/step (cargo build --release --bench step)" >&2; exit 1; }

engine() { # label bundle step [extra args...]
  local label=$1 bundle=$2 step=$3; shift 3
  "$STEP" --bundle "$bundle" --step "$step" --runs "$RUNS" --warmup "$WARMUP" --threads "$THREADS" --label "$label" "$@" \
    | sed -n 's/^BENCH_JSON //p' | "$PY" -c 'import sys,json; d=json.loads(sys.stdin.read()); d["kind"]="engine"; print(json.dumps(d))' >> "$RESULTS"
  tail -1 "$RESULTS" | "$PY" -c 'import sys,json; d=json.loads(sys.stdin.read()); g=d.get; print("  engine  %-40s median %9.1f ms  (run %.1f, style %.1f)  rss %.0f MiB" % (g("label"), 1e3*g("median_s"), 1e3*g("run_median_s"), 1e3*g("style_median_s"), g("peak_rss_kib")/1024))'
}
torchref() { # label config inputs step [extra args...]
  local label=$1 cfg=$2 inputs=$3 step=$4; shift 4
  (cd models && "$PY" -m mattransfer.evaluation.bench torch --config "$cfg" --inputs "../$inputs" --step "$step" --runs "$RUNS" --warmup "$WARMUP" \
     --threads "$THREADS" --label "$label" --json "../$RESULTS" "$@" | sed -n 's/^BENCH_JSON //p' \
     | "$PY" -c 'import sys,json; d=json.loads(sys.stdin.read()); g=d.get; print("  pytorch %-40s median %9.1f ms  loss %.5g (ORT %.5g)  rss %.0f MiB" % (g("label"), 1e3*g("median_s"), g("first_loss"), g("ort_loss"), g("peak_rss_kib")/1024))')
}
profile() { # label bundle graph inputs [runs]
  (cd models && "$PY" -m mattransfer.evaluation.bench profile --bundle "../$2" --graph "$3" --inputs "../$4" --outdir "../$OUT" --runs "${5:-3}" \
     --threads "$THREADS" --label "$1" --json "../$RESULTS" >/dev/null)
}

LOAD0=$(cut -d' ' -f1 /proc/loadavg)
echo "bench: load average $LOAD0 (timings are noisy above ~1.2 on this machine)"
(cd models && "$PY" -m mattransfer.evaluation.bench peak --threads "$THREADS" --json "../$RESULTS" >/dev/null)

if [ "$ONLY" = research ]; then QUICK=0; fi
if [ "$ONLY" != default ] && [ "${QUICK:-0}" != 1 ]; then
  echo "bench: research topology at 512 px ($RESEARCH), $RUNS_512 runs after $WARMUP_512 warm-up"
  for s in transfer projection; do
    RUNS=$RUNS_512 WARMUP=$WARMUP_512 engine "research512:$s" "$RESEARCH" "$s" --dump "$OUT/in_research512_$s"
    RUNS=$RUNS_512 WARMUP=$WARMUP_512 torchref "research512:$s" configs/research_bench.json "$OUT/in_research512_$s" "$s"
  done
  profile "research512 transfer" "$RESEARCH" transfer_wasserstein_r1 "$OUT/in_research512_transfer" 1
fi
if [ "$ONLY" = research ]; then exit 0; fi

DEFCFG=$("$PY" -c 'import json,sys; m=json.load(open(sys.argv[1])); print(m["name"])' "$BUNDLE/manifest.json")
CFG=configs/$DEFCFG.json
[ -f "models/$CFG" ] || CFG=configs/default.json

echo "bench: default bundle ($BUNDLE)"
for s in transfer projection; do
  engine "default:$s" "$BUNDLE" "$s" --dump "$OUT/in_default_$s"
  torchref "default:$s" "$CFG" "$OUT/in_default_$s" "$s" --torch-profile
done

echo "bench: ORT profiles"
profile "default transfer" "$BUNDLE" transfer_wasserstein_r1 "$OUT/in_default_transfer"
profile "default projection" "$BUNDLE" projection "$OUT/in_default_projection"

if [ "${QUICK:-0}" != 1 ]; then
  echo "bench: default topology at 128 px, random init ($SCALE128)"
  for s in transfer projection; do
    engine "bench128:$s" "$SCALE128" "$s" --dump "$OUT/in_bench128_$s"
    torchref "bench128:$s" configs/bench128.json "$OUT/in_bench128_$s" "$s"
  done
  echo "bench: default topology at 256 px ($SCALE256)"
  for s in transfer projection; do
    engine "bench256:$s" "$SCALE256" "$s" --dump "$OUT/in_bench256_$s"
    torchref "bench256:$s" configs/bench256.json "$OUT/in_bench256_$s" "$s"
  done
fi

if [ "${SKIP_OPT:-0}" != 1 ]; then
  echo "bench: settings (default transfer step)"
  engine "opt:engine defaults" "$BUNDLE" transfer
  engine "opt:graph optimisation level 1 (basic)" "$BUNDLE" transfer --opt-level 1
  engine "opt:graph optimisation level 2 (extended)" "$BUNDLE" transfer --opt-level 2
  engine "opt:intra-op spinning off (MT_INTRA_SPINNING=false, for shared hosts)" "$BUNDLE" transfer --no-spin
  engine "opt:memory pattern off" "$BUNDLE" transfer --no-mem-pattern
  engine "opt:pipelined style inputs" "$BUNDLE" transfer --pipeline
  engine "opt:pipelined, spinning off" "$BUNDLE" transfer --pipeline --no-spin
fi

if [ "${SKIP_WORKERS:-0}" != 1 ]; then
  echo "bench: workers"
  for w in 1 2; do
    t=$(( THREADS / w )); [ "$t" -ge 1 ] || t=1
    for s in transfer projection; do
      engine "workers:$w:$s" "$BUNDLE" "$s" --workers "$w" --threads "$t"
    done
  done
fi

LOAD1=$(cut -d' ' -f1 /proc/loadavg)
"$PY" - "$RESULTS" "$LOAD0" "$LOAD1" "$BUNDLE/manifest.json" <<'PYEOF'
import json, sys, platform
import onnxruntime, torch
res, l0, l1, man = sys.argv[1:5]
m = json.load(open(man))
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
import os
meta = {"kind": "meta", "cpu": cpu, "cores": os.cpu_count(), "load_start": l0, "load_end": l1,
        "ort": onnxruntime.__version__, "torch": torch.__version__,
        "job_iterations": {"projection": m["defaults"]["projection"]["iterations"], "transfer": m["defaults"]["transfer"]["iterations"]}}
open(res, "a").write(json.dumps(meta) + "\n")
PYEOF
(cd models && "$PY" -m mattransfer.evaluation.bench report --results "../$RESULTS" --out ../docs/benchmark.md)
echo "bench: wrote docs/benchmark.md (raw results: $RESULTS)"
