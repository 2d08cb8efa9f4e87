"""Exporters: .splat, .spz, .las, the dispatcher and `sharpsplat export`'s CLI module."""

from __future__ import annotations

import argparse
import gzip
import struct
from pathlib import Path

import numpy as np
import pytest

from sharpsplat.export import cli_export
from sharpsplat.export.dispatch import export_model
from sharpsplat.export.las import write_las
from sharpsplat.export.splat import read_splat, write_splat
from sharpsplat.export.spz import HEADER, SPZ_MAGIC, decode_spz, encode_spz, read_spz, write_spz
from sharpsplat.gaussians.ply import read_gaussian_ply, write_gaussian_ply
from sharpsplat.gaussians.sh import SH_C0

N = 301


def make_gaussians(n: int = N, k: int = 15, seed: int = 0, spread: float = 40.0) -> dict:
    """Random Gaussians inside every format's range (so tests see quantisation, not clipping)."""
    rng = np.random.default_rng(seed)
    return {
        "means": rng.uniform(-spread, spread, (n, 3)).astype(np.float32),
        "sh_dc": rng.uniform(-1.5, 1.5, (n, 1, 3)).astype(np.float32),
        "sh_rest": rng.uniform(-0.9, 0.9, (n, k, 3)).astype(np.float32),
        "opacity_logits": rng.uniform(-5, 5, n).astype(np.float32),
        "log_scales": rng.uniform(-8, 3, (n, 3)).astype(np.float32),
        "quats": rng.normal(0, 1, (n, 4)).astype(np.float32),
    }


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x.astype(np.float64)))


