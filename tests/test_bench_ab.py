"""benchmarks/bench_ab.py's own logic (the timing itself is a benchmark, not a test)."""

from __future__ import annotations

import pytest

from tests.conftest import load_benchmark


@pytest.fixture(scope="module")
def ab():
    return load_benchmark("bench_ab")


def test_each_version_goes_first_as_often_as_second(ab):
    seq = [ab.order(i) for i in range(16)]
    assert "".join(seq[:8]) == "ABBAABBA"
    pairs = [seq[i : i + 2] for i in range(0, 16, 2)]
    assert pairs.count(["A", "B"]) == pairs.count(["B", "A"]) == 4


def test_scene_specs(ab):
    assert ab.parse_scene("100000@320x240:1-4") == (100000, 320, 240, 1.0, 4.0)
    with pytest.raises(SystemExit, match="not N@WxH:RMIN-RMAX"):
        ab.parse_scene("100000@320x240")


def test_a_folder_without_the_rasterizer_is_refused(ab, tmp_path):
    with pytest.raises(SystemExit, match="has no sharpsplat/render/csrc/rasterizer.cpp"):
        ab.load_against(tmp_path)


def test_a_folder_without_the_surfel_kernel_is_refused(ab, tmp_path):
    with pytest.raises(SystemExit, match="has no sharpsplat/render/csrc/surfel.cpp"):
        ab.load_against(tmp_path, "surfel")


def test_interleaving_calls_each_version_alike_and_compares_the_warm_up(ab):
    import torch

    calls = []

    def call(k):
        calls.append(k)
        return [torch.tensor([1.0 if k == "A" else 2.0])]

    med, same = ab.interleaved(call, reps=4)
    assert calls[:2] == ["A", "B"] and calls.count("A") == calls.count("B") == 5
    assert set(med) == {"A", "B"} and not same
    _, same = ab.interleaved(lambda k: [torch.ones(3)], reps=1)
    assert same
