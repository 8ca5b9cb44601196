"""The result measures, and one quality run through the service binary on the tiny bundle."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from skimage import color, filters

from mattransfer.evaluation import quality
from mattransfer.training.procedural import sample

from conftest import MODELS, TINY_BUNDLE

REPO = MODELS.parent


def write_case(folder: Path, res: int = 64, seed: int = 0) -> None:
    """A procedural tile material (tileable) and a photo of other bricks with a flash falloff."""
    folder.mkdir()
    m = (sample("tiles", res, np.random.default_rng(seed)) + 1) / 2
    save = lambda a, name: Image.fromarray((np.moveaxis(a, 0, -1) * 255).round().astype(np.uint8)).save(folder / name)  # noqa: E731
    save(m[0:3], "albedo.png")
    save(np.concatenate([m[3:5], np.ones_like(m[5:6])]), "normal.png")
    Image.fromarray((m[5] * 255).round().astype(np.uint8)).save(folder / "roughness.png")
    photo = (sample("bricks", 80, np.random.default_rng(seed + 1))[0:3] + 1) / 2
    yy, xx = np.mgrid[0:80, 0:80] / 80 - 0.5
    save(np.clip(photo * np.exp(-3 * (xx ** 2 + yy ** 2)) * 1.3, 0, 1), "target.jpg")


def test_texture_distance_is_zero_for_the_photo_and_grows_with_difference():
    rng = np.random.default_rng(0)
    photo = rng.random((3, 64, 64)).astype(np.float32)
    full = np.ones((64, 64), bool)
    assert quality.texture_distance(photo, photo, full, full) == 0.0
    near = np.clip(photo + 0.05 * rng.standard_normal(photo.shape), 0, 1)
    smooth = np.full_like(photo, photo.mean())
    assert 0 < quality.texture_distance(near, photo, full, full) < quality.texture_distance(smooth, photo, full, full)


def test_structure_and_seam_measures():
    rng = np.random.default_rng(1)
    maps = np.tanh(rng.standard_normal((9, 64, 64))).astype(np.float32) * 0.5
    # A layout: smooth random fields; their low pass is far above the residue of a grain.
    layout = np.stack([filters.gaussian(m, sigma=3, mode="wrap") for m in maps]).astype(np.float32) * 4
    assert quality.structure(layout, layout)["mean"] == pytest.approx(1.0)
    shuffled = layout[:, rng.permutation(64)][:, :, rng.permutation(64)]
    assert quality.structure(layout, shuffled)["mean"] < 0.5
    # Grain-only normals have no layout: their correlation is reported but not averaged, and
    # redrawn grain does not count against the result.
    def blades() -> np.ndarray:  # fine grain with less low-frequency energy than white noise
        noise = rng.standard_normal((2, 64, 64))
        return (noise - np.stack([filters.gaussian(n, sigma=2, mode="wrap") for n in noise])) * 0.5

    grain = layout.copy()
    grain[3:5] = blades()
    regrained = grain.copy()
    regrained[3:5] = blades()
    s = quality.structure(grain, regrained)
    assert s["no_layout"] == ["normal_x", "normal_y"] and abs(s["normal_x"]) < 0.5
    assert s["mean"] == pytest.approx(1.0)
    ramp = np.broadcast_to(np.linspace(-1, 1, 64, dtype=np.float32), (9, 64, 64)).copy()
    assert quality.maps_seam_z(ramp) > 3  # the ramp jumps from 1 back to -1 at the wrap
    assert abs(quality.maps_seam_z(maps)) < 3  # noise tiles
    assert quality.maps_seam_excess(ramp) > 10
    # Lines every 32 px, one on the border, too few repeats to judge by: seam z flags the wrap, the
    # excess does not.
    line = np.arange(64) % 32 == 0
    grid = np.broadcast_to(np.where(line[None, :] | line[:, None], 1.0, 0.2), (9, 64, 64)).astype(np.float32)
    assert quality.maps_seam_z(grid) > 3 and quality.maps_seam_excess(grid) <= 1.0


def test_seam_z_judges_a_grid_against_its_own_lines():
    rng = np.random.default_rng(4)
    n, period = 256, 25.6  # ten tiles across, a grout line on the border as in the tile sample

    def tiles(size: int) -> np.ndarray:
        y, x = np.mgrid[0:size, 0:size]
        grout = (y % period < 3) | (x % period < 3)  # a grout edge on the wrap
        return np.where(grout, 0.2, 0.8) + 0.05 * rng.standard_normal((size, size))

    grid = np.broadcast_to(tiles(n), (9, n, n)).copy()
    cols, rows = quality.boundary_steps(grid)
    assert quality.repeats(quality.local_max(cols)) == 10 and quality.repeats(quality.local_max(rows)) == 10
    plain = (cols[-1] - cols[:-1].mean()) / cols[:-1].std(ddof=1)
    assert plain > 3, plain  # among all boundaries a grout edge is an outlier, also on the border
    assert abs(quality.maps_seam_z(grid)) < 3, quality.maps_seam_z(grid)
    # Cut through the middle of a tile (8.5 tiles across): the wrap meets tile with grout.
    cut = grid[:, :218, :218]
    assert quality.maps_seam_z(cut) > 3, quality.maps_seam_z(cut)
    # The same grid under a brightness ramp: the wrap's grout edge jumps by the ramp's height too.
    ramped = grid + np.linspace(0, 0.3, n)[None, None, :]
    assert quality.maps_seam_z(ramped) > 3, quality.maps_seam_z(ramped)


def test_colour_match_moves_the_albedo_to_the_photos_lab_statistics():
    rng = np.random.default_rng(2)
    maps = np.tanh(rng.standard_normal((9, 32, 32))).astype(np.float32) * 0.3
    photo = np.clip(rng.normal([[[0.7]], [[0.5]], [[0.3]]], 0.05, (3, 32, 32)), 0, 1)
    full = np.ones((32, 32), bool)
    out = quality.colour_match(maps, [photo], [quality.Region(full, 0, full)])
    lab_out = color.rgb2lab(np.moveaxis((out[0:3] + 1) / 2, 0, -1)).reshape(-1, 3)
    lab_photo = color.rgb2lab(np.moveaxis(photo, 0, -1)).reshape(-1, 3)
    np.testing.assert_allclose(lab_out.mean(0), lab_photo.mean(0), atol=1.0)
    np.testing.assert_allclose(lab_out.std(0), lab_photo.std(0), rtol=0.15, atol=0.5)
    np.testing.assert_array_equal(out[3:], maps[3:])  # only the albedo


def service_binary() -> Path:
    for profile in ("debug", "release"):
        p = REPO / "target" / profile / "material-transfer"
        if p.exists():
            return p
    raise AssertionError("the service binary is not built: `make test` runs `cargo test` first (cargo build works too)")


@pytest.mark.skipif(not (TINY_BUNDLE / "manifest.json").exists(), reason="tiny bundle not exported")
def test_quality_run_through_the_service_on_the_tiny_bundle(tmp_path):
    write_case(tmp_path / "case")
    spec = {"transfer": {"iterations": 4}, "projection": {"iterations": 3}, "refine": {"iterations": 2},
            "prepare": {"tileable": True, "even_lighting": True, "match_colour": True}}
    os.environ.setdefault("MT_INTRA_THREADS", "1")
    pixel = json.dumps({**spec, "prior": "pixel"})
    code = quality.main(["--cases", str(tmp_path / "case"), "--out", str(tmp_path / "q"), "--bundle", str(TINY_BUNDLE),
                         "--binary", str(service_binary()), "--variant", f"pixel={pixel}",
                         "--variant", f"gan={json.dumps(spec)}"])
    assert code == 0
    r = json.loads((tmp_path / "q" / "quality.json").read_text())["cases"]["case"]
    for name in ("pixel", "gan"):
        s = r[name]
        assert s["resolution"] == 64
        assert all(np.isfinite(v) and v > 0 for v in s["texture"].values())
        assert s["texture"]["output"] != s["texture"]["input"]  # the job changed the maps
        assert -1 <= s["structure"]["mean"] <= 1 and np.isfinite(s["seam_z"]["output"])
        assert Image.open(tmp_path / "q" / f"case_{name}.png").size == (5 * 192, 2 * (192 + 16) + 16)  # cells >= 192 px
    assert "| case | pixel |" in (tmp_path / "q" / "quality.md").read_text()


def test_the_shared_draws_are_pinned():
    # The service's `material::quality` tests pin the same numbers.
    assert int(quality.draws(0, 1)[0]) == 0xE220A8397B1DCDAF
    np.testing.assert_allclose(quality.normals(5, 3), [-1.4718913, 0.44339889, 0.27837241], atol=1e-7)


@pytest.mark.skipif(not (TINY_BUNDLE / "manifest.json").exists(), reason="tiny bundle not exported")
def test_the_jobs_own_quality_section_gives_the_numbers_of_this_measure(tmp_path):
    """report.json's `quality` (computed by the service) against `score_case` on the job's files."""
    case = tmp_path / "case"
    write_case(case)
    photo = Image.open(case / "target.jpg").convert("RGB").resize((64, 64), Image.LANCZOS)
    (case / "target.jpg").unlink()
    photo.save(case / "target.png")  # at the maps' size: both measure the same pixels
    spec = {"transfer": {"iterations": 4}, "refine": {"iterations": 2}, "prior": "pixel", "seed": 3,
            "outputs": {"formats": ["png16"]}}
    out = tmp_path / "out"
    env = {**os.environ, "MT_INTRA_THREADS": "1"}
    subprocess.run([str(service_binary()), "run", "--bundle", str(TINY_BUNDLE), "--material", str(case),
                    "--spec", json.dumps(spec), "--out", str(out)], check=True, capture_output=True, env=env)
    rust = json.loads((out / "report.json").read_text())["quality"]
    py, _ = quality.score_case(case, out)
    assert (rust["resolution"], rust["texture_resolution"], rust["rules"]) == (64, 64, 1)
    # The same pixels give the same numbers; the output differs by its encoding only (the service
    # measures its maps before they are written as 16-bit files, this measure reads the files).
    assert rust["texture"]["input"] == pytest.approx(py["texture"]["input"], rel=1e-4)
    assert rust["texture"]["colour_match"] == pytest.approx(py["texture"]["colour match"], rel=1e-4)
    assert rust["texture"]["output"] == pytest.approx(py["texture"]["output"], rel=0.01)
    assert rust["structure"]["mean"] == pytest.approx(py["structure"]["mean"], abs=0.005)
    assert rust["structure"]["no_layout"] == py["structure"]["no_layout"]
    assert rust["seam_z"]["input"] == pytest.approx(py["seam_z"]["input"], abs=1e-3)
    assert rust["seam_excess"]["input"] == pytest.approx(py["seam_excess"]["input"], rel=1e-4)
    # A z-score of small boundary steps: the 16-bit encoding moves it most.
    assert rust["seam_z"]["output"] == pytest.approx(py["seam_z"]["output"], abs=0.15)
    assert rust["seam_excess"]["output"] == pytest.approx(py["seam_excess"]["output"], rel=0.01)


def test_detail_sees_the_inputs_band_above_the_working_resolution():
    from mattransfer.evaluation import quality_cases

    res, working = 128, 32
    base = np.clip(sample("tiles", res, np.random.default_rng(3)), -1, 1)
    grain = quality_cases.with_grain(base, np.random.default_rng(4), working=working)
    assert quality.detail(grain, grain, working) > 0.999
    plain = quality.bicubic_from_working(grain, working)
    assert abs(quality.detail(grain, plain, working)) < 0.2  # an enlargement holds none of the band
    # The grain lives above the working band: below it the maps are the base's.
    low = lambda a: a - quality.detail_band(a, working)  # noqa: E731
    assert np.abs(low(grain[5]) - low(base[5])).max() < 0.02
    # The grain is periodic: the wrap is no more unusual than the base's own (a grout line there).
    assert quality.maps_seam_excess(grain) < quality.maps_seam_excess(base) * 1.1
