#!/usr/bin/env bash
# The example job end to end, as a user would run it: start the server on the default bundle,
# submit examples/ with curl, stream progress, download the results into out/demo.
set -euo pipefail
cd "$(dirname "$0")/.."

BIN=${BIN:-target/release/material-transfer}
BUNDLE=${BUNDLE:-models/bundles/default}
OUT=${OUT:-out/demo}
EX=examples/material
PY=${PY:-python3}

mkdir -p "$OUT"
DATA=$(mktemp -d)
"$BIN" serve --bundle "$BUNDLE" --data-dir "$DATA" --bind 127.0.0.1:0 >"$DATA/stdout" 2>"$OUT/server.log" &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true; wait $SERVER 2>/dev/null || true; rm -rf "$DATA"' EXIT

for _ in $(seq 1 300); do
  grep -q '^listening on ' "$DATA/stdout" 2>/dev/null && break
  kill -0 $SERVER 2>/dev/null || { echo "server failed to start:"; cat "$OUT/server.log"; exit 1; }
  sleep 0.1
done
URL=$(sed -n 's/^listening on //p' "$DATA/stdout" | head -n1)
echo "server: $URL (bundle $BUNDLE, log $OUT/server.log)"
for _ in $(seq 1 300); do curl -fs "$URL/ready" >/dev/null && break; sleep 0.2; done
curl -fsS "$URL/ready"; echo

echo "submitting $EX with target $EX/target.png"
JOB=$(curl -fsS -X POST "$URL/jobs" \
  -F "spec=@examples/spec.json;type=application/json" \
  -F "albedo=@$EX/albedo.png" -F "normal=@$EX/normal.png" \
  -F "roughness=@$EX/roughness.png" -F "specular=@$EX/specular.png" \
  -F "target=@$EX/target.png")
ID=$(printf '%s' "$JOB" | $PY -c 'import json,sys; print(json.load(sys.stdin)["id"])')
echo "job $ID: streaming $URL/jobs/$ID/events"
START=$(date +%s)
curl -sN "$URL/jobs/$ID/events" | $PY -u deploy/sse_progress.py
STATE=$(curl -fsS "$URL/jobs/$ID" | $PY -c 'import json,sys; print(json.load(sys.stdin)["state"])')
echo "job $ID $STATE after $(( $(date +%s) - START )) s"
[ "$STATE" = succeeded ] || { curl -fsS "$URL/jobs/$ID"; echo; exit 1; }

curl -fsS "$URL/jobs/$ID/result.zip" -o "$OUT/result.zip"
$PY - "$OUT" <<'PYEOF'
import json, sys, zipfile, pathlib
out = pathlib.Path(sys.argv[1])
with zipfile.ZipFile(out / "result.zip") as z:
    z.extractall(out)
report = json.loads((out / "report.json").read_text())
for stage, s in report.get("stages", {}).items():
    first = s.get("first_losses", {}).get("loss")
    print(f"{stage:>10}: {s.get('iterations')} iterations, loss {first:.4g} -> best {s.get('best_loss'):.4g}, "
          f"{s.get('seconds_per_iteration', 0):.2f} s/iteration")
print(f"seam ratio of the output maps: {report['seam_ratio']['maps']:.3f} (1 = seamless)")
print(f"results in {out}/: " + " ".join(sorted(p.name for p in out.iterdir() if p.suffix in ('.png', '.exr', '.json'))))
PYEOF
