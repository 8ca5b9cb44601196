"""The layout-diversity measure and term: a material is at distance 0 from its own moved copies,
the data's families have a positive table, a generator that draws one layout for every z is short
by all of it, and a run with the term trains, logs it, records it and resumes exactly."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mattransfer.diversity import diversity_shortfall, family_diversity, pair_distance
from mattransfer.procedural import ProceduralStream, sample
from mattransfer.procedural.maps import augment
from mattransfer.train import Trainer

from test_train import one_thread, params_equal, run_and_resume, tiny_config  # noqa: F401 (one_thread: autouse fixture)


def test_pair_distance_forgives_symmetries_and_shifts_only():
    rng = np.random.default_rng(3)
    a = torch.from_numpy(np.stack([sample(f, 32, rng, supersample=1) for f in ("bricks", "tiles")]))
    moved = torch.stack([torch.roll(torch.from_numpy(augment(a[0].numpy(), 3, True)), (7, 20), (1, 2)),
                         torch.roll(torch.from_numpy(augment(a[1].numpy(), 1, False)), (0, 11), (1, 2))])
    d_same = pair_distance(a, moved)
    assert d_same.shape == (2, 3)
    assert d_same.max().item() < 1e-6
    other = torch.from_numpy(np.stack([sample(f, 32, rng, supersample=1) for f in ("bricks", "tiles")]))
    d = pair_distance(a, other)
    assert (d > 0.01).all()
    torch.testing.assert_close(d, pair_distance(other, a))  # symmetric


def test_one_layout_for_every_z_is_short_by_all_of_the_data_diversity():
    table = family_diversity(ProceduralStream(5, 16, ["bricks", "tiles", "marble"], supersample=1), pairs=4)
    assert table.shape == (3, 3) and (table > 0).all()
    x = torch.randn(4, 9, 16, 16, requires_grad=True)
    c = torch.tensor([0, 1, 2, 0])
    assert diversity_shortfall(pair_distance(x, x), c, table).item() == pytest.approx(1.0)
    # Nearly one layout (a generator's collapsed pairs differ a little): the hinge is active and
    # its gradient pushes the pair apart.
    near = x.detach() + 1e-3 * torch.randn_like(x)
    short = diversity_shortfall(pair_distance(x, near), c, table)
    assert 0.8 < short.item() < 1.0  # (marble's normals are nearly flat: its table is tiny there)
    short.backward()
    step = x.detach() - 10.0 * x.grad
    assert diversity_shortfall(pair_distance(step, near), c, table) < short
    assert diversity_shortfall(table[c] * 1.5, c, table).item() == 0.0  # as diverse as the data: no push
    assert diversity_shortfall(table[c] * 0.5, c, table).item() == pytest.approx(0.5)


def test_diversity_run_logs_records_and_resumes_exactly(tmp_path):
    cfg = tiny_config(tmp_path, conditional=True, diversity_weight=1.0, diversity_pairs=2, diversity_samples=2)
    a, b = run_and_resume(cfg, before=1)
    logs = a.trainer.last
    assert 0 < logs["diversity_shortfall"] <= 1 and logs["diversity_ratio"] > 0
    assert a.trainer.training_meta()["diversity"]["weight"] == 1.0
    assert params_equal(a.trainer.g, b.trainer.g)
    with pytest.raises(ValueError, match="conditional"):
        Trainer(tiny_config(tmp_path, diversity_weight=1.0))
