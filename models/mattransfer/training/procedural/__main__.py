"""python -m mattransfer.training.procedural sheet|bench

sheet: one row per family (maps, renderings, 2x2 tiling) -> docs/procedural_sheet.png
bench: materials per second at the given resolutions, single thread.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from . import FAMILIES, sample, sample_batch
from .preview import COLUMNS, material_row, sheet


def cmd_sheet(args: argparse.Namespace) -> None:
    rng = np.random.default_rng(args.seed)
    rows = []
    for fam in FAMILIES:
        for k in range(args.per_family):
            rows.append((fam if k == 0 else "", material_row(sample(fam, args.res, rng))))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    sheet(rows, args.out, header=COLUMNS)
    print(f"wrote {args.out} ({len(rows)} materials, {args.res} px)")


def cmd_bench(args: argparse.Namespace) -> None:
    for res in args.res:
        rng = np.random.default_rng(0)
        sample_batch(rng, 4, res)  # warm-up
        t, c = time.perf_counter(), time.process_time()
        sample_batch(rng, args.n, res)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        # CPU time is what a shared machine does not distort; wall time is what training sees.
        print(f"{res:4d} px: {args.n / dc:6.1f} materials per CPU-second ({args.n / dt:6.1f}/s wall; "
              f"batch of {args.n}, all families, supersample 2, one thread)")
        for fam in FAMILIES:
            c = time.process_time()
            for _ in range(args.per):
                sample(fam, res, rng)
            print(f"    {fam:10s} {(time.process_time() - c) / args.per * 1000:7.1f} CPU-ms")


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m mattransfer.training.procedural")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("sheet")
    s.add_argument("--res", type=int, default=128)
    s.add_argument("--per-family", type=int, default=2)
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--out", default=str(Path(__file__).resolve().parents[4] / "docs" / "procedural_sheet.png"))
    b = sub.add_parser("bench")
    b.add_argument("--res", type=int, nargs="+", default=[64, 128])
    b.add_argument("--n", type=int, default=140)
    b.add_argument("--per", type=int, default=5)
    args = p.parse_args()
    import torch  # noqa: F401  (only to pin the thread count consistently with training)
    torch.set_num_threads(1)
    {"sheet": cmd_sheet, "bench": cmd_bench}[args.cmd](args)


if __name__ == "__main__":
    main()
