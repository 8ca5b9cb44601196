"""The layout probe fits maps in W and W+: a map the generator drew itself is approached from the
family's mean w in W and in W+, and the CLI writes its table and sheet."""
from __future__ import annotations

import json

import torch

from mattransfer import layout_probe
from mattransfer.train import Run, Trainer, export_generator

from test_train import one_thread, tiny_config  # noqa: F401 (one_thread: autouse fixture)


def test_projection_approaches_a_map_the_generator_drew(tmp_path):
    g = Trainer(tiny_config(tmp_path, conditional=True)).g.eval()
    for p in g.parameters():
        p.requires_grad_(False)
    with torch.no_grad():
        w = g.mapping(3.0 * torch.randn(2, 32), torch.tensor([4, 4]))
        x = g.synthesize(w[:, None].expand(-1, g.n_latent, -1), [torch.zeros(2, *s[1:]) for s in g.noise_shapes])
    _, _, start = layout_probe.project(g, x, 4, plus=False, steps=0)
    _, _, fit_w = layout_probe.project(g, x, 4, plus=False, steps=60)
    _, _, fit_p = layout_probe.project(g, x, 4, plus=True, steps=60)
    assert fit_w < 0.7 * start
    assert fit_p < 0.7 * start


def test_cli_writes_table_and_sheet(tmp_path):
    cfg = tiny_config(tmp_path, conditional=True)
    Run(cfg).run(max_images=4)
    ck = tmp_path / "g.pt"
    export_generator(tmp_path / "run", ck)
    out = tmp_path / "probe"
    layout_probe.main(["--checkpoint", str(ck), "--families", "bricks", "tiles", "--n", "2", "--steps", "3",
                       "--threads", "1", "--out", str(out)])
    r = json.loads((out / "layout_probe.json").read_text())
    assert set(r["families"]) == {"bricks", "tiles"}
    assert all(v["w"] > 0 and v["w_plus"] > 0 for v in r["families"].values())
    assert (out / "layout_probe.png").exists()


def test_synthesis_fit_lowers_the_l1_and_leaves_the_generator_alone(tmp_path):
    cfg = tiny_config(tmp_path, conditional=True)
    g = Trainer(cfg).g
    before = {k: v.clone() for k, v in g.state_dict().items()}
    from mattransfer.procedural import ProceduralStream

    x = torch.from_numpy(ProceduralStream(0, 16, ["bricks"], supersample=1).next(4))
    fit, tgt, curve = layout_probe.fit_synthesis(g, x, 0, plus=True, steps=30, batch=4, log_every=30)
    assert fit.shape == tgt.shape == x.shape
    assert curve[-1][1] < 0.8 * curve[0][1]
    assert all(torch.equal(before[k], v) for k, v in g.state_dict().items())
    export = tmp_path / "g.pt"
    Run(cfg).run(max_images=4)
    export_generator(tmp_path / "run", export)
    layout_probe.main(["--checkpoint", str(export), "--families", "tiles", "--n", "2", "--train-synthesis", "2",
                       "--codes", "w", "--threads", "1", "--out", str(tmp_path / "fit")])
    r = json.loads((tmp_path / "fit" / "synthesis_fit.json").read_text())
    assert r["codes"] == "w" and r["families"]["tiles"]["l1"] > 0
