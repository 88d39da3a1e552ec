"""The volume readers under hostile input: files read as the wrong format, headers with fuzzed
fields, truncated or random bytes. Every outcome is a valid volume or a `VolumeError`, within a
few seconds (a hang fails the test); a gzip bomb is refused while inflating, over HTTP too."""
from __future__ import annotations

import gzip
import io
import json
import struct
import zlib

import nibabel as nib
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from illumgrid.worker.formats import FORMATS, RawLayout, VolumeError
from tests.kit.support import FUZZ, TINY_SETTINGS, read_or_refuse


def volume_values() -> np.ndarray:
    return np.random.default_rng(3).normal(size=(5, 4, 3)).astype(np.float32)


def nrrd_bytes(values_zyx: np.ndarray, encoding: str = "raw") -> bytes:
    import nrrd

    buf = io.BytesIO()
    header = {"encoding": encoding, "space": "right-anterior-superior",
              "space directions": np.eye(3), "space origin": np.zeros(3)}
    nrrd.writer._write_header(buf, {**header, "type": "float", "dimension": 3,
                                    "sizes": list(values_zyx.T.shape), "endian": "little"})
    payload = values_zyx.T.tobytes(order="F")
    if encoding == "gzip":
        payload = gzip.compress(payload)
    return buf.getvalue() + payload


def nifti_bytes(values_zyx: np.ndarray, zipped: bool = False) -> bytes:
    img = nib.Nifti1Image(values_zyx.T, np.eye(4))
    raw = img.to_bytes()
    return gzip.compress(raw) if zipped else raw


def npy_bytes(values: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, values)
    return buf.getvalue()


GOOD = {"v.npy": npy_bytes(volume_values()), "v.nrrd": nrrd_bytes(volume_values()),
        "gz.nrrd": nrrd_bytes(volume_values(), "gzip"), "v.nii": nifti_bytes(volume_values()),
        "v.nii.gz": nifti_bytes(volume_values(), zipped=True),
        "v.raw": volume_values().tobytes()}
RAW = RawLayout(shape_xyz=(3, 4, 5), dtype="float32")


def test_the_good_files_read():
    for name, data in GOOD.items():
        assert read_or_refuse(data, None, name, raw=RAW if name.endswith(".raw") else None), name


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("name", list(GOOD))
def test_file_read_as_another_format_is_refused_or_read(name, fmt):
    raw = RAW if fmt == "raw" else None
    read_or_refuse(GOOD[name], fmt, name, raw=raw)


@FUZZ
@given(name=st.sampled_from(list(GOOD)), keep=st.floats(0, 1), tail=st.binary(max_size=64))
def test_truncated_files_are_refused_or_read(name, keep, tail):
    data = GOOD[name]
    data = data[: int(len(data) * keep)] + tail
    read_or_refuse(data, None, name, raw=RAW if name.endswith(".raw") else None)


@FUZZ
@given(data=st.binary(max_size=4096), suffix=st.sampled_from([".npy", ".nrrd", ".nii", ".nii.gz", ""]),
       magic=st.sampled_from([b"", b"\x93NUMPY", b"NRRD0004\n", b"\x1f\x8b\x08\x00", b"\x5c\x01\x00\x00"]))
def test_random_bytes_are_refused(data, suffix, magic):
    assert read_or_refuse(magic + data, None, f"x{suffix}") is None, "random bytes were read as a volume"


NRRD_FIELDS = {
    "type": st.sampled_from(["float", "double", "uchar", "short", "int", "int64", "block", "nope", ""]),
    "dimension": st.sampled_from(["3", "2", "4", "0", "-1", "99999999999", "x"]),
    "sizes": st.lists(st.integers(-3, 1 << 40), min_size=0, max_size=5).map(
        lambda v: " ".join(map(str, v))),
    "encoding": st.sampled_from(["raw", "gzip", "bzip2", "ascii", "hex", "zstd", ""]),
    "endian": st.sampled_from(["little", "big", "middle"]),
    "byte skip": st.sampled_from(["0", "-1", "7", "-5", str(1 << 40), "x"]),
    "line skip": st.sampled_from(["0", "3", "-2", str(1 << 40)]),
    "space directions": st.sampled_from(["(1,0,0) (0,1,0) (0,0,1)", "(0,0,0) (0,1,0) (0,0,1)",
                                         "none (0,1,0) (0,0,1)", "(nan,0,0) (0,1,0) (0,0,1)", "((("]),
    "spacings": st.sampled_from(["1 1 1", "0 1 1", "-1 2 3", "nan 1 1", "1e308 1e308 1e308", "a b c"]),
    "space origin": st.sampled_from(["(0,0,0)", "(inf,0,0)", "(1,2)", "nope"]),
    "data file": st.sampled_from(["/etc/passwd", "../../illumgrid.db", "LIST"]),
}


@FUZZ
@given(fields=st.dictionaries(st.sampled_from(list(NRRD_FIELDS)), st.none(), max_size=8).flatmap(
           lambda keys: st.fixed_dictionaries({k: NRRD_FIELDS[k] for k in keys})),
       payload=st.sampled_from(["values", "gzip", "random", "empty"]), junk=st.binary(max_size=256))
def test_nrrd_with_fuzzed_header_fields_is_refused_or_read(fields, payload, junk):
    base = {"type": "float", "dimension": "3", "sizes": "3 4 5", "encoding": "raw", "endian": "little"}
    header = "NRRD0004\n" + "".join(f"{k}: {v}\n" for k, v in {**base, **fields}.items()) + "\n"
    body = {"values": volume_values().tobytes(), "gzip": gzip.compress(volume_values().tobytes()),
            "random": junk, "empty": b""}[payload]
    read_or_refuse(header.encode() + body, "nrrd", "f.nrrd")


