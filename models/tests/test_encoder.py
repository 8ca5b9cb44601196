"""The reconstruction term: the symmetries it forgives are the data's, the alignment finds them,
and a run with it trains, warms up its encoder alone, resumes exactly and exports the encoder."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mattransfer.encoder import Encoder, align_to, d4_maps, decode_w, latent_penalty, w_stats
from mattransfer.discriminator import DiscriminatorConfig
from mattransfer.procedural import sample
from mattransfer.procedural.maps import augment
from mattransfer.train import Run, Trainer, export_generator

from test_train import one_thread, params_equal, run_and_resume, tiny_config  # noqa: F401 (one_thread: autouse fixture)


def test_d4_maps_are_the_data_augmentations():
    m = sample("bricks", 16, np.random.default_rng(0), supersample=1)
    ours = [t[0].numpy() for t in d4_maps(torch.from_numpy(m)[None])]
    theirs = [augment(m, k, flip) for flip in (False, True) for k in range(4)]
    for a, b in zip(ours, theirs):
        np.testing.assert_array_equal(a, b)


def test_align_to_undoes_a_symmetry_and_a_shift():
    rng = np.random.default_rng(1)
    x = torch.from_numpy(np.stack([sample(f, 32, rng, supersample=1) for f in ("bricks", "tiles", "wood")]))
    moved = []
    for i, (k, flip, sy, sx) in enumerate([(1, False, 5, 9), (2, True, 0, 17), (0, True, 30, 1)]):
        m = torch.from_numpy(augment(x[i].numpy(), k, flip))
        moved.append(torch.roll(m, (sy, sx), dims=(1, 2)))
    pred = torch.stack(moved)
    aligned = align_to(x, pred)
    torch.testing.assert_close(aligned, pred)
    # The distance it leaves is the floor of every candidate's.
    noisy = pred + 0.3 * torch.randn_like(pred)
    assert (align_to(x, noisy) - noisy).abs().mean() < (x - noisy).abs().mean()


def test_encoder_codes_decode_with_the_family_statistics(tmp_path):
    e = Encoder(DiscriminatorConfig(resolution=16, channel_base=256, channel_max=32), style_dim=32)
    u = e(torch.randn(3, 9, 16, 16))
    assert u.shape == (3, 32)
    assert latent_penalty(torch.ones(2, 4)).item() == pytest.approx(0.5)
    g = Trainer(tiny_config(tmp_path, conditional=True)).g
    mean, std = w_stats(g, n_per_class=256)
    assert mean.shape == std.shape == (14, 32)
    # u = 0 decodes to the family's mean w, and codes drawn as N(0, I) spread like its samples.
    c = torch.tensor([0, 5])
    torch.testing.assert_close(decode_w(torch.zeros(2, 32), c, (mean, std)), mean[c])
    with torch.no_grad():
        w = g.mapping(torch.randn(4000, 32), torch.full((4000,), 5))
    # (256 z per class: the mean's standard error is std / 16, so 0.3 std is about 5 of them.)
    assert ((w.mean(0) - mean[5]).abs() < 0.3 * std[5]).all()
    assert ((w.std(0) / std[5] - 1).abs() < 0.2).all()


def test_reconstruction_warms_up_the_encoder_alone_then_trains_g(tmp_path):
    t = Trainer(tiny_config(tmp_path, recon_weight=1.0, recon_warmup_images=4))
    logs = t.step()
    assert {"recon_l1", "recon_latent"} <= set(logs) and np.isfinite(logs["recon_l1"])
    real, c = t.real_batch()

    def moves(module: torch.nn.Module) -> bool:
        before = [p.detach().clone() for p in module.parameters()]
        t._recon_step(real, c, {})
        return any(not torch.equal(a, b) for a, b in zip(before, module.parameters()))

    assert t.encoder_images == 2
    assert not moves(t.g)  # still warming up: G is frozen, E learns through it
    assert t.encoder_images == 4 and moves(t.encoder)
    assert moves(t.g)  # warm-up over: the term trains G too


def test_reconstruction_lowers_its_l1_on_one_batch(tmp_path):
    t = Trainer(tiny_config(tmp_path, recon_weight=1.0, lr=0.005))
    real, c = t.real_batch()
    first = []
    for _ in range(40):
        logs = {}
        t._recon_step(real, c, logs)
        first.append(logs["recon_l1"])
    assert np.mean(first[-5:]) < 0.8 * np.mean(first[:5])


def test_reconstruction_run_resumes_exactly_and_exports_the_encoder(tmp_path):
    a, b = run_and_resume(tiny_config(tmp_path, recon_weight=1.0))
    assert params_equal(a.trainer.encoder, b.trainer.encoder) and params_equal(a.trainer.g, b.trainer.g)
    b.save()
    meta = export_generator(b.dir, tmp_path / "export.pt")
    assert meta["reconstruction"]["encoder_images"] == 8
    c = Trainer(tiny_config(tmp_path / "c", recon_weight=1.0))
    c.init_generator_from(tmp_path / "export.pt")
    assert params_equal(c.encoder, b.trainer.encoder) and c.encoder_images == 8
    assert c.initialised_from["parts"] == ["g_ema", "g", "d", "encoder"]


def test_report_of_a_reconstruction_run_measures_every_family(tmp_path):
    import json

    from mattransfer import report

    cfg = tiny_config(tmp_path, conditional=True, recon_weight=1.0)
    Run(cfg).run(max_images=4)
    export_generator(cfg.path(), tmp_path / "export.pt")
    out = tmp_path / "rep"
    report.main(["--run", cfg.run_dir, "--checkpoint", str(tmp_path / "export.pt"), "--n", "8", "--curve-n", "8",
                 "--family-n", "4", "--out", str(out)])
    rc = json.loads((out / "report.json").read_text())["reconstruction"]
    assert len(rc["families"]) == 14 and all(0 < v < 2 for v in rc["families"].values())
    assert (out / "reconstructions.png").exists() and "Reconstruction" in (out / "report.md").read_text()


def test_reconstruction_only_phase_trains_e_and_g_and_leaves_d(tmp_path):
    t = Trainer(tiny_config(tmp_path, recon_weight=1.0, adversarial=False, recon_batch=4))
    d_before = {k: v.clone() for k, v in t.d.state_dict().items()}
    g_before = [p.detach().clone() for p in t.g.parameters()]
    logs = t.step()
    assert set(logs) == {"recon_l1", "recon_latent"} and t.images == 4 and t.step_count == 1
    assert all(torch.equal(d_before[k], v) for k, v in t.d.state_dict().items())
    assert any(not torch.equal(a, b) for a, b in zip(g_before, t.g.parameters()))
    assert t.training_meta()["adversarial"] is False
    with pytest.raises(ValueError, match="recon_weight"):
        Trainer(tiny_config(tmp_path, adversarial=False))
