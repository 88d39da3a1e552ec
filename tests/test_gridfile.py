"""The grid file: round trip, layout as another reader sees it, atomic writes, corrupt files."""
import json
import struct

import numpy as np

from tests.kit.support import sample_bake
import OpenEXR
import pytest

from illumgrid.worker.grid import IlluminationGrid
from illumgrid.worker.gridfile import GridFileError, read_grid, write_grid
from illumgrid.worker.volume import Volume


@pytest.fixture
def written(tmp_path):
    grid, walls, meta = sample_bake(np.random.default_rng(3))
    path = write_grid(tmp_path / "grid.exr", grid, walls, meta)
    return path, grid, walls, meta


def test_round_trip_through_our_reader(written):
    path, grid, walls, meta = written
    got = read_grid(path)
    half = dict(rtol=2**-10, atol=1e-6)  # half precision: 10 mantissa bits
    assert np.allclose(got.grid.total, grid.total, **half) and np.allclose(got.grid.indirect, grid.indirect, **half)
    assert got.grid.spec.dims_xyz == grid.spec.dims_xyz
    assert np.allclose(got.grid.spec.origin, grid.spec.origin) and np.allclose(got.grid.spec.spacing, grid.spec.spacing)
    assert np.array_equal(got.walls.total, walls.total) and np.array_equal(got.walls.indirect, walls.indirect)
    for name in ("vertices", "normals", "albedo", "faces"):
        assert np.array_equal(getattr(got.walls, name), getattr(walls, name)), name
    assert np.allclose(got.isovalues, meta["isovalues"])
    assert json.loads(got.scene_json) == {"up": "+z"} and got.bake_meta == meta["bake"]
    assert got.volume_dims == (40, 30, 20)
    assert np.allclose(got.volume_origin, meta["volume_origin"]) and np.allclose(got.volume_spacing, meta["volume_spacing"])


def test_metadata_from_keywords_and_volume(tmp_path):
    grid, walls, meta = sample_bake(np.random.default_rng(5))
    vol = Volume(np.zeros((20, 30, 40)), spacing=(0.05, 0.0333, 0.225), origin=(-1.0, 2.0, 0.5))
    path = write_grid(tmp_path / "g.exr", grid, walls, {"hash": "cd34"}, isovalues=meta["isovalues"],
                      scene_json=meta["scene"], volume=vol)
    got = read_grid(path)
    assert got.bake_meta == {"hash": "cd34"} and got.volume_dims == (40, 30, 20)
    assert np.allclose(got.volume_spacing, vol.spacing) and np.allclose(got.isovalues, meta["isovalues"])
    with pytest.raises(GridFileError, match="together"):
        write_grid(path, grid, walls, {}, volume=vol)


def test_layout_read_with_openexr_itself(written):
    path, grid, walls, meta = written
    w, h, d = grid.spec.dims_xyz
    parts = {p.name(): p for p in OpenEXR.File(str(path), separate_channels=True).parts}
    assert list(parts) == ["grid", "walls"]
    g = parts["grid"]
    assert g.header["compression"] == OpenEXR.ZIP_COMPRESSION and g.header["type"] == OpenEXR.scanlineimage
    assert (g.width(), g.height()) == (w, d * h)
    for q, array in (("total", grid.total), ("indirect", grid.indirect)):
        for ci, c in enumerate("RGBA"):
            px = g.channels[f"{q}.{c}"].pixels
            assert px.dtype == np.float16
            # Row k * H + j, column i is grid point (k, j, i): the C-order (D, H, W) buffer.
            assert np.allclose(px.reshape(d, h, w), array[..., ci], rtol=2**-10, atol=1e-6), f"{q}.{c}"
    assert np.array_equal(g.header["gridDims"], [w, h, d]) and g.header["illumgridVersion"] == 1
    for name in ("gridOrigin", "gridSpacing", "volumeOrigin", "volumeSpacing"):
        assert g.header[name].dtype == np.float32 and g.header[name].shape == (3,)
    assert np.array_equal(g.header["volumeDims"], [40, 30, 20])
    assert isinstance(g.header["scene"], str) and json.loads(g.header["bake"])["hash"] == "ab12"
    wl = parts["walls"]
    assert wl.header["compression"] == OpenEXR.ZIP_COMPRESSION and (wl.width(), wl.height()) == (7, 3)
    assert set(wl.channels) == {"total.R", "total.G", "total.B", "indirect.R", "indirect.G", "indirect.B"}
    assert wl.channels["total.G"].pixels.dtype == np.float32
    assert np.array_equal(wl.channels["indirect.B"].pixels, walls.indirect[..., 2])
    assert np.allclose(wl.header["wallVertices"], walls.vertices.ravel())
    assert np.array_equal(wl.header["wallFaces"], walls.faces.ravel().astype(float))