def nifti_header_with(**fields) -> bytes:
    """A NIfTI-1 header of the good volume with fields overwritten at their byte offsets."""
    raw = bytearray(nifti_bytes(volume_values())[:352])
    offsets = {"dim": (40, "<8h"), "datatype": (70, "<h"), "bitpix": (72, "<h"),
               "pixdim": (76, "<8f"), "vox_offset": (108, "<f"), "scl_slope": (112, "<f"),
               "scl_inter": (116, "<f"), "qform_code": (252, "<h"), "sform_code": (254, "<h"),
               "srow_x": (280, "<4f"), "sizeof_hdr": (0, "<i")}
    for key, value in fields.items():
        at, fmt = offsets[key]
        struct.pack_into(fmt, raw, at, *(value if isinstance(value, tuple) else (value,)))
    return bytes(raw)


SHORTS = st.integers(-32768, 32767)
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=32)


@FUZZ
@given(dim=st.tuples(st.integers(-2, 9), *[SHORTS] * 7), datatype=st.sampled_from(
           [2, 4, 8, 16, 32, 64, 128, 256, 512, 768, 1024, 1280, 1536, 1792, 2048, 2304, 0, 7, -1]),
       bitpix=SHORTS, vox_offset=FLOATS, slope=FLOATS, inter=FLOATS,
       pixdim=st.tuples(*[FLOATS] * 8), codes=st.tuples(st.integers(-1, 5), st.integers(-1, 5)),
       body=st.integers(0, 4096), zipped=st.booleans())
def test_nifti_with_fuzzed_header_fields_is_refused_or_read(dim, datatype, bitpix, vox_offset, slope,
                                                            inter, pixdim, codes, body, zipped):
    header = nifti_header_with(dim=dim, datatype=datatype, bitpix=bitpix, vox_offset=vox_offset,
                               scl_slope=slope, scl_inter=inter, pixdim=pixdim, qform_code=codes[0],
                               sform_code=codes[1])
    data = header + np.random.default_rng(body).normal(size=body // 4).astype(np.float32).tobytes()
    read_or_refuse(gzip.compress(data) if zipped else data, "nifti", "f.nii.gz" if zipped else "f.nii")


NPY_DESCR = st.sampled_from(["<f4", ">f8", "|u1", "<i2", ">i8", "|b1", "|O", "<c8", "V8", "<M8[s]",
                             "<U4", "S3", "f4", "{", "<f2", "<f16"])


@FUZZ
@given(descr=NPY_DESCR, fortran=st.sampled_from(["False", "True", "1", "None"]),
       shape=st.lists(st.integers(-2, 1 << 33), max_size=5), version=st.sampled_from([1, 2, 3, 9]),
       body=st.integers(0, 2048), hlen_delta=st.sampled_from([0, 0, 0, -7, 13, 1 << 20]))
def test_npy_with_fuzzed_header_is_refused_or_read(descr, fortran, shape, version, body, hlen_delta):
    text = f"{{'descr': '{descr}', 'fortran_order': {fortran}, 'shape': {tuple(shape)!r}, }}"
    text = text.ljust(((len(text) + 12) // 64 + 1) * 64 - 11) + "\n"
    size = "<H" if version == 1 else "<I"
    head = b"\x93NUMPY" + bytes([version, 0]) + struct.pack(size, max(0, len(text) + hlen_delta) % (
        1 << (16 if version == 1 else 32)))
    data = head + text.encode("latin-1") + bytes(range(256)) * (body // 256 + 1)
    read_or_refuse(data[: len(head) + len(text) + body], "npy", "f.npy")


@FUZZ
@given(shape=st.tuples(*[st.integers(-1, 1 << 22)] * 3), dtype=st.sampled_from(
           ["float32", "float64", "uint8", "int16", "uint16", "int32", "bool", "complex64", "object",
            "float16", "x", "V3", ">f4"]), order=st.sampled_from(["little", "big", "middle"]),
       nbytes=st.integers(0, 4096))
def test_raw_with_fuzzed_layout_is_refused_or_read(shape, dtype, order, nbytes):
    try:
        layout = RawLayout(shape_xyz=shape, dtype=dtype, byte_order=order)
    except VolumeError:
        return
    data = np.random.default_rng(nbytes).integers(0, 255, nbytes, dtype=np.uint8).tobytes()
    read_or_refuse(data, "raw", "f.raw", raw=layout)


# --- a gzip bomb over HTTP ---------------------------------------------------------------------

def test_gzip_bomb_upload_is_refused_while_inflating(tmp_path):
    from tests.kit.servers import start_server

    comp = zlib.compressobj(9, zlib.DEFLATED, zlib.MAX_WBITS | 16)
    bomb = b"".join([comp.compress(bytes(1 << 20)) for _ in range(512)] + [comp.flush()])  # 512 MiB
    header = (b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 64 64 64\nencoding: gzip\n"
              b"byte skip: -1\n\n")
    s = start_server(tmp_path / "data", workers=0, max_upload_bytes=4 << 20, log_dir=tmp_path)
    try:
        with s.client() as c:
            r = c.post("/jobs", files={"file": ("bomb.nrrd", header + bomb)},
                       data={"settings": json.dumps(TINY_SETTINGS)})
            assert r.status_code == 413, r.text
            assert "expands past the limit" in r.json()["detail"], r.text
            assert c.get("/healthz").status_code == 200
        status = open(f"/proc/{s.proc.pid}/status").read()
        peak_kib = int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmHWM")))
        assert peak_kib < 400 << 10, f"the server's peak memory was {peak_kib >> 10} MiB: it inflated the bomb"
    finally:
        s.stop()
