"""GLO training of the synthesis network: the fixed set is redrawn the same, a run lowers its L1,
resumes exactly, stops at its step limit with a checkpoint, and exports a generator checkpoint
that the report's loader reads, with the codes."""
from __future__ import annotations

import torch

from mattransfer import glo
from mattransfer.report import load_generator
from mattransfer.train import Run, export_generator

from test_train import one_thread, params_equal, tiny_config  # noqa: F401 (one_thread: autouse fixture)


def tiny_glo(tmp_path, **kw) -> glo.GloConfig:
    ck = tmp_path / "g.pt"
    if not ck.exists():
        cfg = tiny_config(tmp_path, conditional=True)
        Run(cfg).run(max_images=4)
        export_generator(tmp_path / "run", ck)
    base = dict(name="tinyglo", init=str(ck), families=["bricks", "tiles"], per_family=4, batch=4,
                supersample=1, threads=1, sheet_every_steps=0, log_every_steps=5, run_dir=str(tmp_path / "glo"))
    base.update(kw)
    return glo.GloConfig(**base)


def test_the_set_is_the_same_each_time_and_labelled_by_class():
    classes = ["stone", "bricks", "tiles"]
    x1, c1 = glo.glo_set(["bricks", "tiles"], 3, 16, seed=7, supersample=1, classes=classes)
    x2, c2 = glo.glo_set(["bricks", "tiles"], 3, 16, seed=7, supersample=1, classes=classes)
    assert x1.shape == (6, 9, 16, 16) and torch.equal(x1, x2)
    assert c1.tolist() == [1, 1, 1, 2, 2, 2] and torch.equal(c1, c2)


def test_run_lowers_l1_resumes_exactly_and_exports(tmp_path):
    cfg = tiny_glo(tmp_path)
    r = glo.GloRun(cfg)
    every = torch.arange(r.fit.x.shape[0])
    start = r.fit.l1(every)
    r.run(max_steps=40)
    assert r.fit.l1(every) < 0.8 * start
    assert (r.dir / "checkpoint.pt").exists() and list((r.dir / "sheets").glob("step_*.png"))
    # Exact resume: 3 more steps from the checkpoint equal 3 more steps of the same run.
    for _ in range(3):
        r.one_step()
    b = glo.GloRun(cfg)
    assert b.resume_if_possible() and b.step_count == 40
    for _ in range(3):
        b.one_step()
    assert params_equal(r.fit.g, b.fit.g) and torch.equal(r.fit.codes, b.fit.codes)
    out = tmp_path / "glo.pt"
    meta = b.export(out)
    assert meta["glo"]["steps"] == 43 and meta["glo"]["tiles"] == 8
    g, training = load_generator(out)
    assert params_equal(g, b.fit.g) and training["glo"]["codes"] == "w"
    saved = torch.load(out, weights_only=False)
    assert saved["glo_codes"].shape == (8, 32) and saved["glo_classes"].tolist()[:4] == [0, 0, 0, 0]


def test_cli_trains_stops_and_exports(tmp_path):
    cfg = tiny_glo(tmp_path, codes="w_plus")
    path = tmp_path / "glo.json"
    import json
    from dataclasses import asdict

    path.write_text(json.dumps(asdict(cfg)))
    glo.main(["--config", str(path), "--max-steps", "3"])
    glo.main(["export", "--run", cfg.run_dir, "--out", str(tmp_path / "e.pt")])
    saved = torch.load(tmp_path / "e.pt", weights_only=False)
    assert saved["training"]["glo"]["steps"] == 3 and saved["glo_codes"].dim() == 3
