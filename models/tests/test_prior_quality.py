"""The quality script on a made-up case folder (the real samples are not in a fresh clone)."""
from __future__ import annotations

import json

import numpy as np
from PIL import Image

from mattransfer.bundle.export import build_modules
from mattransfer.evaluation.prior_quality import evaluate, load_case
from mattransfer.training.procedural import sample


def write_case(folder, res: int = 48) -> None:
    folder.mkdir()
    m = (sample("tiles", res, np.random.default_rng(0)) + 1) / 2
    img = lambda a: Image.fromarray((np.moveaxis(a, 0, -1) * 255).round().astype(np.uint8))  # noqa: E731
    img(m[0:3]).save(folder / "albedo.png")
    img(np.concatenate([m[3:5], np.ones_like(m[5:6])])).save(folder / "normal.png")
    Image.fromarray((m[5] * 255).round().astype(np.uint8)).save(folder / "roughness.png")
    img(m[0:3][::-1]).convert("RGB").resize((40, 56)).save(folder / "target.jpg")  # not square


def test_cases_load_with_defaults_and_the_report_is_written(tmp_path, tiny_config):
    write_case(tmp_path / "case")
    maps, target = load_case(tmp_path / "case", 32)
    assert maps.shape == (1, 9, 32, 32) and target.shape == (1, 3, 32, 32)
    assert maps.min() >= -1 and maps.max() <= 1
    assert abs(float(maps[:, 6:9].mean()) - (0.04 * 2 - 1)) < 1e-6  # missing specular: 0.04
    g, vgg, _ = build_modules(tiny_config, None, None)
    g0, _, _ = build_modules({**tiny_config, "seed": 5}, None, None)
    r = evaluate([tmp_path / "case"], g, g0, vgg, tmp_path / "out", proj_steps=4, transfer_steps=3, log=lambda *_: None)
    c = r["cases"]["case"]
    assert c["projection_trained"]["map_l1"] > 0 and c["projection_random_init"]["map_l1"] > 0
    for k in ("transfer_gan_trained", "transfer_gan_random_init", "transfer_pixel"):
        assert np.isfinite(c[k]["last"]["loss"])
    assert json.loads((tmp_path / "out" / "quality.json").read_text())["cases"]["case"]
    assert Image.open(tmp_path / "out" / "case.png").size == (6 * 64, 64 + 14)
    assert "| case |" in (tmp_path / "out" / "quality.md").read_text()
