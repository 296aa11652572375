"""Plates: frame ranges, sequence patterns, checks, reading every format, colourspaces and image writing."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from primitex.plates import (
    PlateError,
    PlateSequence,
    format_frames,
    parse_frames,
    read_image,
    resolve_colorspace,
    write_image,
    write_preview,
)

# ----------------------------------------------------------------------------------------------------------------
# helpers: files written with OIIO directly, independent of write_image


def oiio_write(path: Path, pixels: np.ndarray, fmt: str = "float", **attrs: object) -> Path:
    """Write pixels with a bare ImageOutput (so reading is tested against OIIO, not against write_image)."""
    pixels = np.ascontiguousarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    spec.channelnames = {1: ("Y",), 2: ("Y", "A"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}[c]
    spec.alpha_channel = {2: 1, 4: 3}.get(c, -1)
    for key, value in attrs.items():
        spec.attribute(key.replace("__", ":"), value)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None, oiio.geterror()
    assert out.open(str(path), spec), out.geterror()
    assert out.write_image(pixels), out.geterror()
    assert out.close()
    return path


def header(path: Path) -> oiio.ImageSpec:
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    inp.close()
    return spec


def frame_image(frame: int, w: int = 8, h: int = 6) -> np.ndarray:
    """A small RGB image whose values encode the frame number (to check the right file was read)."""
    img = np.zeros((h, w, 3), np.float32)
    img[..., 0] = frame / 10000.0
    img[..., 1] = np.linspace(0, 1, w, dtype=np.float32)[None, :]
    img[..., 2] = np.linspace(0, 1, h, dtype=np.float32)[:, None]
    return img


def make_sequence(folder: Path, frames, name=lambda f: f"plate.{f:04d}.exr", w: int = 8, h: int = 6) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for f in frames:
        oiio_write(folder / name(f), frame_image(f, w, h))


# ----------------------------------------------------------------------------------------------------------------
# frame ranges


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("1001-1005", [1001, 1002, 1003, 1004, 1005]),
        ("1001-1010x2", [1001, 1003, 1005, 1007, 1009]),
        ("1001-1010x4", [1001, 1005, 1009]),
        ("1001,1005,1010-1012", [1001, 1005, 1010, 1011, 1012]),
        ("1001", [1001]),
        ("0", [0]),
        ("-5--1", [-5, -4, -3, -2, -1]),
        ("-2-2", [-2, -1, 0, 1, 2]),
        ("-3", [-3]),
        ("5, 1-3 ,2", [1, 2, 3, 5]),  # whitespace, unsorted, overlapping
        ("1001-1001", [1001]),
        ("10-20x100", [10]),
    ],
)
def test_parse_frames(spec: str, expected: list[int]) -> None:
    assert parse_frames(spec) == expected


@pytest.mark.parametrize(
    ("spec", "named"),
    [
        ("", "empty frame range"),
        ("   ", "empty frame range"),
        ("abc", "'abc'"),
        ("1001-", "'1001-'"),
        ("1001-1100x", "'1001-1100x'"),
        ("1001,,1005", "empty item"),
        ("1001,", "empty item"),
        ("1100-1001", "reversed frame range '1100-1001'"),
        ("1001-1100x0", "step must be a positive integer, got 0 in '1001-1100x0'"),
        ("1001-1100x-2", "got -2 in '1001-1100x-2'"),
        ("1001x2", "'1001x2'"),
        ("1001-1100y2", "'1001-1100y2'"),
        ("10.5", "'10.5'"),
        ("1001 1005", "'1001 1005'"),
        ("1001,zz,1005", "'zz'"),
    ],
)
def test_parse_frames_errors(spec: str, named: str) -> None:
    with pytest.raises(PlateError) as info:
        parse_frames(spec)
    assert named in str(info.value)
    assert isinstance(info.value, ValueError)


def test_parse_frames_refuses_absurd_ranges() -> None:
    with pytest.raises(PlateError, match="too long"):
        parse_frames("1-100000000")


@pytest.mark.parametrize(
    ("frames", "expected"),
    [
        ([1, 2, 3, 5], "1-3,5"),
        ([5, 3, 1, 2, 2], "1-3,5"),
        ([1001], "1001"),
        ([1001, 1002], "1001-1002"),
        ([1001, 1003, 1005, 1007], "1001-1007x2"),
        ([1, 3], "1,3"),
        ([-5, -4, -3, -2, -1], "-5--1"),
        ([1, 3, 4, 5], "1,3-5"),
        ([], ""),
    ],
)
def test_format_frames(frames: list[int], expected: str) -> None:
    assert format_frames(frames) == expected


def test_format_frames_round_trips() -> None:
    rng = random.Random(7)
    for _ in range(300):
        frames = sorted({rng.randint(-50, 300) for _ in range(rng.randint(1, 40))})
        assert parse_frames(format_frames(frames)) == frames


# ----------------------------------------------------------------------------------------------------------------
# patterns


@pytest.mark.parametrize("pattern", ["plate.####.exr", "plate.%04d.exr", "plate.@@@@.exr"])
def test_pattern_paths(tmp_path: Path, pattern: str) -> None:
    seq = PlateSequence(tmp_path / pattern, frames="1001-1003")
    assert seq.frames == [1001, 1002, 1003]
    assert seq.path(1001) == tmp_path / "plate.1001.exr"
    assert seq.path(7).name == "plate.0007.exr"
    assert seq.path(12345).name == "plate.12345.exr"
    assert seq.path(-1).name == "plate.-001.exr"  # printf semantics: the sign counts towards the padding
    assert seq.paths() == [tmp_path / f"plate.{f}.exr" for f in (1001, 1002, 1003)]


@pytest.mark.parametrize(
    ("pattern", "frame", "name"),
    [
        ("plate.#.exr", 7, "plate.7.exr"),
        ("plate.@.exr", 7, "plate.7.exr"),
        ("plate.%d.exr", 7, "plate.7.exr"),
        ("plate.######.exr", 1001, "plate.001001.exr"),
        ("plate_%06d_v2.dpx", 42, "plate_000042_v2.dpx"),
        ("@@@.png", 5, "005.png"),
    ],
)
def test_pattern_padding(tmp_path: Path, pattern: str, frame: int, name: str) -> None:
    assert PlateSequence(tmp_path / pattern, frames=[frame]).path(frame).name == name


@pytest.mark.parametrize("pattern", ["plate.####.exr", "plate.%04d.exr", "plate.@@@@.exr"])
def test_frames_discovered_on_disk(tmp_path: Path, pattern: str) -> None:
    make_sequence(tmp_path, [1001, 1002, 1003, 1005, 10000])
    # Decoys: wrong padding, not a number, another sequence, another extension.
    for decoy in ("plate.01004.exr", "plate.abc.exr", "other.1006.exr", "plate.1007.exr.bak", "plate.1008.png"):
        (tmp_path / decoy).write_bytes(b"x")
    seq = PlateSequence(str(tmp_path / pattern))
    assert seq.frames == [1001, 1002, 1003, 1005, 10000]
    assert len(seq) == 5
    assert list(seq) == seq.frames
    seq.check()


def test_negative_frames_discovered(tmp_path: Path) -> None:
    make_sequence(tmp_path, [-2, -1, 0, 1])
    seq = PlateSequence(tmp_path / "plate.####.exr")
    assert seq.frames == [-2, -1, 0, 1]
    assert seq.path(-2).name == "plate.-002.exr"
    assert seq.read(-2)[0, 0, 0] == pytest.approx(-2 / 10000.0)


def test_frames_given_as_list_are_sorted_unique(tmp_path: Path) -> None:
    seq = PlateSequence(tmp_path / "plate.####.exr", frames=[1003, 1001, np.int64(1003)])
    assert seq.frames == [1001, 1003]
    with pytest.raises(PlateError, match="empty frame list"):
        PlateSequence(tmp_path / "plate.####.exr", frames=[])
    with pytest.raises(PlateError, match="integers"):
        PlateSequence(tmp_path / "plate.####.exr", frames=[1.5])
    with pytest.raises(PlateError, match="reversed"):
        PlateSequence(tmp_path / "plate.####.exr", frames="1100-1001")


def test_literal_single_file(tmp_path: Path) -> None:
    oiio_write(tmp_path / "plate.1001.exr", frame_image(1001))
    seq = PlateSequence(tmp_path / "plate.1001.exr")
    assert seq.frames == [1001]
    assert seq.path(1001) == tmp_path / "plate.1001.exr"
    seq.check()
    assert seq.read(1001)[0, 0, 0] == pytest.approx(0.1001)
    with pytest.raises(PlateError, match="frame 1001 only"):
        seq.path(1002)
    # A single frame may relabel the file; more than one is an error that suggests the pattern.
    assert PlateSequence(tmp_path / "plate.1001.exr", frames=[5]).frames == [5]
    with pytest.raises(PlateError, match=r"no frame token.*did you mean plate\.####\.exr"):
        PlateSequence(tmp_path / "plate.1001.exr", frames="1001-1100")
    oiio_write(tmp_path / "still.exr", frame_image(1))
    assert PlateSequence(tmp_path / "still.exr").frames == [0]


def test_bad_patterns(tmp_path: Path) -> None:
    with pytest.raises(PlateError, match="more than one frame token"):
        PlateSequence(tmp_path / "plate.####.%04d.exr", frames="1")
    with pytest.raises(PlateError, match="use %04d"):
        PlateSequence(tmp_path / "plate.%4d.exr", frames="1")
    with pytest.raises(PlateError, match="no plates match"):
        PlateSequence(tmp_path / "plate.####.exr")
    with pytest.raises(PlateError, match="folder does not exist"):
        PlateSequence(tmp_path / "nowhere" / "plate.####.exr")


# ----------------------------------------------------------------------------------------------------------------
# check()


def test_check_passes_and_reports_resolution(tmp_path: Path) -> None:
    make_sequence(tmp_path, range(1001, 1011), w=16, h=9)
    seq = PlateSequence(tmp_path / "plate.####.exr", "1001-1010")
    seq.check()
    assert seq.resolution == (16, 9)


def test_check_names_missing_frames(tmp_path: Path) -> None:
    make_sequence(tmp_path, [f for f in range(1001, 1101) if f not in (1003, 1004, 1050)])
    seq = PlateSequence(tmp_path / "plate.####.exr", "1001-1100")
    with pytest.raises(PlateError) as info:
        seq.check()
    msg = str(info.value)
    assert "3 of 100 plates are missing" in msg
    assert "plate.1003.exr, plate.1004.exr, plate.1050.exr" in msg
    assert "frames 1003-1004,1050" in msg
    assert "plate.1002.exr" not in msg
    assert info.value.missing == [tmp_path / "plate.1003.exr", tmp_path / "plate.1004.exr", tmp_path / "plate.1050.exr"]
    assert info.value.unreadable == {}


def test_check_names_missing_and_corrupt_frames_together(tmp_path: Path) -> None:
    make_sequence(tmp_path, [1001, 1002, 1004, 1005])
    (tmp_path / "plate.1002.exr").write_bytes(b"this is not an EXR file" * 20)
    (tmp_path / "plate.1005.exr").write_bytes(b"")
    seq = PlateSequence(tmp_path / "plate.####.exr", "1001-1005")
    with pytest.raises(PlateError) as info:
        seq.check()
    msg = str(info.value)
    assert "1 of 5 plate is missing (frames 1003): plate.1003.exr" in msg
    assert "2 unreadable: plate.1002.exr (" in msg
    assert "plate.1005.exr (" in msg
    assert "not an OpenEXR file" in msg  # OIIO's reason is passed on
    assert set(info.value.unreadable) == {tmp_path / "plate.1002.exr", tmp_path / "plate.1005.exr"}
    assert "plate.1001.exr" not in msg and "plate.1004.exr" not in msg


def test_check_reports_mismatched_resolution(tmp_path: Path) -> None:
    make_sequence(tmp_path, [1001, 1002, 1004], w=8, h=6)
    make_sequence(tmp_path, [1003], w=6, h=8)
    seq = PlateSequence(tmp_path / "plate.####.exr")
    with pytest.raises(PlateError) as info:
        seq.check()
    msg = str(info.value)
    assert "1 not at the resolution of plate.1001.exr (8x6): plate.1003.exr (6x8)" in msg
    assert info.value.mismatched == {tmp_path / "plate.1003.exr": (6, 8)}


def test_check_directory_in_place_of_a_plate(tmp_path: Path) -> None:
    make_sequence(tmp_path, [1001])
    (tmp_path / "plate.1002.exr").mkdir()
    with pytest.raises(PlateError, match=r"1 unreadable: plate\.1002\.exr \(not a file\)"):
        PlateSequence(tmp_path / "plate.####.exr", "1001-1002").check()


def test_resolution_of_missing_first_frame(tmp_path: Path) -> None:
    with pytest.raises(PlateError, match="plate not found"):
        _ = PlateSequence(tmp_path / "plate.####.exr", "1-2").resolution


# ----------------------------------------------------------------------------------------------------------------
# reading every format


def test_exr_float_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    img = (rng.standard_normal((5, 7, 4)) * 3).astype(np.float32)
    oiio_write(tmp_path / "p.0001.exr", img)
    seq = PlateSequence(tmp_path / "p.####.exr")
    out = seq.read(1)
    assert out.dtype == np.float32 and out.shape == (5, 7, 4)
    np.testing.assert_array_equal(out, img)
    np.testing.assert_array_equal(seq.read_rgb(1), img[..., :3])
    assert seq.resolution == (7, 5)


def test_exr_half(tmp_path: Path) -> None:
    img = np.linspace(-2, 4, 6 * 4 * 3, dtype=np.float32).reshape(6, 4, 3)
    oiio_write(tmp_path / "h.exr", img, "half")
    np.testing.assert_allclose(read_image(tmp_path / "h.exr"), img, rtol=1e-3, atol=1e-3)


def test_row_zero_is_top(tmp_path: Path) -> None:
    for ext in ("exr", "png", "tif", "dpx", "jpg"):
        img = np.zeros((16, 16, 3), np.float32)
        img[:4] = 1.0  # a bright band on the top rows as written
        oiio_write(tmp_path / f"top.{ext}", img, "float" if ext == "exr" else "uint8")
        out = read_image(tmp_path / f"top.{ext}")
        assert out[:3].mean() > 0.9 and out[-8:].mean() < 0.1, ext


def test_png_8bit_within_one_step(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    img = rng.random((6, 9, 3)).astype(np.float32)
    oiio_write(tmp_path / "p.1001.png", img, "uint8")
    out = PlateSequence(tmp_path / "p.####.png").read(1001)
    assert out.shape == (6, 9, 3) and out.dtype == np.float32
    assert np.abs(out - img).max() <= 0.5 / 255 + 1e-6
    np.testing.assert_allclose(out * 255, np.round(out * 255), atol=1e-3)  # exactly k/255


def test_png_alpha_read_as_stored(tmp_path: Path) -> None:
    """OIIO premultiplies PNG colour on read by default; plates are read as the file stores them."""
    stored = np.array([[[200, 100, 50, 128]]], np.uint8)
    oiio_write(tmp_path / "a.png", stored, "uint8", oiio__UnassociatedAlpha=1)
    out = read_image(tmp_path / "a.png")
    np.testing.assert_allclose(out[0, 0] * 255, [200, 100, 50, 128], atol=1e-3)
    np.testing.assert_allclose(PlateSequence(tmp_path / "a.png").read_rgb(0)[0, 0] * 255, [200, 100, 50], atol=1e-3)


def test_png_16bit_and_gray(tmp_path: Path) -> None:
    img = np.linspace(0, 1, 30, dtype=np.float32).reshape(5, 6)
    oiio_write(tmp_path / "g.0001.png", img, "uint16")
    seq = PlateSequence(tmp_path / "g.####.png")
    out = seq.read(1)
    assert out.shape == (5, 6, 1)
    assert np.abs(out[..., 0] - img).max() <= 0.5 / 65535 + 1e-6
    rgb = seq.read_rgb(1)
    assert rgb.shape == (5, 6, 3)
    for c in range(3):
        np.testing.assert_array_equal(rgb[..., c], out[..., 0])


def test_gray_alpha_read_rgb(tmp_path: Path) -> None:
    img = np.stack([np.full((3, 4), 0.25, np.float32), np.ones((3, 4), np.float32)], axis=-1)
    oiio_write(tmp_path / "ga.tif", img, "uint16")
    seq = PlateSequence(tmp_path / "ga.tif")
    assert seq.read(0).shape == (3, 4, 2)
    rgb = seq.read_rgb(0)
    assert rgb.shape == (3, 4, 3)
    np.testing.assert_allclose(rgb, 0.25, atol=1e-4)


@pytest.mark.parametrize(("fmt", "tol"), [("uint8", 0.5 / 255), ("uint16", 0.5 / 65535), ("float", 0.0)])
def test_tiff_round_trip(tmp_path: Path, fmt: str, tol: float) -> None:
    rng = np.random.default_rng(3)
    img = rng.random((4, 5, 4)).astype(np.float32)
    oiio_write(tmp_path / "t.0010.tif", img, fmt, oiio__UnassociatedAlpha=1)
    out = PlateSequence(tmp_path / "t.%04d.tif").read(10)
    assert out.shape == (4, 5, 4)
    assert np.abs(out - img).max() <= tol + 1e-6


@pytest.mark.parametrize(("fmt", "bits", "tol"), [("uint16", 10, 1 / 1023), ("uint16", 16, 0.5 / 65535)])
def test_dpx_round_trip(tmp_path: Path, fmt: str, bits: int, tol: float) -> None:
    """10-bit DPX: OIIO truncates 16-bit to the top 10 bits on write, so within one 10-bit step."""
    rng = np.random.default_rng(4)
    img = rng.random((6, 8, 3)).astype(np.float32)
    oiio_write(tmp_path / "d.1001.dpx", img, fmt, oiio__BitsPerSample=bits)
    assert header(tmp_path / "d.1001.dpx").get_int_attribute("oiio:BitsPerSample") == bits
    seq = PlateSequence(tmp_path / "d.@@@@.dpx")
    seq.check()
    out = seq.read(1001)
    assert out.shape == (6, 8, 3)
    assert np.abs(out - img).max() <= tol + 1e-6


def test_jpeg_loosely(tmp_path: Path) -> None:
    img = frame_image(5000, 32, 24)
    oiio_write(tmp_path / "j.0001.jpg", img, "uint8")
    out = PlateSequence(tmp_path / "j.####.jpg").read(1)
    assert out.shape == (24, 32, 3)
    assert np.abs(out - img).mean() < 0.02
    assert np.abs(out - img).max() < 0.1


def test_exr_data_window_is_placed_in_display_window(tmp_path: Path) -> None:
    path = tmp_path / "dw.exr"
    spec = oiio.ImageSpec(2, 2, 3, "float")
    spec.x, spec.y = 1, 2
    spec.full_x, spec.full_y, spec.full_width, spec.full_height = 0, 0, 5, 4
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    assert out.write_image(np.full((2, 2, 3), 0.75, np.float32))
    out.close()
    img = read_image(path)
    assert img.shape == (4, 5, 3)
    expected = np.zeros((4, 5), np.float32)
    expected[2:4, 1:3] = 0.75
    np.testing.assert_array_equal(img[..., 0], expected)
    assert PlateSequence(path).resolution == (5, 4)


def test_orientation_is_applied(tmp_path: Path) -> None:
    stored = np.arange(6, dtype=np.float32).reshape(2, 3)
    oiio_write(tmp_path / "o.tif", stored, "float", Orientation=6)  # rotate 90 degrees clockwise to display
    img = read_image(tmp_path / "o.tif")
    np.testing.assert_array_equal(img[..., 0], np.rot90(stored, k=-1))
    assert PlateSequence(tmp_path / "o.tif").resolution == (2, 3)


def test_read_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(PlateError, match=r"plate not found: .*nope\.exr"):
        read_image(tmp_path / "nope.exr")
    (tmp_path / "bad.exr").write_bytes(b"\x00garbage" * 50)
    with pytest.raises(PlateError, match=r"cannot read .*bad\.exr"):
        read_image(tmp_path / "bad.exr")
    make_sequence(tmp_path, [1])
    seq = PlateSequence(tmp_path / "plate.####.exr")
    with pytest.raises(PlateError, match=r"plate\.0002\.exr"):
        seq.read(2)


# ----------------------------------------------------------------------------------------------------------------
# colourspaces


@pytest.mark.parametrize("name", ["sRGB", "srgb", "sRGB Encoded Rec.709 (sRGB)", "srgb_tx"])
def test_srgb_png_converted_to_linear(tmp_path: Path, name: str) -> None:
    oiio_write(tmp_path / "s.1001.png", np.full((4, 4, 3), 0.5, np.float32), "uint8")
    as_stored = PlateSequence(tmp_path / "s.####.png").read(1001)
    np.testing.assert_allclose(as_stored, 128 / 255, atol=1e-6)
    seq = PlateSequence(tmp_path / "s.####.png", colorspace=name)
    assert seq.colorspace == "sRGB Encoded Rec.709 (sRGB)"
    linear = seq.read(1001)
    # 128/255 through the sRGB curve: ((0.502 + 0.055) / 1.055) ** 2.4 = 0.2158; 0.5 exactly would be 0.2140.
    np.testing.assert_allclose(linear, 0.214, atol=0.003)
    np.testing.assert_allclose(seq.read_rgb(1001), linear, atol=1e-6)


def test_colorspace_keeps_alpha_and_gray(tmp_path: Path) -> None:
    oiio_write(tmp_path / "ga.png", np.array([[[128, 255]]], np.uint8), "uint8")
    out = PlateSequence(tmp_path / "ga.png", colorspace="sRGB").read(0)
    assert out[0, 0, 0] == pytest.approx(0.2158, abs=1e-3)
    assert out[0, 0, 1] == pytest.approx(1.0)
    oiio_write(tmp_path / "rgba.png", np.array([[[128, 128, 128, 64]]], np.uint8), "uint8", oiio__UnassociatedAlpha=1)
    out = read_image(tmp_path / "rgba.png", colorspace="sRGB")
    np.testing.assert_allclose(out[0, 0, :3], 0.2158, atol=1e-3)
    assert out[0, 0, 3] == pytest.approx(64 / 255)


def test_linear_colorspace_leaves_values(tmp_path: Path) -> None:
    img = np.array([[[0.1, 0.5, 2.0]]], np.float32)
    oiio_write(tmp_path / "l.exr", img)
    for name in ("linear", "lin_rec709", "Linear Rec.709 (sRGB)"):
        np.testing.assert_allclose(PlateSequence(tmp_path / "l.exr", colorspace=name).read(0), img, rtol=1e-6)


def test_other_colorspace_changes_values(tmp_path: Path) -> None:
    img = np.array([[[0.1, 0.5, 0.9]]], np.float32)
    oiio_write(tmp_path / "c.exr", img)
    out = PlateSequence(tmp_path / "c.exr", colorspace="ACEScg").read(0)
    assert not np.allclose(out, img, atol=1e-3)  # AP1 primaries -> Rec.709 primaries
    assert out[0, 0, 2] > img[0, 0, 2]


@pytest.mark.parametrize("name", ["bogus", "Rec709", "", "sRGB2"])
def test_unknown_colorspace(tmp_path: Path, name: str) -> None:
    with pytest.raises(PlateError) as info:
        PlateSequence(tmp_path / "plate.####.exr", frames="1", colorspace=name)
    msg = str(info.value)
    assert f"unknown plate colourspace {name!r}" in msg
    assert "'sRGB Encoded Rec.709 (sRGB)'" in msg and "'Linear Rec.709 (sRGB)'" in msg
    valid = set(oiio.ColorConfig().getColorSpaceNames())
    assert sum(f"'{n}'" in msg for n in valid) >= 3


def test_resolve_colorspace_aliases() -> None:
    assert resolve_colorspace("sRGB") == "sRGB Encoded Rec.709 (sRGB)"
    assert resolve_colorspace("linear") == "Linear Rec.709 (sRGB)"
    assert resolve_colorspace("ACEScg") == "ACEScg"


# ----------------------------------------------------------------------------------------------------------------
# writing


def test_write_image_defaults(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    rgba = rng.random((6, 5, 4)).astype(np.float32)
    expected = {"exr": "float", "png": "uint8", "tif": "uint16", "tiff": "uint16", "dpx": "uint16", "jpg": "uint8"}
    for ext, fmt in expected.items():
        path = write_image(tmp_path / f"out.{ext}", rgba)
        assert path == tmp_path / f"out.{ext}"
        spec = header(path)
        assert str(spec.format) == fmt, ext
        if ext == "jpg":
            assert spec.nchannels == 3
        else:
            assert spec.channelnames == ("R", "G", "B", "A"), ext
        back = read_image(path)
        tol = {"float": 0.0, "uint8": 0.5 / 255, "uint16": 0.5 / 65535}[fmt] + 1e-6
        if ext != "jpg":
            assert np.abs(back - rgba).max() <= tol, ext
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"out.{e}" for e in expected)  # no temp files left


def test_write_image_exr_exact_and_channel_names(tmp_path: Path) -> None:
    img = np.array([[[-1.5, 0.0, 1e6]]], np.float32)
    np.testing.assert_array_equal(read_image(write_image(tmp_path / "a.exr", img)), img)
    assert header(tmp_path / "a.exr").channelnames == ("R", "G", "B")
    gray = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    write_image(tmp_path / "nested" / "dir" / "g.exr", gray)
    assert header(tmp_path / "nested" / "dir" / "g.exr").channelnames == ("Y",)
    np.testing.assert_array_equal(read_image(tmp_path / "nested" / "dir" / "g.exr")[..., 0], gray)


def test_write_image_dtypes(tmp_path: Path) -> None:
    img = np.full((2, 2, 3), 0.3, np.float32)
    assert str(header(write_image(tmp_path / "h.exr", img, dtype="half")).format) == "half"
    assert str(header(write_image(tmp_path / "h2.exr", img, dtype=np.float16)).format) == "half"
    assert str(header(write_image(tmp_path / "p.png", img, dtype=np.uint16)).format) == "uint16"
    assert str(header(write_image(tmp_path / "t.tif", img, dtype="float")).format) == "float"
    assert str(header(write_image(tmp_path / "d.dpx", img, dtype="uint8")).format) == "uint8"
    with pytest.raises(PlateError, match=r"cannot write .*j\.jpg: \.jpg stores uint8"):
        write_image(tmp_path / "j.jpg", img, dtype="uint16")
    with pytest.raises(PlateError, match=r"e\.exr"):
        write_image(tmp_path / "e.exr", img, dtype="uint8")


def test_write_image_integer_input_is_full_scale(tmp_path: Path) -> None:
    img = np.array([[[0, 128, 255]]], np.uint8)
    np.testing.assert_allclose(read_image(write_image(tmp_path / "i.exr", img))[0, 0], [0, 128 / 255, 1.0])
    np.testing.assert_array_equal(read_image(write_image(tmp_path / "b.png", np.eye(3, dtype=bool)))[..., 0], np.eye(3))


def test_write_image_errors(tmp_path: Path) -> None:
    img = np.zeros((4, 4, 3), np.float32)
    with pytest.raises(PlateError, match=r"cannot write .*x\.bmp: unsupported extension '\.bmp'"):
        write_image(tmp_path / "x.bmp", img)
    with pytest.raises(PlateError, match=r"cannot write .*noext: unsupported extension"):
        write_image(tmp_path / "noext", img)
    (tmp_path / "afile").write_text("not a folder")
    with pytest.raises(PlateError, match=r"cannot write .*afile/sub/x\.exr"):
        write_image(tmp_path / "afile" / "sub" / "x.exr", img)
    with pytest.raises(PlateError, match=r"cannot write .*afile/x\.exr"):
        write_image(tmp_path / "afile" / "x.exr", img)
    for bad in (np.zeros((4, 4, 5)), np.zeros(4), np.zeros((0, 4, 3)), np.zeros((2, 2, 2, 2))):
        with pytest.raises(PlateError, match=r"cannot write .*s\.exr: expected an \(H, W\)"):
            write_image(tmp_path / "s.exr", bad)
    with pytest.raises(PlateError, match="pixels must be float"):
        write_image(tmp_path / "s.exr", np.zeros((2, 2, 3), np.int32))
    assert not (tmp_path / "s.exr").exists()


def test_write_preview_paints_invalid_pink(tmp_path: Path) -> None:
    rgba = np.zeros((4, 4, 4), np.float32)
    rgba[..., :3] = 0.25
    rgba[..., 3] = 1.0
    rgba[0, :, 3] = 0.0  # top row invalid
    rgba[1, 0, 3] = np.nan  # NaN alpha is invalid too
    rgba[2, 0, :3] = (2.0, -1.0, np.nan)  # valid but out of range: clipped
    rgba[3, 3, 3] = 0.5  # partially valid: shows its colour
    path = write_preview(tmp_path / "prev.png", rgba)
    spec = header(path)
    assert spec.nchannels == 3 and str(spec.format) == "uint8"
    img = read_image(path)
    np.testing.assert_array_equal(img[0], np.tile([1.0, 0.0, 1.0], (4, 1)))
    np.testing.assert_array_equal(img[1, 0], [1.0, 0.0, 1.0])
    np.testing.assert_array_equal(img[2, 0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(img[1, 1:], 64 / 255, atol=1e-6)
    np.testing.assert_allclose(img[3, 3], 64 / 255, atol=1e-6)
    pink = np.all(img == [1.0, 0.0, 1.0], axis=-1)
    assert pink.sum() == 5


def test_write_preview_srgb(tmp_path: Path) -> None:
    rgba = np.zeros((2, 2, 4), np.float32)
    rgba[..., :3] = 0.2140  # linear value of sRGB 0.5
    rgba[..., 3] = 1.0
    rgba[0, 0, 3] = 0.0
    img = read_image(write_preview(tmp_path / "s.png", rgba, srgb=True))
    np.testing.assert_allclose(img[1, 1], 128 / 255, atol=1.01 / 255)
    np.testing.assert_array_equal(img[0, 0], [1.0, 0.0, 1.0])
    plain = read_image(write_preview(tmp_path / "p.png", rgba))
    np.testing.assert_allclose(plain[1, 1], 55 / 255, atol=1e-6)  # 0.214 * 255 = 54.6 -> 55


def test_write_preview_errors(tmp_path: Path) -> None:
    with pytest.raises(PlateError, match=r"preview .*p\.png: expected an \(H, W, 4\) RGBA array"):
        write_preview(tmp_path / "p.png", np.zeros((4, 4, 3), np.float32))
    with pytest.raises(PlateError, match=r"p\.gif: unsupported extension"):
        write_preview(tmp_path / "p.gif", np.zeros((4, 4, 4), np.float32))
