"""Print a Server-Sent Events stream of a job as one readable line per event (stdlib only)."""
import json
import sys

event = None
for raw in sys.stdin:
    line = raw.rstrip("\n")
    if line.startswith("event:"):
        event = line[6:].strip()
    elif line.startswith("data:"):
        try:
            d = json.loads(line[5:])
        except ValueError:
            continue
        if event == "progress":
            losses = d.get("losses") or {}
            terms = " ".join(f"{k}={v:.4g}" for k, v in sorted(losses.items()))
            print(f"  {d.get('phase', '?'):<10} {d.get('iteration', 0):>4}/{d.get('total', 0):<4} {terms}", flush=True)
        elif event == "preview":
            print(f"  preview    {d.get('file', d)}", flush=True)
        else:
            print(f"{event}: {json.dumps(d)}", flush=True)
