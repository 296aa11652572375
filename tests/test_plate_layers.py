"""Plates with layers: multi-layer EXRs written by OpenImageIO, read by the layer named (or refused by name)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from primitex.plates import PlateError, PlateSequence, check_plate, convert_colorspace

W, H = 8, 6


def write_layers(path: Path, channels: dict[str, np.ndarray]) -> Path:
    """A multi-channel EXR written by OpenImageIO with the given channel names (no alpha flag unless 'A')."""
    names = tuple(channels)
    pixels = np.ascontiguousarray(np.stack([channels[n] for n in names], axis=-1), dtype=np.float32)
    spec = oiio.ImageSpec(W, H, len(names), "float")
    spec.channelnames = names
    spec.alpha_channel = names.index("A") if "A" in names else -1
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec), oiio.geterror()
    assert out.write_image(pixels) and out.close()
    # the file holds what we meant: read its channel names back with OIIO itself (which puts R, G, B, A first)
    inp = oiio.ImageInput.open(str(path))
    assert sorted(inp.spec().channelnames) == sorted(names)
    inp.close()
    return path


def plane(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, 2.0, (H, W)).astype(np.float32)


def layered(folder: Path, frame: int, plain: bool = False) -> tuple[Path, dict[str, np.ndarray]]:
    ch: dict[str, np.ndarray] = {}
    for k, layer in enumerate(("albedo", "diffuse")):
        for c, comp in enumerate("RGB"):
            ch[f"{layer}.{comp}"] = plane(frame * 100 + 10 * k + c)
    if plain:
        for c, comp in enumerate("RGBA"):
            ch[comp] = plane(frame * 100 + 50 + c)
    path = write_layers(folder / f"plate.{frame:04d}.exr", ch)
    return path, ch


def rgb_of(ch: dict[str, np.ndarray], prefix: str) -> np.ndarray:
    return np.stack([ch[f"{prefix}{c}"] for c in "RGB"], axis=-1)


def test_a_layer_is_read_by_name(tmp_path: Path) -> None:
    _, ch = layered(tmp_path, 1001)
    for layer in ("albedo", "diffuse"):
        seq = PlateSequence(tmp_path / "plate.####.exr", [1001], layer=layer)
        seq.check()
        assert np.array_equal(seq.read_rgb(1001), rgb_of(ch, f"{layer}."))


def test_layers_without_plain_rgb_are_an_error_listing_them(tmp_path: Path) -> None:
    path, _ = layered(tmp_path, 1001)
    seq = PlateSequence(tmp_path / "plate.####.exr", [1001])
    for call in (seq.check, lambda: seq.read_rgb(1001), lambda: check_plate(path)):
        with pytest.raises(PlateError, match=r"no plain R, G, B.*--plate-layer.*'albedo', 'diffuse'"):
            call()


def test_an_unknown_layer_is_an_error_listing_the_layers(tmp_path: Path) -> None:
    layered(tmp_path, 1001, plain=True)
    seq = PlateSequence(tmp_path / "plate.####.exr", [1001], layer="specular")
    with pytest.raises(PlateError, match=r"no layer 'specular'.*'albedo', 'diffuse' \(and channels R, G, B, A\)"):
        seq.check()
    with pytest.raises(PlateError, match=r"frame 1001.*no layer 'specular'"):
        seq.read_rgb(1001)


def test_plain_rgb_is_the_default_beside_layers(tmp_path: Path) -> None:
    _, ch = layered(tmp_path, 1001, plain=True)
    seq = PlateSequence(tmp_path / "plate.####.exr", [1001])
    assert np.array_equal(seq.read_rgb(1001), rgb_of(ch, ""))
    seq = PlateSequence(tmp_path / "plate.####.exr", [1001], layer="diffuse")
    assert np.array_equal(seq.read_rgb(1001), rgb_of(ch, "diffuse."))


def test_a_layer_spelled_red_green_blue_and_a_gray_layer(tmp_path: Path) -> None:
    ch = {"beauty.red": plane(1), "beauty.green": plane(2), "beauty.blue": plane(3), "depth.Y": plane(4)}
    write_layers(tmp_path / "p.exr", ch)
    seq = PlateSequence(tmp_path / "p.exr", layer="beauty")
    assert np.array_equal(seq.read_rgb(0), np.stack([ch["beauty.red"], ch["beauty.green"], ch["beauty.blue"]], -1))
    seq = PlateSequence(tmp_path / "p.exr", layer="depth")
    assert np.array_equal(seq.read_rgb(0), np.stack([ch["depth.Y"]] * 3, -1))


def test_a_layer_goes_through_the_colourspace_conversion(tmp_path: Path) -> None:
    _, ch = layered(tmp_path, 1001)
    seq = PlateSequence(tmp_path / "plate.####.exr", [1001], colorspace="ACEScg", layer="diffuse")
    want = convert_colorspace(rgb_of(ch, "diffuse."), "ACEScg")
    np.testing.assert_allclose(seq.read_rgb(1001), want, rtol=1e-6, atol=1e-7)
    assert not np.allclose(want, rgb_of(ch, "diffuse."), rtol=1e-3)  # the conversion did something


@pytest.mark.parametrize("bad", ["", " ", "diffuse.", ".diffuse"])
def test_a_bad_layer_name_is_an_error(tmp_path: Path, bad: str) -> None:
    layered(tmp_path, 1001)
    with pytest.raises(PlateError, match="plate layer"):
        PlateSequence(tmp_path / "plate.####.exr", [1001], layer=bad)


def write_parts(path: Path, parts: dict[str, dict[str, np.ndarray]]) -> Path:
    """A multi-part EXR written by OpenImageIO: one part per entry, named so, with its own channels."""
    specs = []
    for name, ch in parts.items():
        spec = oiio.ImageSpec(W, H, len(ch), "float")
        spec.channelnames = tuple(ch)
        spec.attribute("name", name)
        specs.append(spec)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.supports("multiimage") and out.open(str(path), tuple(specs)), oiio.geterror()
    for i, ch in enumerate(parts.values()):
        if i:
            assert out.open(str(path), specs[i], "AppendSubimage"), out.geterror()
        assert out.write_image(np.ascontiguousarray(np.stack(list(ch.values()), -1), dtype=np.float32))
    assert out.close()
    inp = oiio.ImageInput.open(str(path))  # read the parts' names back with OIIO itself
    names = []
    while inp.seek_subimage(len(names), 0):
        names.append(inp.spec().getattribute("name"))
    inp.close()
    assert names == list(parts)
    return path


def test_multi_part_exrs_by_part_name(tmp_path: Path) -> None:
    rgb = {n: {c: plane(10 * k + i) for i, c in enumerate("RGB")} for k, n in enumerate(("albedo", "diffuse"))}
    write_parts(tmp_path / "parts.exr", rgb)
    for name in ("albedo", "diffuse"):
        seq = PlateSequence(tmp_path / "parts.exr", layer=name)
        seq.check()
        assert np.array_equal(seq.read_rgb(0), rgb_of(rgb[name], ""))
    with pytest.raises(PlateError, match=r"2 parts and none is the main one.*'albedo', 'diffuse'"):
        PlateSequence(tmp_path / "parts.exr").check()
    with pytest.raises(PlateError, match=r"no layer 'specular': its layers are 'albedo', 'diffuse'"):
        PlateSequence(tmp_path / "parts.exr", layer="specular").read_rgb(0)
    # Nuke's layout: the main part "rgba" first (read by default), other layers in parts of their own
    main = {c: plane(50 + i) for i, c in enumerate("RGBA")}
    spec = {"specular.R": plane(60), "specular.G": plane(61), "specular.B": plane(62)}
    write_parts(tmp_path / "nuke.exr", {"rgba": main, "specular": spec})
    assert np.array_equal(PlateSequence(tmp_path / "nuke.exr").read_rgb(0), rgb_of(main, ""))
    assert np.array_equal(PlateSequence(tmp_path / "nuke.exr", layer="specular").read_rgb(0),
                          rgb_of(spec, "specular."))


def test_a_gray_plate_beside_a_layer_reads_its_gray(tmp_path: Path) -> None:
    ch = {"Y": plane(1), "depth.Z": plane(2)}
    write_layers(tmp_path / "g.exr", ch)
    assert np.array_equal(PlateSequence(tmp_path / "g.exr").read_rgb(0), np.stack([ch["Y"]] * 3, -1))
