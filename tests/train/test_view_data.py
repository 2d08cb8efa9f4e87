"""Training views held as stored (uint8 photos, uint16 edge maps, bool masks): same floats."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from PIL import Image

from sharpsplat.train.loop import Trainer, _load_rgb
from sharpsplat.train.view_data import CompactViews

from .test_loop import build_edge_cache, small_config


def test_compact_views_convert_exactly():
    u8 = torch.randint(0, 256, (1, 3, 7, 9), dtype=torch.uint8)
    u16 = torch.randint(0, 65536, (1, 1, 7, 9), dtype=torch.int32).to(torch.uint16)
    b = torch.rand(1, 1, 7, 9) > 0.5
    cv = CompactViews([u8, u16, b, None], [255.0, 65535.0, 1.0, 1.0])
    # The same float32 values as converting with numpy at load time, bit for bit.
    want8 = torch.from_numpy(u8.numpy().astype(np.float32) / 255.0)
    want16 = torch.from_numpy(u16.numpy().astype(np.float32) / 65535.0)
    assert torch.equal(cv.get(0), want8) and torch.equal(cv.get(1), want16)
    assert torch.equal(cv.get(2), b.float()) and cv.get(3) is None
    assert cv.get(0).dtype == torch.float32 and cv.stored(0) is u8
    assert cv.nbytes == 3 * 63 + 2 * 63 + 63 and len(cv) == 4
    with pytest.raises(ValueError, match="scales"):
        CompactViews([u8], [])


def test_trainer_holds_integers_and_hands_out_the_old_floats(tiny_scene, tmp_path):
    # A loss mask on the first view, so all three kinds are held.
    v0 = tiny_scene.train[0]
    mpath = tmp_path / "loss_mask.png"
    m = np.zeros((v0.height, v0.width), np.uint8)
    m[:, : v0.width // 2] = 7  # any nonzero value counts
    Image.fromarray(m).save(mpath)
    train_views = [dataclasses.replace(v0, loss_mask_path=mpath), *tiny_scene.train[1:]]
    scene = dataclasses.replace(tiny_scene, train=train_views)
    cache = build_edge_cache(scene, tmp_path / "edges")
    cfg = small_config(tmp_path / "run", iterations=2, edges=str(cache))
    cfg.loss.lambda_edge = 0.05
    tr = Trainer(cfg, scene)

    from sharpsplat.edges.cache import EdgeCache

    c = EdgeCache.open(cache)
    (edge_term,) = tr.terms
    for i, v in enumerate(tr.views):
        assert tr.images.stored(i).dtype == torch.uint8
        assert torch.equal(tr.images.get(i), _load_rgb(v.image_path, v.width, v.height))
        assert edge_term.maps.stored(i).dtype == torch.uint16
        assert torch.equal(edge_term.maps.get(i), c.load(v.name)[None, None])
    assert tr.loss_masks.stored(0).dtype == torch.bool
    want = torch.zeros(1, 1, v0.height, v0.width)
    want[..., : v0.width // 2] = 1.0
    assert torch.equal(tr.loss_masks.get(0), want) and tr.loss_masks.get(1) is None
    n_pix = sum(v.width * v.height for v in tr.views)
    assert tr.images.nbytes == 3 * n_pix and edge_term.maps.nbytes == 2 * n_pix
    tr.run()  # and the loop trains from them