def unit(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@pytest.fixture
def gaussians() -> dict:
    return make_gaussians()


@pytest.fixture
def ply(tmp_path: Path, gaussians: dict) -> Path:
    path = tmp_path / "model.ply"
    write_gaussian_ply(path, **gaussians)
    return path


def no_temp_files(folder: Path) -> bool:
    return not list(folder.glob(".*.tmp"))


# --------------------------------------------------------------------------------------------
# .splat


def test_splat_size_and_round_trip(tmp_path: Path, ply: Path) -> None:
    g = read_gaussian_ply(ply)
    out = write_splat(g, tmp_path / "m.splat")
    assert out.stat().st_size == 32 * N
    assert no_temp_files(tmp_path)
    back = read_splat(out)
    # Records are reordered; match them up by position, which is stored exactly.
    order = np.lexsort(g["means"].T)
    order_back = np.lexsort(back["means"].T)
    assert np.array_equal(back["means"][order_back], g["means"][order])
    b = {k: v[order_back] for k, v in back.items()}
    o = {k: v[order] for k, v in g.items()}
    np.testing.assert_allclose(b["log_scales"], o["log_scales"], atol=1e-5)
    rgb = np.clip(0.5 + SH_C0 * o["sh_dc"].reshape(-1, 3), 0, 1)
    assert np.abs(b["rgba"][:, :3] / 255.0 - rgb).max() <= 0.5 / 255 + 1e-6
    assert np.abs(b["rgba"][:, 3] / 255.0 - sigmoid(o["opacity_logits"])).max() <= 0.5 / 255 + 1e-6
    assert (
        np.abs(sigmoid(b["opacity_logits"]) - sigmoid(o["opacity_logits"])).max() < 0.5 / 255 + 1e-6
    )
    # Quaternion bytes are q*128+128 rounded: 0.5/128 per component before renormalising.
    raw = np.frombuffer(out.read_bytes(), np.uint8).reshape(N, 32)[order_back, 28:32]
    stored = (raw.astype(np.float64) - 128) / 128
    assert np.abs(stored - unit(o["quats"])).max() <= 0.5 / 128 + 1e-6
    dots = np.abs((b["quats"] * unit(o["quats"])).sum(axis=1))
    assert dots.min() > 0.999


def test_splat_importance_order(tmp_path: Path, gaussians: dict) -> None:
    back = read_splat(write_splat(gaussians, tmp_path / "m.splat"))
    # Which input each record came from (positions are unique and stored exactly).
    index = {tuple(p): i for i, p in enumerate(gaussians["means"].tolist())}
    src = np.array([index[tuple(p)] for p in back["means"].tolist()])
    assert sorted(src) == list(range(N))
    score = np.exp(gaussians["log_scales"].astype(np.float64).sum(1)) * sigmoid(
        gaussians["opacity_logits"]
    )
    assert np.all(np.diff(score[src]) <= 0)

    # Three by hand: big transparent, small opaque, big opaque.
    hand = make_gaussians(3, 0)
    hand["log_scales"] = np.array([[0, 0, 0], [-3, -3, -3], [0, 0, 0]], np.float32)
    hand["opacity_logits"] = np.array([-4.0, 4.0, 4.0], np.float32)
    back = read_splat(write_splat(hand, tmp_path / "h.splat"))
    assert np.array_equal(back["means"], hand["means"][[2, 0, 1]])


def test_splat_one_record_by_hand(tmp_path: Path) -> None:
    g = {
        "means": np.array([[1.5, -2.0, 0.25]], np.float32),
        "sh_dc": np.array([[[0.0, 1.0, -10.0]]], np.float32),  # blue clips to 0
        "opacity_logits": np.array([0.0], np.float32),
        "log_scales": np.log(np.array([[0.5, 2.0, 4.0]], np.float32)),
        "quats": np.array([[2.0, 0.0, 0.0, 0.0]], np.float32),  # normalised to identity
    }
    data = write_splat(g, tmp_path / "one.splat").read_bytes()
    green = round((0.5 + SH_C0) * 255)
    expected = struct.pack("<6f", 1.5, -2.0, 0.25, 0.5, 2.0, 4.0) + bytes(
        [128, green, 0, 128, 255, 128, 128, 128]
    )
    assert data[:12] == expected[:12]
    # float32 exp(log(s)) may be an ulp off s.
    np.testing.assert_allclose(np.frombuffer(data[12:24], "<f4"), [0.5, 2.0, 4.0], rtol=1e-6)
    assert data[24:] == expected[24:]


def test_read_splat_rejects_bad_files(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no .splat file"):
        read_splat(tmp_path / "missing.splat")
    (tmp_path / "bad.splat").write_bytes(b"\0" * 33)
    with pytest.raises(ValueError, match="multiple of 32"):
        read_splat(tmp_path / "bad.splat")


# --------------------------------------------------------------------------------------------
# .spz


@pytest.mark.parametrize("k", [0, 3, 15, 24])
def test_spz_round_trip_within_quantisation(tmp_path: Path, k: int) -> None:
    g = make_gaussians(k=k, seed=k)
    back = read_spz(write_spz(g, tmp_path / "m.spz"))
    assert no_temp_files(tmp_path)
    assert back["means"].shape == (N, 3) and back["sh_rest"].shape == (N, k, 3)
    # 12 fractional bits: half a step of 1/4096, plus float32 rounding of the input.
    assert np.abs(back["means"] - g["means"]).max() <= 0.5 / 4096 + 1e-5
    assert np.abs(back["log_scales"] - g["log_scales"]).max() <= 0.5 / 16 + 1e-6
    assert np.abs(sigmoid(back["opacity_logits"]) - sigmoid(g["opacity_logits"])).max() <= (
        0.5 / 255 + 1e-6
    )
    assert np.abs(back["sh_dc"] - g["sh_dc"]).max() <= 0.5 / (0.15 * 255) + 1e-5
    # Smallest-three: 9 bits over 1/sqrt(2) each; w rebuilt from the norm, so a bit looser.
    q, q0 = back["quats"], unit(g["quats"])
    q = q * np.sign((q * q0).sum(axis=1, keepdims=True))
    assert np.abs(q - q0).max() < 3e-3
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)
    if k:
        # Degree 1 in buckets of 8/128, higher in 16/128, plus the rounding to 1/128.
        assert np.abs(back["sh_rest"][:, :3] - g["sh_rest"][:, :3]).max() <= 4.5 / 128 + 1e-6
        assert np.abs(back["sh_rest"][:, 3:] - g["sh_rest"][:, 3:]).max(initial=0) <= (
            8.5 / 128 + 1e-6
        )


def test_spz_header_and_field_sizes(tmp_path: Path, gaussians: dict) -> None:
    raw = gzip.decompress(write_spz(gaussians, tmp_path / "m.spz").read_bytes())
    assert HEADER.size == 16
    assert HEADER.unpack_from(raw) == (SPZ_MAGIC, 3, N, 3, 12, 0, 0)
    assert raw[:4] == b"NGSP"
    # positions 9, alpha 1, colour 3, scale 3, rotation 4, SH 15 x 3 bytes a point.
    assert len(raw) == 16 + N * (9 + 1 + 3 + 3 + 4 + 45)
    v2 = gzip.decompress(encode_spz(gaussians, version=2, antialiased=True))
    assert HEADER.unpack_from(v2) == (SPZ_MAGIC, 2, N, 3, 12, 1, 0)
    assert len(v2) == 16 + N * (9 + 1 + 3 + 3 + 3 + 45)  # v2: three rotation bytes
    back = decode_spz(v2)
    dots = np.abs((back["quats"] * unit(gaussians["quats"])).sum(axis=1))
    assert dots.min() > 0.99


def test_spz_one_gaussian_by_hand(tmp_path: Path) -> None:
    """Every byte computed by hand from the reference encoder's formulas (load-spz.cc)."""
    g = {
        "means": np.array([[1.0, -2.0, 0.5]], np.float32),
        "sh_dc": np.array([[[0.0, 1.0, -1.0]]], np.float32),
        "sh_rest": np.array([[[0.3, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, -0.5]]], np.float32),
        "opacity_logits": np.array([0.0], np.float32),
        "log_scales": np.array([[-10.0, 0.0, 5.9375]], np.float32),
        "quats": np.array([[0.8, 0.6, 0.0, 0.0]], np.float32),  # w x y z
    }
    raw = gzip.decompress(write_spz(g, tmp_path / "one.spz").read_bytes())
    expected = bytes.fromhex(
        "4e475350 03000000 01000000 010c0000"  # NGSP, v3, 1 point, degree 1, 12 bits, flags 0
        # RDF -> RUB flips y and z: (1, 2, -0.5) x 4096 = 4096, 8192, -2048 as int24 LE
        "001000 002000 00f8ff"
        "80"  # alpha: sigmoid(0) * 255 = 127.5 -> 128 (halves round away from zero)
        "80a659"  # colour: f_dc * 38.25 + 127.5 = 127.5, 165.75, 89.25 -> 128, 166, 89
        "00a0ff"  # scale: (s + 10) * 16 = 0, 160, 255
        # x y z w = (0.6, -0, -0, 0.8): largest w (3), x -> 511 * 0.6 / sqrt(1/2) + 0.5 -> 434;
        # comp = 3 << 30 | 434 << 20 = 0xdb200000, little-endian
        "000020db"
        # SH [coeff][rgb], degree-1 flips (y, z, x) = (-1, -1, +1): R0 -0.3 -> 90 -> bucket 88,
        # G1 -0.3 -> 88, B2 -0.5 -> 64; zero -> 128
        "588080 805880 808040"
    )
    assert raw == expected
    back = read_spz(tmp_path / "one.spz")
    np.testing.assert_array_equal(back["means"], g["means"])
    np.testing.assert_allclose(back["sh_rest"][0], [[0.3125, 0, 0], [0, 0.3125, 0], [0, 0, -0.5]])
    np.testing.assert_allclose(back["log_scales"], g["log_scales"])
    np.testing.assert_allclose(back["quats"], [[0.8, 434 / 511 * 0.5**0.5, 0, 0]], atol=2e-3)


def test_spz_axes(tmp_path: Path, gaussians: dict) -> None:
    path = write_spz(gaussians, tmp_path / "m.spz")
    rub = read_spz(path, to_rdf=False)
    assert np.abs(rub["means"] - gaussians["means"] * [1, -1, -1]).max() <= 0.5 / 4096 + 1e-5
    same = read_spz(write_spz(gaussians, tmp_path / "raw.spz", from_rdf=False), to_rdf=False)
    assert np.abs(same["means"] - gaussians["means"]).max() <= 0.5 / 4096 + 1e-5


def test_spz_large_scene_uses_fewer_fractional_bits(gaussians: dict) -> None:
    g = dict(gaussians, means=gaussians["means"] * 200)  # |x| up to 8000
    raw = gzip.decompress(encode_spz(g))
    bits = HEADER.unpack_from(raw)[4]
    assert bits == 10  # 8000 * 2^10 < 2^23 <= 8000 * 2^11
    back = decode_spz(raw)
    assert np.abs(back["means"] - g["means"]).max() <= 0.5 / 2**bits + 1e-3
    with pytest.raises(ValueError, match="24-bit"):
        encode_spz(dict(gaussians, means=gaussians["means"] * 1e6))


def test_spz_smaller_than_ply(tmp_path: Path, ply: Path) -> None:
    out = export_model(ply, "spz", tmp_path / "m.spz")
    assert out.stat().st_size < ply.stat().st_size / 3


def test_spz_reader_errors(tmp_path: Path, gaussians: dict) -> None:
    with pytest.raises(FileNotFoundError):
        read_spz(tmp_path / "none.spz")
    raw = gzip.decompress(encode_spz(gaussians))
    with pytest.raises(ValueError, match="not SPZ"):
        decode_spz(b"XXXX" + raw[4:])
    with pytest.raises(ValueError, match="truncated"):
        decode_spz(gzip.compress(raw[:-1]))
    with pytest.raises(ValueError, match="zstd"):
        decode_spz(struct.pack("<III", SPZ_MAGIC, 4, 1) + bytes(20))


# --------------------------------------------------------------------------------------------
# .las


def test_las_points_and_colours(tmp_path: Path, gaussians: dict) -> None:
    laspy = pytest.importorskip("laspy")
    out = write_las(gaussians, tmp_path / "m.las")
    assert no_temp_files(tmp_path)
    las = laspy.read(out)
    assert las.header.point_count == N
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 7
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    assert np.abs(xyz - gaussians["means"]).max() <= las.header.scales.max() / 2 + 1e-9
    rgb = np.clip(0.5 + SH_C0 * gaussians["sh_dc"].reshape(-1, 3), 0, 1)
    got = np.stack([las.red, las.green, las.blue], axis=1)
    assert np.abs(got / 65535.0 - rgb).max() <= 0.5 / 65535 + 1e-6
    np.testing.assert_allclose(las.opacity, sigmoid(gaussians["opacity_logits"]), atol=1e-6)
    assert las.header.parse_crs() is None


def test_las_crs(tmp_path: Path, gaussians: dict) -> None:
    laspy = pytest.importorskip("laspy")
    pytest.importorskip("pyproj")
    las = laspy.read(write_las(gaussians, tmp_path / "c.las", crs=32633))
    assert las.header.parse_crs().to_epsg() == 32633
    las = laspy.read(write_las(gaussians, tmp_path / "s.las", crs="EPSG:2056"))
    assert las.header.parse_crs().to_epsg() == 2056
    with pytest.raises(ValueError, match="coordinate reference system"):
        write_las(gaussians, tmp_path / "bad.las", crs="not a crs")


# --------------------------------------------------------------------------------------------
# Dispatcher and input checks


def test_export_model_ply_and_options(tmp_path: Path, ply: Path, gaussians: dict) -> None:
    back = read_gaussian_ply(export_model(ply, "ply", tmp_path / "copy.ply"))
    for key, value in read_gaussian_ply(ply).items():
        np.testing.assert_array_equal(back[key], value)
    a = export_model(ply, "splat", tmp_path / "a.splat").read_bytes()
    assert a == write_splat(gaussians, tmp_path / "b.splat").read_bytes()
    with pytest.raises(ValueError, match="unknown export format"):
        export_model(ply, "obj", tmp_path / "x.obj")
    with pytest.raises(ValueError, match="does not take"):
        export_model(ply, "splat", tmp_path / "x.splat", crs=4326)
    with pytest.raises(FileNotFoundError):
        export_model(tmp_path / "none.ply", "spz", tmp_path / "x.spz")


def test_bad_arrays_are_rejected(tmp_path: Path, gaussians: dict) -> None:
    bad = dict(gaussians, means=gaussians["means"].copy())
    bad["means"][3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        write_splat(bad, tmp_path / "x.splat")
    with pytest.raises(ValueError, match="log_scales"):
        encode_spz(dict(gaussians, log_scales=gaussians["log_scales"][:-1]))
    with pytest.raises(ValueError, match="lacks"):
        write_splat({"means": gaussians["means"]}, tmp_path / "y.splat")
    assert not (tmp_path / "x.splat").exists() and no_temp_files(tmp_path)


# --------------------------------------------------------------------------------------------
# CLI module


def cli(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    cli_export.add_arguments(parser)
    return cli_export.run(parser.parse_args(list(argv)))


def test_cli_exports_the_last_iteration(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = tmp_path / "run"
    write_gaussian_ply(run / "point_cloud/iteration_900/point_cloud.ply", **make_gaussians(5))
    write_gaussian_ply(run / "point_cloud/iteration_30000/point_cloud.ply", **make_gaussians(7))
    write_gaussian_ply(run / "point_cloud/iteration_7000/point_cloud.ply", **make_gaussians(6))
    assert cli(str(run), "--format", "splat") == 0
    out = run / "export" / "point_cloud.splat"
    assert out.stat().st_size == 32 * 7
    printed = capsys.readouterr().out
    assert str(out) in printed and "224 B" in printed and "7 Gaussians" in printed

    assert cli(str(run), "--iteration", "900", "--out", str(tmp_path / "x.spz")) == 0
    assert len(read_spz(tmp_path / "x.spz")["means"]) == 5


def test_cli_messages_for_bad_input(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no run folder or PLY file at .*nowhere"):
        cli(str(tmp_path / "nowhere"), "--format", "spz")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no point_cloud/iteration_<N>"):
        cli(str(tmp_path / "empty"), "--format", "spz")
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(ValueError, match="not a .ply file"):
        cli(str(tmp_path / "notes.txt"), "--format", "spz")

    ply = tmp_path / "m.ply"
    write_gaussian_ply(ply, **make_gaussians(4))
    with pytest.raises(ValueError, match="give --format"):
        cli(str(ply))
    with pytest.raises(ValueError, match="cannot tell the format"):
        cli(str(ply), "--out", str(tmp_path / "m.xyz"))
    with pytest.raises(ValueError, match="--crs applies to las"):
        cli(str(ply), "--format", "splat", "--crs", "EPSG:4326")
    with pytest.raises(ValueError, match="input PLY itself"):
        cli(str(ply), "--format", "ply", "--out", str(ply))
    run = tmp_path / "run"
    write_gaussian_ply(run / "point_cloud/iteration_10/point_cloud.ply", **make_gaussians(3))
    with pytest.raises(FileNotFoundError, match="no iteration 5"):
        cli(str(run), "--format", "las", "--iteration", "5")

    # A .ply input: the default output goes beside it; the format may come from --out.
    assert cli(str(ply), "--format", "spz") == 0
    assert (tmp_path / "export" / "m.spz").is_file()
    assert cli(str(ply), "--out", str(tmp_path / "o.splat")) == 0
    assert (tmp_path / "o.splat").stat().st_size == 32 * 4
