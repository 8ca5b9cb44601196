"""Benchmark helpers for `make bench` (deploy/bench.sh): the PyTorch eager reference of the
engine's step, a matmul peak, ORT profiles and the Markdown report.

    python -m mattransfer.evaluation.bench peak [--threads 2]
    python -m mattransfer.evaluation.bench torch --config configs/default.json --inputs DIR --step transfer
    python -m mattransfer.evaluation.bench profile --bundle DIR --graph NAME --inputs DIR
    python -m mattransfer.evaluation.bench report --results RESULTS.jsonl --out ../docs/benchmark.md

`torch` times the same step as the engine on the same numbers: `DIR` holds the inputs the Rust
bench (`benches/step.rs --dump DIR`) fed to ORT for one step. The reference step is what a
PyTorch user would run: the target projections (matmul + sort, no grad), `Method.transfer` or
`Method.projection` forward, backward through the latent (native `F.conv2d`, so autograd's own
conv backward; `mattransfer.bundle.ops.conv2d` is patched for this), and a `torch.optim.Adam` update.
"""
from __future__ import annotations

import os
import sys

# Thread counts must be fixed before numpy / torch load their BLAS.
_THREADS = "2"
for _i, _a in enumerate(sys.argv):
    if _a == "--threads" and _i + 1 < len(sys.argv):
        _THREADS = sys.argv[_i + 1]
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = _THREADS

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402


def peak_rss_kib() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB on Linux


def load_inputs(d: Path) -> tuple[dict, dict[str, np.ndarray]]:
    index = json.loads((d / "index.json").read_text())
    arrays = {}
    for t in index["inputs"]:
        dt = np.float32 if t["dtype"] == "float32" else np.int64
        arrays[t["name"]] = np.fromfile(d / t["file"], dtype="<f4" if dt == np.float32 else "<i8").reshape(t["shape"])
    return index, arrays


# -- matmul peak ----------------------------------------------------------------------------
def cmd_peak(args) -> dict:
    n = args.n
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    a @ b
    times = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    best = min(times)
    res = {"kind": "peak", "n": n, "threads": int(_THREADS), "times_s": times,
           "gflops_best": 2 * n ** 3 / best / 1e9, "gflops_median": 2 * n ** 3 / statistics.median(times) / 1e9}
    return res


