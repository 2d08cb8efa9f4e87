"""The edges stage's own 16-bit PNG encoder: standard files, exact values, clear errors."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sharpsplat.edges.io import encode_png16, read_png16, write_png16


@pytest.mark.parametrize("shape", [(1, 1), (3, 7), (17, 5), (540, 960)])
def test_encode_png16_decodes_exactly_with_pillow(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    values = rng.integers(0, 65536, size=shape, dtype=np.uint16)
    values.flat[0] = 0
    values.flat[-1] = 65535
    values[: shape[0] // 2] = 0  # long zero runs, as in a masked edge map
    with Image.open(io.BytesIO(encode_png16(values))) as im:
        im.load()
        assert im.format == "PNG"
        assert im.size == (shape[1], shape[0])
        decoded = np.asarray(im).astype(np.uint16)
    np.testing.assert_array_equal(decoded, values)


def test_write_png16_round_trips_within_quantisation(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    values = rng.random((31, 45)).astype(np.float32)
    values[0, 0], values[0, 1] = 0.0, 1.0
    dst = tmp_path / "e.png"
    write_png16(dst, values)
    back = read_png16(dst)
    assert back.dtype == np.float32 and back.shape == values.shape
    assert np.abs(back - values).max() <= 0.5 / 65535 + 1e-7
    assert back[0, 0] == 0.0 and back[0, 1] == 1.0
    assert [p.name for p in tmp_path.iterdir()] == ["e.png"]  # no temporary left behind


@pytest.mark.parametrize(
    "bad",
    [np.zeros((4, 4), np.uint8), np.zeros((2, 2, 2), np.uint16), np.zeros((0, 3), np.uint16)],
)
def test_encode_png16_rejects_what_it_cannot_write(bad: np.ndarray) -> None:
    with pytest.raises(ValueError):
        encode_png16(bad)