def raw_headers(path):
    """Attribute (name -> EXR type name) per part, parsed from the bytes as a browser reader must."""
    data = path.read_bytes()
    assert data[:4] == b"\x76\x2f\x31\x01", "EXR magic number"
    (version,) = struct.unpack_from("<I", data, 4)
    assert version & 0xFF == 2 and version & 0x1000, "version 2, multi-part bit set"
    pos, parts = 8, []
    while data[pos] != 0:  # an empty header ends the list
        attrs = {}
        while data[pos] != 0:
            name_end = data.index(b"\0", pos)
            type_end = data.index(b"\0", name_end + 1)
            (size,) = struct.unpack_from("<i", data, type_end + 1)
            attrs[data[pos:name_end].decode()] = data[name_end + 1 : type_end].decode()
            pos = type_end + 5 + size
        parts.append(attrs)
        pos += 1
    return parts


def test_attribute_types_on_disk_are_as_documented(written):
    grid_attrs, wall_attrs = raw_headers(written[0])
    expected = {"illumgridVersion": "int", "gridDims": "v3i", "gridOrigin": "v3f", "gridSpacing": "v3f",
                "volumeDims": "v3i", "volumeOrigin": "v3f", "volumeSpacing": "v3f", "isovalues": "floatvector",
                "scene": "string", "bake": "string", "name": "string", "channels": "chlist", "compression": "compression"}
    assert {k: grid_attrs.get(k) for k in expected} == expected
    assert {k: wall_attrs.get(k) for k in ("wallVertices", "wallNormals", "wallAlbedo", "wallFaces")} == dict.fromkeys(
        ("wallVertices", "wallNormals", "wallAlbedo", "wallFaces"), "floatvector")


def test_write_is_atomic_and_leaves_no_temporary(tmp_path, written):
    path, grid, walls, meta = written
    before = path.read_bytes()
    with pytest.raises(GridFileError):
        write_grid(path, grid, walls, {**meta, "isovalues": [0.5]})  # 3 wall rows for 1 isovalue
    assert path.read_bytes() == before, "a failed write must leave the old file whole"
    write_grid(path, grid, walls, meta)
    assert sorted(p.name for p in path.parent.iterdir()) == ["grid.exr"]


def test_non_finite_radiance_is_refused(tmp_path):
    grid, walls, meta = sample_bake(np.random.default_rng(0))
    bad = grid.total.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(GridFileError, match="non-finite"):
        write_grid(tmp_path / "g.exr", IlluminationGrid(bad, grid.indirect, grid.spec), walls, meta)


def test_radiance_beyond_half_range_is_clipped(tmp_path):
    grid, walls, meta = sample_bake(np.random.default_rng(0))
    hot = grid.total.copy()
    hot[0, 0, 0, :3] = 1e6
    got = read_grid(write_grid(tmp_path / "g.exr", IlluminationGrid(hot, grid.indirect, grid.spec), walls, meta))
    assert np.allclose(got.grid.total[0, 0, 0, :3], 65504.0)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "zero_header", "empty"])
def test_corrupt_file_raises_grid_file_error(written, damage):
    path = written[0]
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) - 60]
    elif damage == "garbage":
        data = bytearray(b"this is not an EXR file at all" * 10)
    elif damage == "zero_header":
        data[40:120] = bytes(80)
    else:
        data = bytearray()
    path.write_bytes(bytes(data))
    with pytest.raises(GridFileError):
        read_grid(path)


def test_missing_file_raises_grid_file_error(tmp_path):
    with pytest.raises(GridFileError, match="no grid file"):
        read_grid(tmp_path / "absent.exr")


def test_foreign_exr_raises_grid_file_error(tmp_path):
    path = tmp_path / "photo.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": np.zeros((4, 4, 3), np.float32)}).write(str(path))
    with pytest.raises(GridFileError, match="parts"):
        read_grid(path)