# -- PyTorch eager reference ----------------------------------------------------------------
def cmd_torch(args) -> dict:
    import torch
    import torch.nn.functional as F

    torch.set_num_threads(int(_THREADS))
    from ..bundle import ops

    if not args.onnx_ops:
        # What a PyTorch user would write: native conv, circular pad and max pool, with autograd's
        # own backward kernels, instead of the exportable formulations.
        ops.conv2d = lambda x, w, b=None: F.conv2d(x, w, b)
        ops.circular_pad = lambda x, p: F.pad(x, (p, p, p, p), mode="circular") if p else x
        ops.maxpool2x2 = lambda x: F.max_pool2d(x, 2)
    from ..bundle.export import build_modules
    from ..bundle.graphs import LIGHT_INPUTS, GraphBuilder
    from ..bundle.model import STYLE_SLOTS, StyleInputs
    from ..bundle.render import Light

    config = json.loads(Path(args.config).read_text())
    g, vgg, _ = build_modules(config, None, None)
    builder = GraphBuilder(g, vgg, int(config["refine_resolution"]), [1])
    method = builder.method
    index, arr = load_inputs(Path(args.inputs))
    T = {k: torch.from_numpy(v.copy()) for k, v in arr.items()}
    lat_names = [t.name for t in builder.latent_inputs()]
    light = Light(*[T[t.name] for t in LIGHT_INPUTS])
    params = [T[n].clone().requires_grad_(True) for n in lat_names]
    opt = torch.optim.Adam(params, lr=args.lr, betas=(0.9, 0.999))
    nslots = len(STYLE_SLOTS)
    has_feats = all(f"tgt_feat_{k}" in T for k in range(nslots))

    def target_side():
        """The target projections of this step, sorted: dirs^T @ features[:, idx]."""
        if not has_feats:
            return [T[f"tgt_proj_{k}"] for k in range(nslots)]
        out = []
        with torch.no_grad():
            for k in range(nslots):
                f = T[f"tgt_feat_{k}"]
                idx = T[f"tgt_idx_{k}"]
                p = T[f"dirs_{k}"].t() @ f[:, idx]
                out.append(torch.sort(p, dim=-1).values.unsqueeze(0))
        return out

    def loss_fn():
        w, noises = params[0], params[1:]
        if args.step == "transfer":
            tgt = target_side()
            st = StyleInputs(dirs=[T[f"dirs_{k}"] for k in range(nslots)],
                             idx=[T[f"mat_idx_{k}"] for k in range(nslots)],
                             tgt=tgt, rule_w=[T[f"rule_weight_{k}"] for k in range(nslots)])
            return method.transfer(w, list(noises), light, T["content_target"], st, T["style_weight"],
                                   T["content_weight"], T["style_layer_weights"], "wasserstein")["loss"]
        targets = [T[t.name] for t in builder.projection_target_specs()]
        return method.projection(w, list(noises), T["target_maps"], targets, light, T["map_weights"],
                                 T["vgg_weight"], T["render_weight"])["loss"]

    def step():
        opt.zero_grad(set_to_none=True)
        loss = loss_fn()
        loss.backward()
        opt.step()
        return float(loss.detach())

    # The loss of the first step on the engine's inputs (before any update), vs the ORT one.
    with torch.no_grad():
        first_loss = float(loss_fn())
    from torch.utils.flop_counter import FlopCounterMode

    fc = FlopCounterMode(display=False)
    with fc:
        loss = loss_fn()
        loss.backward()
    flops = int(fc.get_total_flops())
    by_op = {str(k): int(v) for k, v in fc.get_flop_counts().get("Global", {}).items()}
    for p in params:
        p.grad = None
    for _ in range(args.warmup):
        step()
    times = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    torch_ops = None
    if args.torch_profile:
        # Where PyTorch spends the step, op by op (to set against the ORT profile).
        from torch.profiler import ProfilerActivity, profile
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(2):
                step()
        ka = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
        torch_ops = [{"op": e.key, "ms_per_step": e.self_cpu_time_total / 2 / 1000} for e in ka[:20]]
    return {"kind": "torch", "label": args.label, "step": args.step, "config": config["name"], "torch_ops": torch_ops,
            "resolution": g.cfg.resolution, "threads": int(_THREADS), "runs": args.runs, "warmup": args.warmup,
            "conv": "mattransfer.bundle.ops (ONNX formulation)" if args.onnx_ops else "F.conv2d",
            "times_s": times, "median_s": statistics.median(times), "min_s": min(times), "max_s": max(times),
            "first_loss": first_loss, "ort_loss": index.get("ort_loss"), "flops": flops, "flops_by_op": by_op,
            "peak_rss_kib": peak_rss_kib(), "torch": torch.__version__}


# -- ORT profile ----------------------------------------------------------------------------
def cmd_profile(args) -> dict:
    import onnxruntime as ort

    index, arr = load_inputs(Path(args.inputs))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(_THREADS)
    opts.enable_profiling = True
    opts.profile_file_prefix = str(Path(args.outdir) / f"ort_{Path(args.inputs).name}")
    sess = ort.InferenceSession(str(Path(args.bundle) / f"{args.graph}.onnx"), opts, providers=["CPUExecutionProvider"])
    names = {i.name for i in sess.get_inputs()}
    feeds = {k: v for k, v in arr.items() if k in names}
    sess.run(None, feeds)  # warm-up (profiled too, excluded below)
    t = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        sess.run(None, feeds)
        t.append(time.perf_counter() - t0)
    path = sess.end_profiling()
    events = json.loads(Path(path).read_text())
    runs = [e for e in events if e.get("name") == "model_run"]
    # Node events of the timed runs only (after the first model_run ended).
    start = runs[0]["ts"] + runs[0]["dur"] if runs else 0
    per_op: dict[str, float] = {}
    per_node: dict[str, tuple[str, float]] = {}
    for e in events:
        if e.get("cat") != "Node" or not e["name"].endswith("_kernel_time") or e["ts"] < start:
            continue
        op = e.get("args", {}).get("op_name", "?")
        per_op[op] = per_op.get(op, 0.0) + e["dur"]
        node = e["name"].removesuffix("_kernel_time")
        per_node[node] = (op, per_node.get(node, (op, 0.0))[1] + e["dur"])
    total = sum(per_op.values())
    top = sorted(per_op.items(), key=lambda kv: -kv[1])
    nodes = sorted(per_node.items(), key=lambda kv: -kv[1][1])[:12]
    return {"kind": "profile", "label": args.label, "graph": args.graph, "runs": args.runs,
            "median_s": statistics.median(t),
            "kernel_ms_per_run": total / 1e3 / args.runs,
            "ops": [{"op": k, "ms_per_run": v / 1e3 / args.runs, "share": v / total} for k, v in top],
            "nodes": [{"node": k, "op": o, "ms_per_run": v / 1e3 / args.runs} for k, (o, v) in nodes],
            "profile_file": str(path)}


# -- report ---------------------------------------------------------------------------------
def fmt_s(x: float) -> str:
    return f"{x * 1e3:.0f} ms" if x < 10 else f"{x:.1f} s"


def cmd_report(args) -> str:
    rows = [json.loads(l) for l in Path(args.results).read_text().splitlines() if l.strip()]
    peak = next((r for r in rows if r.get("kind") == "peak"), None)
    peak_gf = peak["gflops_best"] if peak else float("nan")
    meta = next((r for r in rows if r.get("kind") == "meta"), {})
    eng = {(r["label"]): r for r in rows if r.get("kind") == "engine"}
    tor = {(r["label"]): r for r in rows if r.get("kind") == "torch"}
    prof = [r for r in rows if r.get("kind") == "profile"]
    out = []
    out.append(f"Machine: {meta.get('cpu', '?')}, {meta.get('cores', '?')} cores; load average at start "
               f"{meta.get('load_start', '?')}, at end {meta.get('load_end', '?')}. "
               f"onnxruntime {meta.get('ort', '?')}, "
               f"torch {meta.get('torch', '?')}. Matmul peak (numpy sgemm {peak['n'] if peak else '?'}^3, "
               f"{peak['threads'] if peak else '?'} threads): **{peak_gf:.1f} GFLOP/s**.")
    out.append("")
    out.append("| step | resolution | engine median (min-max) | engine ORT run | engine style side "
               "| PyTorch eager median (min-max) | engine / PyTorch | step GFLOP | engine GFLOP/s (% of peak) "
               "| PyTorch GFLOP/s | peak RSS engine / PyTorch |")
    out.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for label, e in eng.items():
        t = tor.get(label)
        if e.get("workers", 1) != 1 or label.startswith(("opt:", "workers:", "ab:")):
            continue
        gfl = t["flops"] / 1e9 if t else float("nan")
        ratio = e["median_s"] / t["median_s"] if t else float("nan")
        tcell = f"{fmt_s(t['median_s'])} ({fmt_s(t['min_s'])}-{fmt_s(t['max_s'])})" if t else "-"
        out.append(
            f"| {e['step']} | {e['resolution']} ({e['bundle']}) | "
            f"{fmt_s(e['median_s'])} ({fmt_s(e['min_s'])}-{fmt_s(e['max_s'])}) | "
            f"{fmt_s(e['run_median_s'])} | {fmt_s(e['style_median_s'])} | {tcell} | **{ratio:.2f}x** | {gfl:.1f} | "
            f"{gfl / e['median_s']:.1f} ({100 * gfl / e['median_s'] / peak_gf:.0f}%) | "
            f"{(gfl / t['median_s']) if t else float('nan'):.1f} | "
            f"{e['peak_rss_kib'] / 1024:.0f} / {(t['peak_rss_kib'] / 1024) if t else float('nan'):.0f} MiB |")
    out.append("")
    n = next(iter(eng.values()))["runs"] if eng else 0
    out.append(f"Median and min-max over {n} steps after warm-up; the PyTorch step runs the same inputs "
               "(dumped by the Rust bench) with `torch.set_num_threads(2)`. FLOPs: `torch.utils.flop_counter` "
               "on the eager step (conv, conv "
               "backward, matmul). Engine step = style inputs (directions, resampling, target projections, sort) + ORT "
               "run + gradient gather + Adam; PyTorch step = target projections and sort + forward + backward + Adam.")
    losses = [(l, e.get("first_loss"), tor[l].get("ort_loss"), tor[l].get("first_loss"))
              for l, e in eng.items() if l in tor]
    if losses:
        out.append("")
        out.append("Same step check (loss of the dumped step): " + "; ".join(
            f"{l}: ORT {o:.5g}, PyTorch {p:.5g}" for l, _, o, p in losses if o is not None))
    opt = [e for l, e in eng.items() if l.startswith("opt:")]
    if opt:
        out.append("")
        out.append("### Engine settings (transfer step, default bundle)")
        out.append("")
        out.append("| setting | median (min-max) | ORT run | style side |")
        out.append("|---|---|---|---|")
        for e in opt:
            out.append(f"| {e['label'][4:]} | {fmt_s(e['median_s'])} ({fmt_s(e['min_s'])}-{fmt_s(e['max_s'])}) | "
                       f"{fmt_s(e['run_median_s'])} | {fmt_s(e['style_median_s'])} |")
    wk = [e for e in eng.values() if e.get("workers", 1) > 1 or e["label"].startswith("workers:")]
    if wk:
        out.append("")
        out.append("### Jobs per hour vs workers")
        out.append("")
        job = meta.get("job_iterations", {"projection": 150, "transfer": 200})
        out.append(f"A job = {job['projection']} projection + {job['transfer']} transfer steps (the default bundle's "
                   "defaults). Workers step concurrently, each with its own sessions and threads = cores / workers.")
        out.append("")
        out.append("| workers x threads | transfer step (per worker) | projection step (per worker) | jobs/hour "
                   "| peak RSS (process) |")
        out.append("|---|---|---|---|---|")
        by_w: dict[int, dict] = {}
        for e in wk:
            by_w.setdefault(e["workers"], {})[e["step"]] = e
        for w, d in sorted(by_w.items()):
            tr, pr = d.get("transfer_wasserstein_r1"), d.get("projection")
            if not (tr and pr):
                continue
            per_job = job["projection"] / pr["steps_per_s"] + job["transfer"] / tr["steps_per_s"]
            out.append(f"| {w} x {tr['threads']} | {fmt_s(tr['median_s'])} | {fmt_s(pr['median_s'])} | "
                       f"{3600 / per_job:.1f} | {max(tr['peak_rss_kib'], pr['peak_rss_kib']) / 1024:.0f} MiB |")
    if prof:
        out.append("")
        out.append("### ORT profile (kernel time per run by op type)")
        for p in prof:
            out.append("")
            out.append(f"`{p['label']}` ({p['graph']}): {p['kernel_ms_per_run']:.0f} ms of kernels per run "
                       f"(run median {fmt_s(p['median_s'])}).")
            out.append("")
            out.append("| op | ms / run | share |")
            out.append("|---|---|---|")
            for o in p["ops"][:10]:
                out.append(f"| {o['op']} | {o['ms_per_run']:.1f} | {100 * o['share']:.1f}% |")
    profiled = [t for t in tor.values() if t.get("torch_ops")]
    if profiled:
        out.append("")
        out.append("### PyTorch profile (self CPU time per step by op, torch.profiler over 2 steps)")
        for t in profiled:
            out.append("")
            out.append(f"`{t['label']}` (eager median {fmt_s(t['median_s'])}):")
            out.append("")
            out.append("| op | ms / step |")
            out.append("|---|---|")
            for o in t["torch_ops"][:12]:
                out.append(f"| {o['op']} | {o['ms_per_step']:.1f} |")
    text = "\n".join(out) + "\n"
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mattransfer.evaluation.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("peak")
    p.add_argument("--n", type=int, default=2048)
    p.add_argument("--runs", type=int, default=5)
    t = sub.add_parser("torch")
    t.add_argument("--config", required=True)
    t.add_argument("--inputs", required=True)
    t.add_argument("--step", choices=["transfer", "projection"], required=True)
    t.add_argument("--runs", type=int, default=10)
    t.add_argument("--warmup", type=int, default=2)
    t.add_argument("--lr", type=float, default=0.02)
    t.add_argument("--label", default="")
    t.add_argument("--onnx-ops", action="store_true", help="keep the exportable conv formulation (not native)")
    t.add_argument("--torch-profile", action="store_true", help="also profile two steps op by op (torch.profiler)")
    f = sub.add_parser("profile")
    f.add_argument("--bundle", required=True)
    f.add_argument("--graph", required=True)
    f.add_argument("--inputs", required=True)
    f.add_argument("--runs", type=int, default=3)
    f.add_argument("--outdir", default=".cache")
    f.add_argument("--label", default="")
    r = sub.add_parser("report")
    r.add_argument("--results", required=True)
    r.add_argument("--out")
    for s in (p, t, f, r):
        s.add_argument("--threads", default=_THREADS)
        s.add_argument("--json", help="append the result as one JSON line to this file")
    args = ap.parse_args(argv)
    if args.cmd == "report":
        text = cmd_report(args)
        if args.out:
            # Replace the generated part of the page; the hand-written text around it stays.
            begin, end = "<!-- bench:begin -->", "<!-- bench:end -->"
            path = Path(args.out)
            old = path.read_text() if path.exists() else f"# Benchmark\n\n{begin}\n{end}\n"
            if begin in old and end in old:
                head, rest = old.split(begin, 1)
                tail = rest.split(end, 1)[1]
                new = f"{head}{begin}\n{text}{end}{tail}"
            else:
                new = old.rstrip() + f"\n\n{begin}\n{text}{end}\n"
            path.write_text(new)
        print(text)
        return 0
    res = {"peak": cmd_peak, "torch": cmd_torch, "profile": cmd_profile}[args.cmd](args)
    line = json.dumps(res)
    if args.json:
        with open(args.json, "a") as fh:
            fh.write(line + "\n")
    print("BENCH_JSON " + line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
