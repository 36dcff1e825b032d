"""The stream format: records, framing, checksums, index and the scan fallback."""

from __future__ import annotations

import io
import re
import struct
import zlib
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch

from nfcodec.coding import contexts, entropy, step_code, step_size
from nfcodec.errors import CorruptRecordError, NotAStreamError, TruncatedStreamError, UnsupportedVersionError
from nfcodec.format import (
    Architecture,
    Coding,
    Header,
    IFrame,
    LatentArchitecture,
    PFrame,
    StepCodes,
    StreamReader,
    StreamWriter,
    features,
)
from nfcodec.format.framing import FOOTER, MAGIC, PREAMBLE, pack_record, parse_head
from nfcodec.format.legacy import decode_tensor
from nfcodec.testing import body_of, fake_head, records

GOLDEN = Path(__file__).resolve().parent / "golden"
ARCH = Architecture(frequencies=2, hidden_width=4, hidden_layers=1)
#: A version 2 header (float32 tensors): the tests of the msgpack-map records of versions 1 and 2.
HEADER = Header(width=8, height=6, fps=(25, 1), mode="sequential", rank=2, architecture=ARCH, coding=Coding(),
                encoder="golden")
#: The step codes of make_v3_stream's I-frame weights and of its P-frames' factors B.
CODES = (step_code(2**-6), step_code(0.01))
#: A version 5 stream's header (the frequency MLP), its records' step codes given once.
V5 = Header(width=8, height=6, fps=(30000, 1001), mode="sequential", rank=2, architecture=ARCH, encoder="test",
            steps=StepCodes((CODES[0],) * 2, (CODES[0],) * 2 + (CODES[1],) * 2))


def _rng_layers(rng, shapes):
    return [rng.standard_normal(shape).astype(np.float32) for shape in shapes]


def golden(name: str) -> tuple[bytes, StreamReader]:
    """The golden stream ``name`` (tests/format/golden) and a reader of it."""
    data = (GOLDEN / f"{name}.nfv").read_bytes()
    return data, StreamReader(io.BytesIO(data), name)


def tensor_map(array: np.ndarray, dtype: str = "float32", codec: str | None = None) -> dict:
    """A version 1 or 2 tensor map of ``array`` stored as ``dtype`` (``deflate``d with ``codec``)."""
    data = np.ascontiguousarray(array, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()
    obj = {"dtype": dtype, "shape": list(array.shape), "data": data}
    if codec is not None:
        obj.update(codec=codec, data=zlib.compress(data, 9, wbits=-15))
    return obj


def make_stream(frames: int = 4, close: bool = True) -> tuple[bytes, list]:
    """A small valid version 5 stream: an I-frame, then P-frames each on the previous one,
    and the records as a reader decodes them."""
    rng = np.random.default_rng(0)
    shapes = ARCH.layer_shapes()
    written = [IFrame(0, _rng_layers(rng, shapes))]
    for k in range(1, frames):
        written.append(PFrame(k, k - 1, 2, _rng_layers(rng, [(2, i) for _, i in shapes]),
                              [0.1 * b for b in _rng_layers(rng, [(o, 2) for o, _ in shapes])]))
    buffer = io.BytesIO()
    writer = StreamWriter(buffer, V5)
    stored = [writer.write_frame(record)[1] for record in written]
    if close:
        writer.close()
    return buffer.getvalue(), stored


def test_architecture_shapes_put_bias_last():
    assert ARCH.encoded_features == 8
    assert ARCH.layer_shapes() == [(4, 9), (3, 5)]
    assert ARCH.parameter_count() == 4 * 9 + 3 * 5


def test_round_trip_through_the_index():
    data, records = make_stream()
    reader = StreamReader(io.BytesIO(data), "mem")
    assert reader.complete
    assert reader.header == V5
    assert [(e.frame, e.kind, e.ref) for e in reader.entries] == [(0, "iframe", None), (1, "pframe", 0),
                                                                (2, "pframe", 1), (3, "pframe", 2)]
    for record in records:
        back = reader.read_frame(record.frame)
        assert type(back) is type(record)
        for name in ("matrices",) if isinstance(record, IFrame) else ("lora_A", "lora_B"):
            for a, b in zip(getattr(back, name), getattr(record, name)):
                np.testing.assert_array_equal(a, b)


def test_stream_starts_with_magic_and_version_and_ends_with_footer():
    data, _ = make_stream()
    assert data[:8] == MAGIC and struct.unpack("<I", data[8:12]) == (5,)
    offset, magic = FOOTER.unpack(data[-FOOTER.size:])
    assert magic == b"NFVINDEX"
    assert data[offset:offset + 4] == b"NFRC"


def test_index_entries_point_at_their_records():
    data, _ = make_stream()
    reader = StreamReader(io.BytesIO(data), "mem")
    for entry in reader.entries:
        length, _, head = parse_head(data[entry.offset:entry.offset + 12], 5)
        assert data[entry.offset:entry.offset + 4] == b"NFRC" and head + length == entry.size


def test_unfinished_stream_is_read_by_scanning():
    data, _ = make_stream(close=False)
    reader = StreamReader(io.BytesIO(data), "mem")
    assert not reader.complete
    assert len(reader.entries) == 4
    complete = StreamReader(io.BytesIO(make_stream()[0]), "mem")
    assert reader.entries == complete.entries


def test_stream_cut_inside_a_record_keeps_the_frames_before():
    data, _ = make_stream(close=False)
    reader = StreamReader(io.BytesIO(data), "mem")
    cut = reader.entries[2].offset + 10
    partial = StreamReader(io.BytesIO(data[:cut]), "mem")
    assert [e.frame for e in partial.entries] == [0, 1]


def test_bad_magic_is_not_a_stream():
    with pytest.raises(NotAStreamError, match="not an .nfv stream"):
        StreamReader(io.BytesIO(b"RIFF\x00\x00\x00\x00WAVEfmt "), "x.wav")
    with pytest.raises(NotAStreamError):
        StreamReader(io.BytesIO(b""), "empty")


def test_unsupported_version():
    data = bytearray(make_stream()[0])
    data[8:12] = struct.pack("<I", 99)
    with pytest.raises(UnsupportedVersionError, match="version 99"):
        StreamReader(io.BytesIO(bytes(data)), "mem")


def test_checksum_mismatch_names_the_frame():
    data = bytearray(make_stream()[0])
    entry = StreamReader(io.BytesIO(bytes(data)), "mem").entries[2]
    data[entry.offset + entry.size - 3] ^= 0x01
    reader = StreamReader(io.BytesIO(bytes(data)), "mem")
    with pytest.raises(CorruptRecordError, match="frame 2.*checksum"):
        reader.read_frame(2)


def test_truncated_header():
    data = make_stream()[0]
    with pytest.raises(TruncatedStreamError):
        StreamReader(io.BytesIO(data[:PREAMBLE.size + 20]), "mem")


def test_tensor_maps_and_float16():
    array = np.arange(6, dtype=np.float32).reshape(2, 3) / 7
    np.testing.assert_array_equal(decode_tensor(tensor_map(array), "t"), array)
    half = decode_tensor(tensor_map(array, "float16"), "t")
    np.testing.assert_allclose(half, array, atol=1e-3)


@pytest.mark.parametrize(
    "tensor",
    [
        {"dtype": "float64", "shape": [1], "data": b"\x00" * 8},
        {"dtype": "float32", "shape": [2, 2], "data": b"\x00" * 12},
        {"dtype": "float32", "shape": [-1], "data": b""},
        {"dtype": "float32", "shape": [1 << 20, 1 << 20], "data": b""},
        {"dtype": "float32", "shape": "2", "data": b"\x00" * 8},
        {"dtype": "float32", "shape": [1], "data": "text"},
        [1, 2, 3],
    ],
)
def test_malformed_tensors_are_rejected(tensor):
    with pytest.raises(CorruptRecordError):
        decode_tensor(tensor, "t")


def v2_body(frame: int) -> dict:
    """The map body of ``frame`` of the golden version 2 stream of float32 tensors (its header :data:`HEADER`)."""
    data, reader = golden("v2_mlp_float32")
    assert reader.header == HEADER
    return body_of(data, records(data)[frame + 1])


def test_record_with_wrong_shapes_is_rejected():
    body = dict(v2_body(0), layers=[tensor_map(np.zeros((4, 9))), tensor_map(np.zeros((3, 4)))])
    with pytest.raises(CorruptRecordError, match="shape"):
        IFrame.from_body(body, HEADER, "frame 0", 2)


def test_non_finite_weights_are_rejected():
    body = dict(v2_body(0), layers=[tensor_map(np.full((4, 9), np.nan)), tensor_map(np.zeros((3, 5)))])
    with pytest.raises(CorruptRecordError, match="finite"):
        IFrame.from_body(body, HEADER, "frame 0", 2)


def test_pframe_reference_must_be_earlier():
    body = v2_body(1)
    PFrame.from_body(body, HEADER, "frame 1", 2)  # intact
    body["ref"] = 1
    with pytest.raises(CorruptRecordError, match="ref"):
        PFrame.from_body(body, HEADER, "frame 1", 2)


def test_garbage_body_is_a_damaged_record():
    header = pack_record(V5.to_body())
    junk = b"\xc1\xc1\xc1"
    record = fake_head(5, len(junk), zlib.crc32(junk)) + junk
    reader = StreamReader(io.BytesIO(PREAMBLE.pack(MAGIC, 5) + header + record), "mem")
    assert reader.entries == [] and "msgpack" in reader.note
    with pytest.raises(CorruptRecordError, match="msgpack"):
        StreamReader(io.BytesIO(PREAMBLE.pack(MAGIC, 5) + record), "mem")


def test_bodies_are_plain_msgpack():
    data, _ = make_stream(1)
    length, _, head = parse_head(data[PREAMBLE.size:PREAMBLE.size + 12], 5)
    start = PREAMBLE.size + head
    body = msgpack.unpackb(data[start:start + length])
    assert body["type"] == "header" and body["fps"] == [30000, 1001]


def test_deflated_data_must_inflate_to_exactly_the_declared_size():
    obj = tensor_map(np.ones((4, 4)), codec="deflate")
    bomb = dict(obj, data=zlib.compress(b"\0" * (1 << 24), 9, wbits=-15))
    with pytest.raises(CorruptRecordError, match="inflate to exactly 64 bytes"):
        decode_tensor(bomb, "t")
    with pytest.raises(CorruptRecordError, match="deflate"):
        decode_tensor(dict(obj, data=obj["data"][:-2]), "t")
    with pytest.raises(CorruptRecordError, match="codec"):
        decode_tensor(dict(obj, codec="lz4"), "t")
    with pytest.raises(CorruptRecordError, match="scale"):
        decode_tensor(dict(int8_tensor([[1, 1], [1, 1]], [1.0, 1.0]), scale=b"\0" * 4), "t")


def test_version_1_streams_still_read():
    _, reader = golden("v1_mlp")
    assert reader.version == 1 and reader.header.coding == Coding("float16", "float16", None)
    assert reader.read_frame(1).lora_A[0].dtype == np.float32


def with_header(body: dict, version: int = 2) -> bytes:
    """A stream of preamble ``version``, header ``body`` and the frames of the golden version 2 stream (no index)."""
    data, _ = golden("v2_mlp_float32")
    spans = records(data)
    payload = msgpack.packb(body, use_bin_type=True)
    head = PREAMBLE.pack(MAGIC, version) + fake_head(version, len(payload), zlib.crc32(payload)) + payload
    return head + data[spans[1][0]:spans[-1][0]]


@pytest.mark.parametrize("key,value", [("in_features", 1), ("in_features", 3), ("out_features", 1),
                                       ("out_features", 4), ("in_features", True)])
def test_only_xy_to_rgb_fields_open(key, value):
    body = HEADER.to_body()
    body["architecture"] = dict(body["architecture"], **{key: value})
    with pytest.raises(CorruptRecordError, match=f"header at byte 12, architecture: expected '{key}' [23] "):
        StreamReader(io.BytesIO(with_header(body)), "mem")


def test_a_version_1_preamble_needs_the_version_1_header():
    with pytest.raises(CorruptRecordError, match="no 'coding' in a version 1 header"):
        StreamReader(io.BytesIO(with_header(HEADER.to_body(), version=1)), "mem")
    both = dict(HEADER.to_body(), dtype="float32")
    with pytest.raises(CorruptRecordError, match="no 'coding' in a version 1 header"):
        StreamReader(io.BytesIO(with_header(both, version=1)), "mem")


def test_a_version_2_preamble_needs_the_version_2_header():
    v1 = dict(HEADER.to_body(), dtype="float32")
    del v1["coding"]
    with pytest.raises(CorruptRecordError, match="no 'dtype' in a version 2 header"):
        StreamReader(io.BytesIO(with_header(v1, version=2)), "mem")
    del v1["dtype"]
    with pytest.raises(CorruptRecordError, match="'coding' in a version 2 header"):
        StreamReader(io.BytesIO(with_header(v1, version=2)), "mem")


def test_a_nil_codec_means_uncompressed():
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    obj = tensor_map(array)
    np.testing.assert_array_equal(decode_tensor(dict(obj, codec=None), "t"), array)


def test_a_repeat_has_empty_factor_lists():
    shapes = ARCH.layer_shapes()
    body = v2_body(3)
    assert body["rank"] == 0 and body["lora_A"] == [] and body["lora_B"] == []
    back = PFrame.from_body(body, HEADER, "frame 3", 2)
    assert back.rank == 0 and [a.shape for a in back.lora_A] == [(0, i) for _, i in shapes]
    zero_size = dict(body, lora_A=[tensor_map(np.zeros((0, i))) for _, i in shapes],
                     lora_B=[tensor_map(np.zeros((o, 0))) for o, _ in shapes])
    with pytest.raises(CorruptRecordError, match="empty factor lists for rank 0"):
        PFrame.from_body(zero_size, HEADER, "frame 3", 2)


def test_zero_row_factors_are_rejected_at_rank_one_and_above():
    body = v2_body(1)
    body["lora_A"][0] = tensor_map(np.zeros((0, 9)))
    with pytest.raises(CorruptRecordError, match=r"lora_A\[0\]: expected shape \[2, 9\], got \[0, 9\]"):
        PFrame.from_body(body, HEADER, "frame 1", 2)


@pytest.mark.parametrize("change", [{"mode": "bidirectional"}, {"mode": None},
                                    {"coding": {"iframe": "int9", "pframe": "int6", "codec": "deflate"}},
                                    {"coding": {"iframe": "int8", "pframe": "bfloat16", "codec": None}},
                                    {"coding": {"iframe": "int8", "pframe": "int6", "codec": "zstd"}}])
def test_mode_and_coding_must_be_listed_values(change):
    body = dict(HEADER.to_body(), **change)
    with pytest.raises(CorruptRecordError, match="mode in|tensor format|codec nil"):
        Header.from_body(body, "header", version=2)


def test_deflated_data_must_end_at_its_final_block():
    obj = tensor_map(np.ones((4, 4)), codec="deflate")
    np.testing.assert_array_equal(decode_tensor(obj, "t"), np.ones((4, 4), np.float32))
    with pytest.raises(CorruptRecordError, match="inflate to exactly 64 bytes"):
        decode_tensor(dict(obj, data=obj["data"] + b"\0"), "t")  # a byte after the final block
    flushed = zlib.compressobj(9, zlib.DEFLATED, -15)
    unfinished = flushed.compress(np.ones((4, 4), "<f4").tobytes()) + flushed.flush(zlib.Z_SYNC_FLUSH)
    assert len(zlib.decompressobj(-15).decompress(unfinished)) == 64
    with pytest.raises(CorruptRecordError, match="inflate to exactly 64 bytes"):
        decode_tensor(dict(obj, data=unfinished), "t")  # all 64 bytes, but no final block


def int8_tensor(q: list[list[int]], scale: list[float], axis: int = 0) -> dict:
    """An int8 tensor map of elements ``q`` with float32 ``scale`` along ``axis``."""
    return {"dtype": "int8", "shape": [len(q), len(q[0])], "data": np.array(q, np.int8).tobytes(),
            "scale": np.array(scale, "<f4").tobytes(), "scale_axis": axis}


def test_int8_accepts_negative_and_zero_scales_and_minus_128():
    decoded = decode_tensor(int8_tensor([[-128, 1], [127, -1], [5, -128]], [-0.5, 2.0, 0.0]), "t")
    np.testing.assert_array_equal(decoded, np.array([[64.0, -0.5], [254.0, -2.0], [0.0, 0.0]], np.float32))


@pytest.mark.parametrize("change,message", [
    ({"scale": None}, "needs scale bytes and a scale_axis"),
    ({"scale_axis": None}, "needs scale bytes and a scale_axis"),
    ({"scale_axis": -1}, "needs scale bytes and a scale_axis"),
    ({"scale_axis": 2}, "needs scale bytes and a scale_axis"),
    ({"scale_axis": True}, "needs scale bytes and a scale_axis"),
    ({"scale_axis": False}, "needs scale bytes and a scale_axis"),
    ({"scale": np.array([1.0, np.inf], "<f4").tobytes()}, "scales must be finite"),
    ({"scale": np.array([1.0], "<f4").tobytes()}, "2 scales need 8 bytes"),
])
def test_int8_needs_a_valid_scale_and_axis(change, message):
    obj = {k: v for k, v in dict(int8_tensor([[1, 2], [3, 4]], [1.0, 1.0]), **change).items() if v is not None}
    with pytest.raises(CorruptRecordError, match=message):
        decode_tensor(obj, "t")


def test_int8_values_that_overflow_float32_are_rejected():
    big = float(np.finfo(np.float32).max)
    assert decode_tensor(int8_tensor([[1, 0], [-1, 0]], [big, 1.0]), "t")[0, 0] == np.float32(big)
    with pytest.raises(CorruptRecordError, match="must be finite in float32"):
        decode_tensor(int8_tensor([[2, 0], [1, 0]], [big, 1.0]), "t")  # 2 x 3.4e38 is finite, but not in float32
    with pytest.raises(CorruptRecordError, match="must be finite in float32"):
        decode_tensor(int8_tensor([[1, 0], [-128, 0]], [1.0, -big]), "t")



# -- SPEC.md section 3: a decoder written from the text agrees with nfcodec's --------------


@pytest.mark.parametrize("width,height", [(32, 24), (128, 72), (333, 777), (7, 3), (1, 1), (32768, 2)])
def test_spec_coordinate_arithmetic_is_the_reference_bit_for_bit(width, height):
    from nfcodec.field import frame_extent, pixel_grid
    from nfcodec.testing import spec_axis

    extent = frame_extent(width, height)
    for w, h in [(width, height), (2 * width + 1, height // 2 + 1)]:
        grid = pixel_grid(w, h, extent).numpy()
        assert grid[:w, 0].tobytes() == spec_axis(w, extent[0]).tobytes()
        assert grid[::w, 1].tobytes() == spec_axis(h, extent[1]).tobytes()


def test_a_decoder_written_from_the_spec_renders_within_the_stated_tolerance(tiny_stream):
    _decodes_as_the_spec_says(tiny_stream)


def test_a_decoder_written_from_the_spec_renders_latent_fields_within_the_stated_tolerance(latent_stream):
    _decodes_as_the_spec_says(latent_stream)


def _decodes_as_the_spec_says(tiny_stream) -> None:
    """SpecStream's matrices within an ulp of nfcodec's (plus 4 per P-frame moved in binary64 where
    SPEC.md's section 4.1 applies); its pixels within one level on <= 0.1 %.

    An ulp of the largest value the matrix has held so far in the stream: rounding errors scale
    with the values a chain adds and moves, and a matrix can cancel to almost nothing (a 1 x 1
    grid whose update undoes its reference) while carrying the error of the larger ones."""
    import nfcodec
    from nfcodec.testing import SpecStream, spec_render

    differing = pixels = 0
    spec = SpecStream(tiny_stream.read_bytes())
    with nfcodec.open(tiny_stream, device="cpu") as stream:
        assert len(spec.frames) == len(stream)
        largest = [0.0] * len(spec.weights(0))
        for k in range(len(stream)):
            ours = spec.weights(k)
            for i, (mine, theirs) in enumerate(zip(ours, stream.weights(k))):
                theirs = theirs.numpy()
                largest[i] = max(largest[i], float(np.abs(theirs).max()))
                ulp = np.spacing(np.float32(largest[i])) * (1 + (4 * k if spec.motion else 0))
                assert np.abs(mine - theirs).max() <= ulp, f"frame {k}, matrix {i}"
            for size in [(stream.width, stream.height), (2 * stream.width, 2 * stream.height),
                         (stream.width // 2, stream.height // 2)]:
                delta = np.abs(spec_render(stream.header, ours, *size).astype(int) - stream.frame(k, size).astype(int))
                assert delta.max() <= 1, f"frame {k} at {size}"
                differing += int((delta.max(axis=2) > 0).sum())
                pixels += size[0] * size[1]
    assert differing <= pixels // 1000


# -- version 3: compact records, entropy-coded tensors ----------------------------------

#: A version 3 or 4 header: no step codes, each record has its own priors.
V3 = replace(V5, steps=None)


def make_v3_stream(frames: int = 4, repeats: int = 2, header: Header = V5) -> tuple[bytes, list]:
    """A valid version 5 stream of the frequency MLP: an I-frame, P-frames on the previous frame,
    then rank-0 repeats."""
    rng = np.random.default_rng(1)
    shapes = ARCH.layer_shapes()
    codes = CODES
    records = [IFrame(0, [0.3 * t for t in _rng_layers(rng, shapes)], [codes[0]] * len(shapes))]
    for k in range(1, frames):
        factors = _rng_layers(rng, [(2, i) for _, i in shapes] + [(o, 2) for o, _ in shapes])
        records.append(PFrame(k, k - 1, 2, factors[:2], [0.05 * b for b in factors[2:]], [codes[0]] * 2 + [codes[1]] * 2))
    records += [PFrame(k, k - 1, 0, [], []) for k in range(frames, frames + repeats)]
    return _written(header, records), records


def _written(header: Header, records: list) -> bytes:
    """The whole stream of ``records`` under ``header``."""
    buffer = io.BytesIO()
    writer = StreamWriter(buffer, header)
    for record in records:
        writer.write_frame(record)
    writer.close()
    return buffer.getvalue()


@pytest.mark.parametrize("name", ["v3_mlp", "v4_mlp", "v4_latent"])
def test_versions_3_and_4_store_each_tensor_rounded_to_the_grid_of_its_own_step(name):
    data, reader = golden(name)
    assert reader.complete and reader.header.steps is None
    for k in range(3):
        record = reader.read_frame(k)
        stored = record.matrices if isinstance(record, IFrame) else [*record.lora_A, *record.lora_B]
        half = len(stored) // 2
        assert record.steps == ([24] * len(stored) if k == 0 else [24] * half + [29] * half)  # make_golden's codes
        for got, code in zip(stored, record.steps):
            assert got.dtype == np.float32 and (got / step_size(code) == np.rint(got / step_size(code))).all()
    assert reader.read_frame(3).rank == 0 and reader.read_frame(3).ref == 2


def test_the_latent_field_needs_version_4():
    from nfcodec.format import LatentArchitecture

    latent = replace(V3, architecture=LatentArchitecture(levels=3, hidden_width=4, hidden_layers=1))
    assert Header.from_body(latent.to_body(), "header", version=4) == latent
    with pytest.raises(CorruptRecordError, match="encoding 'frequency' \\(version 3 has no other\\)"):
        Header.from_body(latent.to_body(), "header", version=3)


def test_a_repeat_costs_at_most_16_bytes_with_its_framing():
    for data in (golden("v3_mlp")[0], make_v3_stream()[0]):
        reader = StreamReader(io.BytesIO(data), "mem")
        assert all(e.size <= 16 for e in reader.entries if e.kind == "pframe" and reader.read_frame(e.frame).rank == 0)
    assert len(pack_record(PFrame(65535, 65534, 0, [], []).to_body(V5))) <= 16


@pytest.mark.parametrize("peak, decay", [(1, 0), (1, 255), (5, 128), (300, 250), (1 << 15, 255)])
def test_prior_frequencies_are_positive_symmetric_and_sum_to_2_24(peak, decay):
    from nfcodec.coding.entropy import frequencies

    f = frequencies(peak, decay)
    assert len(f) == 2 * peak + 1 and f.sum() == 1 << 24 and f.min() >= 1
    np.testing.assert_array_equal(f, f[::-1])
    assert f[peak] == f.max()


def _coded_pframe(version: int) -> tuple[list, Header]:
    """Frame 1's body: of the golden version 3 stream (each tensor its own prior) or of a version 5 one."""
    data, reader = golden("v3_mlp") if version == 3 else (make_v3_stream()[0], None)
    return body_of(data, records(data)[2]), V5 if reader is None else reader.header


@pytest.mark.parametrize("damage", [
    lambda b: b[:5] + [b[5][:-4]],                          # a word short
    lambda b: b[:5] + [b[5] + b"\x07\x00\x00\x00"],         # a word more
    lambda b: b[:5] + [b[5] + b"\x00\x00\x00\x00"],         # ends in a zero word
    lambda b: b[:5] + [b[5][:-1]],                          # not whole words
    lambda b: b[:5] + [bytes(range(40))],                   # other words
    lambda b: b[:5] + [b""],                                # no code
    lambda b: b[:4] + [b[4][:-1], b[5]],                    # priors cut short
    lambda b: b[:4] + [b[4] + b"\x00", b[5]],               # a prior too many
    lambda b: b[:4] + [b"\x10\xff\xff\x7f\x01" * 4, b[5]],  # peaks above 2^15
    lambda b: b[:4] + [b"\x10\xff\xff\xff\xff", b[5]],      # a LEB128 peak of 5 bytes
    lambda b: b[:4] + ["priors", b[5]],                     # not bin
    lambda b: b[:3] + [3] + b[4:],                          # rank above the header's
    lambda b: b[:2] + [0] + b[3:],                          # a reference distance of 0
    lambda b: b[:2] + [9] + b[3:],                          # a reference before frame 0
    lambda b: b[:3] + [0] + b[4:],                          # rank 0 with factors
    lambda b: b[:4],                                        # rank 2 without factors
])
def test_hostile_coded_pframes_are_corrupt_records(damage):
    body, header = _coded_pframe(3)
    PFrame.from_body(body, header, "frame 1", 3)  # intact
    with pytest.raises(CorruptRecordError, match="frame 1"):
        PFrame.from_body(damage(body), header, "frame 1", 3)


@pytest.mark.parametrize("damage", [
    lambda b: b[:4] + [b[4][:-1], b[5]],                    # a decay short
    lambda b: b[:4] + [b[4] + b"\x00", b[5]],               # a decay too many
    lambda b: b[:4] + [b"\x00" + b[4][1:], b[5]],           # peak 0 with decays
    lambda b: b[:4] + [b"\x00", b[5]],                      # peak 0 with coded data
    lambda b: b[:4] + [b"\x81\x80\x04" + b[4][1:], b[5]],   # a peak above 2^15
    lambda b: b[:4] + [b"\xff\xff\xff\xff\x01", b[5]],      # a LEB128 peak of 5 bytes
    lambda b: b[:4] + [b"", b[5]],                          # no peak
    lambda b: b[:5] + [b[5][:-4]],                          # a word short
    lambda b: b[:5] + [b[5] + b"\x07\x00\x00\x00"],         # a word more
])
def test_hostile_version_5_priors_are_corrupt_records(damage):
    body, _ = _coded_pframe(5)
    PFrame.from_body(body, V5, "frame 1", 5)  # intact
    with pytest.raises(CorruptRecordError, match="frame 1"):
        PFrame.from_body(damage(body), V5, "frame 1", 5)


def test_version_5_codes_every_record_on_the_header_steps_under_one_peak():
    """A peak and one decay per tensor, the step codes given once, in the header."""
    from nfcodec.coding.leb128 import read_leb128

    data, written = make_v3_stream(header=V5)
    reader = StreamReader(io.BytesIO(data), "mem")
    assert struct.unpack("<I", data[8:12]) == (5,)
    assert reader.complete and reader.header == V5 and reader.header.version == 5
    for record in written[:4]:
        back = reader.read_frame(record.frame)
        if isinstance(record, IFrame):
            stored, original, steps = back.matrices, record.matrices, V5.steps.iframe
        else:
            stored, original, steps = [*back.lora_A, *back.lora_B], [*record.lora_A, *record.lora_B], V5.steps.pframe
        assert back.steps == list(steps)
        for got, want, code in zip(stored, original, steps):
            np.testing.assert_array_equal(got, np.rint(want / step_size(code)).astype(np.float32) * step_size(code))
        priors = body_of(data, records(data)[record.frame + 1])[-2]
        peak, offset = read_leb128(priors, 0, 3, "priors")
        assert peak > 0 and len(priors) == offset + len(steps)
    with pytest.raises(ValueError, match="differ from the stream's"):
        IFrame(0, written[0].matrices, [CODES[1]] * 2).to_body(V5)
    with pytest.raises(ValueError, match="writes versions 5 and 14 only"):
        StreamWriter(io.BytesIO(), V3)


def test_the_spec_decoder_reads_version_5_as_the_reader_does():
    """SpecStream's own shared priors parsing gives the reader's tensors: the I-frame's weights,
    then each P-frame's sum, exactly (the golden streams hold the other versions)."""
    from nfcodec.testing import SpecStream

    data, _ = make_v3_stream(header=V5)
    reader, spec = StreamReader(io.BytesIO(data), "mem"), SpecStream(data)
    weights = [w.copy() for w in reader.read_frame(0).matrices]
    for k in range(len(reader.entries)):
        record = reader.read_frame(k)
        if k and record.rank:
            weights = [w + (b @ a) / np.float32(record.rank) for w, a, b in zip(weights, record.lora_A, record.lora_B)]
        for mine, theirs in zip(spec.weights(k), weights):
            np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-6)


def test_a_hostile_version_5_iframe_is_a_corrupt_record():

    data, _ = make_v3_stream(header=V5)
    body = body_of(data, records(data)[1])  # frame 0
    IFrame.from_body(body, V5, "frame 0", 5)  # intact
    for damaged in (body[:2] + [body[2] + b"\x01", body[3]], body[:2] + [list(body[2]), body[3]]):
        with pytest.raises(CorruptRecordError, match="frame 0"):
            IFrame.from_body(damaged, V5, "frame 0", 5)


@pytest.mark.parametrize("steps, message", [
    (None, "'steps' in a version 5 header"),
    ({"iframe": [24], "pframe": [24] * 4}, "'iframe' as 2 step codes"),
    ({"iframe": [24, 24], "pframe": [24, 24, 256, 29]}, "'pframe' as 4 step codes in \\[0, 255\\]"),
    ([24, 24], "a steps map"),
])
def test_a_version_5_header_needs_its_step_codes(steps, message):
    body = V5.to_body()
    if steps is None:
        del body["steps"]
    else:
        body["steps"] = steps
    with pytest.raises(CorruptRecordError, match=message):
        Header.from_body(body, "header", version=5)
    assert Header.from_body(body, "header", version=4).steps is None  # an unknown key before version 5


def test_a_version_3_header_caps_the_values_of_a_frame():
    wide = Header(8, 6, (1, 1), "sequential", 2, Architecture(frequencies=2, hidden_width=4096, hidden_layers=2))
    with pytest.raises(CorruptRecordError, match="at most 16777216 values a frame"):
        Header.from_body(wide.to_body(), "header", version=3)
    ranked = Header(8, 6, (1, 1), "sequential", 4096, Architecture(frequencies=2, hidden_width=1024, hidden_layers=2))
    with pytest.raises(CorruptRecordError, match="at most 16777216 values a frame"):
        Header.from_body(ranked.to_body(), "header", version=3)


@pytest.mark.parametrize("head, error", [
    (b"NFRC\x80\x80\x80\x80\x01", CorruptRecordError),  # a 5-byte length
    (b"NFRC\x80\x80", TruncatedStreamError),            # the file ends inside the length
    (b"NFRC\x05\x00\x00", TruncatedStreamError),        # ... inside the checksum
    (b"NFRC\x05\x00\x00\x00\x00ab", TruncatedStreamError),
])
def test_version_3_record_heads_are_checked(head, error):
    from nfcodec.testing import records

    data, _ = make_v3_stream()
    offset = sum(records(data)[0])
    reader = StreamReader(io.BytesIO(data[:offset] + head), "mem")  # no index: a scan finds no frame
    assert len(reader.entries) == 0 and not reader.complete
    with pytest.raises(error):
        reader._read_record(offset, "frame 0")


def test_record_bytes_split_every_byte_of_a_record():
    data, _ = make_v3_stream()
    reader = StreamReader(io.BytesIO(data), "mem")
    for entry in reader.entries:
        split = reader.record_bytes(entry.frame)
        assert sum(split.values()) == entry.size and split["framing"] == 9
        assert (split["payload"] > 0) == (entry.frame < 4)
    _, reader = golden("v2_mlp_float32")
    split = reader.record_bytes(1)
    assert split["framing"] == 12 and split["scales"] == 0 and split["payload"] == 4 * (2 * 9 + 2 * 5 + 4 * 2 + 3 * 2)


# -- versions 6 and 7: motion for the latent-grid field ------------------------------------

MOVING = LatentArchitecture(levels=2, hidden_width=4, hidden_layers=1, motion_block=4)
#: A version 12 stream of 8 x 6 pixels: grids of 6 x 8 and 3 x 4, a motion grid of (2 x 2) x 2, a
#: P-frame residual of grid 0 on a step of 2^-5.
V7 = Header(width=8, height=6, fps=(25, 1), mode="sequential", rank=2, architecture=MOVING, encoder="test",
            steps=StepCodes((CODES[0],) * 4, (step_code(2**-3),) + (CODES[0],) * 4 + (CODES[1],) * 4
                            + (step_code(2**-5),)))
#: V7 as a version 11 stream's header: no step code for a residual.
V11 = replace(V7, steps=replace(V7.steps, pframe=V7.steps.pframe[:-1]))


def make_moving_stream() -> tuple[bytes, list]:
    """An I-frame, two moving P-frames on the previous frame (the first with a residual of grid 0,
    the second with an all-zero one), and a rank-0 repeat."""
    rng = np.random.default_rng(6)
    shapes = MOVING.matrix_shapes(8, 6)
    records = [IFrame(0, [0.3 * t for t in _rng_layers(rng, shapes)])]
    for k in (1, 2):
        factors = _rng_layers(rng, MOVING.factor_shapes(2, 8, 6))
        motion = rng.normal(0, 1.5, MOVING.motion_shape(8, 6)).astype(np.float32)
        residual = np.zeros(shapes[0], np.float32)
        if k == 1:  # a draw whose damaged forms the coder's end state finds (as most, not all, are: the CRC finds all)
            residual[2:4, 3:6] = np.random.default_rng(1).integers(-4, 5, (2, 3)) * 2.0**-5
        records.append(PFrame(k, k - 1, 2, factors[:4], [0.05 * b for b in factors[4:]], motion=motion,
                              residual=residual))
    records.append(PFrame(3, 2, 0, [], []))
    return _written(V7, records), records


def moving(version: int) -> tuple[bytes, Header]:
    """A moving stream of ``version`` and its header: :func:`make_moving_stream` (12), or the golden
    stream of an older version (6 to 11; 6 to 8 hold the golden version 9 stream's integers)."""
    if version == 12:
        return make_moving_stream()[0], V7
    data, reader = golden(f"v{version}_moving")
    return data, reader.header


def test_moving_pframes_warp_the_reference_grids_before_the_update():
    """The motion grid is coded first on its step; the decoder warps, then adds B·A/r and the
    residual of grid 0, and SPEC.md's decoder (binary64) agrees; a repeat carries no motion."""
    import nfcodec
    from nfcodec.field import warp
    from nfcodec.testing import SpecStream

    data, written = make_moving_stream()
    assert struct.unpack("<I", data[8:12]) == (14,)
    reader = StreamReader(io.BytesIO(data), "mem")
    assert reader.complete and reader.header == V7 and reader.header.version == 14
    expected = [torch.from_numpy(w) for w in reader.read_frame(0).matrices]
    spec = SpecStream(data)
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        for k in (1, 2, 3):
            record = reader.read_frame(k)
            if k < 3:
                step = np.float32(0.125)
                np.testing.assert_array_equal(record.motion, np.rint(written[k].motion / step) * step)
                assert np.abs(record.motion).max() >= 1  # the grids really move
                moved = warp(expected[:2], torch.from_numpy(record.motion), 8, 6) + expected[2:]
                assert not torch.equal(moved[0], expected[0])
                expected = [w + (torch.from_numpy(b) @ torch.from_numpy(a)) / a.shape[0]
                            for w, a, b in zip(moved, record.lora_A, record.lora_B)]
                np.testing.assert_array_equal(record.residual, written[k].residual)  # on the grid of 2^-5 already
                assert np.any(record.residual) == (k == 1)
                expected[0] = expected[0] + torch.from_numpy(record.residual)
            else:
                assert record.rank == 0 and record.motion is None and record.residual is None
            for got, want, mine in zip(stream.weights(k), expected, spec.weights(k)):
                assert torch.equal(got, want), k
                np.testing.assert_allclose(mine, want.numpy(), rtol=0, atol=1e-5)


@pytest.mark.parametrize("version", [8, 7, 6])
def test_older_moving_versions_hold_the_same_integers_in_their_own_forms(version):
    """The golden moving streams of versions 6 to 8 store version 9's integers: each P-frame's
    decays without contexts, coded in its rANS stream (8), as 4-bit codes (7) or u8 (6) beside
    its code in a bin of their own, version 6's I-frame grids coded as they are and its index
    of [offset, size, distance] rows, in more bytes."""
    nine, old = golden("v9_moving"), golden(f"v{version}_moving")
    assert old[1].version == version and old[1].note is None and old[1].header == nine[1].header
    assert version >= 7 or len(old[0]) > len(nine[0])
    for k in range(len(nine[1].entries)):
        for mine, theirs in zip(_stored(nine[1].read_frame(k)), _stored(old[1].read_frame(k))):
            np.testing.assert_array_equal(mine, theirs)


def _stored(record) -> list[np.ndarray]:
    return record.matrices if isinstance(record, IFrame) else record.tensors()


def test_version_7_decays_are_4_bit_codes_and_its_index_lists_sizes():
    """A P-frame's 9 decays take 5 bytes after the peak; the index is a bin of LEB128 sizes and
    distances, its records end to end from the header's end."""
    from nfcodec.coding.entropy import DECAY_CODES
    from nfcodec.coding.leb128 import leb128, read_leb128

    data, header = moving(7)
    spans = records(data)
    priors = body_of(data, spans[2])[4]
    peak, at = read_leb128(priors, 0, 3, "priors")
    assert peak > 0 and len(priors) - at == 5 and priors[-1] >> 4 == 0
    reader = StreamReader(io.BytesIO(data), "mem")
    assert reader.read_frame(1).steps == list(header.steps.pframe)
    index = body_of(data, spans[-1])
    sizes = [(size, 0 if k == 0 else 1) for k, (_, size) in enumerate(spans[1:-1])]
    assert isinstance(index[1], bytes) and len(index[1]) == sum(len(leb128(a)) + len(leb128(b)) for a, b in sizes)
    assert [(e.offset, e.size) for e in reader.entries] == spans[1:-1]
    assert set(DECAY_CODES) <= set(range(256)) and len(DECAY_CODES) == 16


@pytest.mark.parametrize("shape", [(1, 1), (1, 6), (5, 1), (6, 8), (72, 128)])
def test_a_predicted_grid_restores_exactly(shape):
    from nfcodec.coding.prediction import residuals, restore

    q = np.random.default_rng(7).integers(-1000, 1000, shape)
    e = residuals(q)
    np.testing.assert_array_equal(restore([e], "grid")[0], q)
    if shape == (6, 8):  # floor((3 left + 2 up - upper-left + 2) / 4), towards -infinity
        assert e[3, 5] == q[3, 5] - (3 * q[3, 4] + 2 * q[2, 5] - q[2, 4] + 2) // 4
        assert e[0, 5] == q[0, 5] - q[0, 4] and e[3, 0] == q[3, 0] - q[2, 0] and e[0, 0] == q[0, 0]


def test_a_frames_predicted_grids_restore_together_and_a_bad_one_is_named():
    from nfcodec.coding.prediction import residuals, restore

    rng = np.random.default_rng(3)
    grids = [rng.integers(-500, 500, shape) for shape in [(36, 64), (1, 1), (5, 1), (1, 6), (9, 16)]]
    for restored, q in zip(restore([residuals(q) for q in grids], "frame 0"), grids):
        np.testing.assert_array_equal(restored, q)
    hostile = [residuals(grids[0]), np.full((24, 24), 1 << 15, np.int64)]
    with pytest.raises(CorruptRecordError, match="frame 0, grid 1: a predicted grid rebuilds"):
        restore(hostile, "frame 0")


def test_a_predicted_grid_that_grows_past_2_15_is_a_corrupt_record():
    """Residuals within the peak can grow a value 1.75x down every diagonal; the rebuild stops."""
    from nfcodec.coding.prediction import residuals, restore

    hostile = np.full((24, 24), 1 << 15, np.int64)
    with pytest.raises(CorruptRecordError, match="frame 0, grid 0: a predicted grid rebuilds to more than 32768"):
        restore([hostile], "frame 0")
    with pytest.raises(ValueError, match="exceeds the 32768"):
        residuals(np.array([[1 << 16]]))


def test_a_version_7_iframe_stores_what_the_prediction_of_its_grids_misses():
    """The rANS stream of an I-frame holds each grid's residuals, then the layers as they are;
    a smooth grid costs fewer bytes than the same integers coded alone."""
    from nfcodec.coding.prediction import residuals
    from nfcodec.coding.priors import unpack_shared as _unpack_shared

    data, written = make_moving_stream()
    body = body_of(data, records(data)[1])
    shapes = MOVING.matrix_shapes(8, 6)
    priors = _unpack_shared(body[2], V7.steps.iframe, False, "priors")
    stored = entropy.decode(shapes, priors, body[3], "code")
    steps = [step_size(c) for c in V7.steps.iframe]
    q = [np.rint(w / step).astype(np.int64) for w, step in zip(written[0].matrices, steps)]
    for k in range(4):
        np.testing.assert_array_equal(stored[k], residuals(q[k]) if k < 2 else q[k])
    ramp = np.add.outer(np.arange(6), np.arange(8)).astype(np.float32) * np.float32(steps[0]) * 5
    smooth = IFrame(0, [ramp, ramp[::2, ::2].copy(), *written[0].matrices[2:]])
    five = replace(V7, architecture=replace(MOVING, motion_block=0),
                   steps=StepCodes(V7.steps.iframe, V11.steps.pframe[1:]))
    assert five.version == 5 and len(smooth.to_body(V7)[3]) < len(smooth.to_body(five)[3])
    restored = IFrame.from_body(smooth.to_body(V7), V7, "frame 0", 9)
    np.testing.assert_array_equal(restored.matrices[0], ramp)
    np.testing.assert_array_equal(restored.matrices[1], ramp[::2, ::2])


@pytest.mark.parametrize("version, damage, note", [
    (8, lambda rows: rows[:-2], "records end at byte"),                         # the last frame's entry lost
    (8, lambda rows: rows[:-2] + bytes([rows[-2] + 1]) + rows[-1:], "records end at byte"),  # a size too large
    (8, lambda rows: rows[:-1], "a distance after the size"),
    (8, lambda rows: rows[:-1] + b"\x05", "distance in \\[0, frame\\]"),
    (9, lambda rows: rows + b"\x50", "a distance after the size"),              # an even size, then the end
    (9, lambda rows: rows + b"\x02\x01", "a distance other than 1"),           # distance 1 after an even size
    (9, lambda rows: rows + b"\xff" * 5, "at most 5 bytes"),
])
def test_a_damaged_index_is_set_aside_for_a_scan(version, damage, note):
    """Version 8's index (version 7's form) and version 9's, each damaged as a writer never leaves it."""

    data, _ = moving(version)
    spans = records(data)
    body = body_of(data, spans[-1])
    index = pack_record([body[0], damage(body[1])])
    damaged = data[:spans[-1][0]] + index + FOOTER.pack(spans[-1][0], b"NFVINDEX")
    reader = StreamReader(io.BytesIO(damaged), "mem")
    assert reader.note is not None and "index unusable" in reader.note and re.search(note, reader.note)
    assert len(reader.entries) == 4 and not reader.damage


def test_a_version_9_index_folds_a_distance_of_1_into_the_size():
    """A P-frame on the frame before (frames 1 to 3, the repeat too) takes one LEB128,
    2 x size + 1; an I-frame, or a P-frame at distance 2, 2 x size and then its distance."""
    from nfcodec.coding.leb128 import leb128, read_leb128
    from nfcodec.format.records import Index, IndexEntry
    from nfcodec.testing import SpecStream, body_of, records

    data, _ = make_moving_stream()
    spans = records(data)
    rows = body_of(data, spans[-1])[1]
    sizes = [size for _, size in spans[1:-1]]
    expected = [2 * sizes[0]] + [2 * size + 1 for size in sizes[1:]]
    at, got = 0, []
    while at < len(rows):
        value, at = read_leb128(rows, at, 5, "index")
        got.append(value)
        if not value & 1:
            distance, at = read_leb128(rows, at, 4, "index")
            assert distance == 0
    assert got == expected and len(rows) == sum(len(leb128(v)) for v in expected) + 1
    assert SpecStream(data).index == [(sizes[0], 0)] + [(size, 1) for size in sizes[1:]]
    eight = moving(8)[0]
    assert SpecStream(eight).index == [(size, 0 if k == 0 else 1) for k, (_, size) in enumerate(records(eight)[1:-1])]
    far = [IndexEntry(0, 0, "iframe", None, 300), IndexEntry(1, 0, "pframe", 0, 90), IndexEntry(2, 0, "pframe", 0, 5000)]
    body = Index(far).to_body(9)
    assert body[1] == leb128(600) + b"\x00" + leb128(181) + leb128(10000) + b"\x02"
    assert [(e.offset, e.size, e.ref) for e in Index.from_body(body, "index", 9, 12).entries] == \
        [(12, 300, None), (312, 90, 0), (402, 5000, 0)]


def test_a_moving_pframe_needs_its_motion_grid():
    _, written = make_moving_stream()
    without = replace(written[1], motion=None)
    with pytest.raises(ValueError, match="has a motion grid"):
        without.to_body(V7)
    with pytest.raises(ValueError, match="has no motion grid"):
        still = replace(V7, architecture=replace(MOVING, motion_block=0))
        replace(written[1], motion=np.zeros((4, 2), np.float32)).to_body(still)


#: Damage no writer leaves in a version 6 or 7 P-frame (a priors bin beside a code bin).
SIX_BIN_DAMAGE = [
    lambda b: b[:4] + [b[4][:-1], b[5]],            # the last decay (code) missing
    lambda b: b[:4] + [b[4] + b"\x00", b[5]],       # a decay too many (one per tensor, motion included)
    lambda b: b[:5] + [b[5][:-4]],                  # a word short
    lambda b: b[:3] + [0] + b[4:],                  # rank 0 with motion and factors
]
#: Damage no writer leaves in a version 8 to 12 P-frame (its peak and code in one bin).
ONE_BIN_DAMAGE = [
    lambda b: b[:4] + [b[4][:-1]],                  # a byte short
    lambda b: b[:4] + [b[4] + b"\x01"],             # a byte too many
    lambda b: b[:4] + [b[4] + b"\x00"],             # a zero byte at the top of the last word
    lambda b: b[:4] + [b[4][:1]],                   # a peak and no code
    lambda b: b[:4] + [b[4], b""],                  # version 7's two bins
    lambda b: b[:3] + [0] + b[4:],                  # rank 0 with motion and factors
]


@pytest.mark.parametrize("version, damage", [(v, d) for v in (7, 6) for d in SIX_BIN_DAMAGE]
                         + [(v, d) for v in (12, 8) for d in ONE_BIN_DAMAGE])
def test_hostile_moving_pframes_are_corrupt_records(damage, version):
    data, header = moving(version)
    body = body_of(data, records(data)[2])  # frame 1
    PFrame.from_body(body, header, "frame 1", version)  # intact
    with pytest.raises(CorruptRecordError, match="frame 1"):
        PFrame.from_body(damage(body), header, "frame 1", version)


@pytest.mark.parametrize("version", [12, 11, 10, 9, 8])
def test_a_version_8_to_12_pframe_codes_its_decays_with_its_integers_in_one_bin(version):
    """[1, frame, distance, rank, data]: the peak (versions 10 to 12: 2 x peak + whether the motion grid
    is predicted), then one rANS stream that starts with the 9 decay codes (10 with version 12's
    residual), its last word without its zero top bytes (whole words once padded)."""
    from nfcodec.coding.leb128 import read_leb128
    from nfcodec.coding.prediction import band_residuals

    data, header = moving(version)
    codes = features(version).decay_codes
    for span in records(data)[2:4]:
        body = body_of(data, span)
        assert len(body) == 5 and isinstance(body[4], bytes)
        peak, at = read_leb128(body[4], 0, 3, "peak")
        predicted = version >= 10 and peak & 1
        peak >>= version >= 10
        code = body[4][at:]
        assert peak > 0 and code[-1] != 0
        stored = PFrame.from_body(body, header, "frame", version)
        steps = header.steps.pframe
        integers = [np.rint(t / step_size(c)).astype(np.int64) for t, c in zip(stored.tensors(), steps)]
        if predicted:
            integers[0] = band_residuals(integers[0], 2)
        priors = entropy.fit_shared_priors(integers, list(steps), codes=codes)
        assert entropy.encode(integers, priors, codes=codes) == code
        padded = code + bytes(-len(code) % 4)
        assert padded[-4:] != bytes(4) and len(code) > len(padded) - 4
        shapes = [t.shape for t in integers]
        got, got_priors = entropy.decode_with_decays(shapes, steps, peak, code, "frame", codes)
        assert got_priors == priors and all(np.array_equal(a, b) for a, b in zip(got, integers))


def test_a_version_9_pframe_codes_clustered_values_by_contexts():
    """A tensor whose non-zero values lie together takes a context code (16 + b) and fewer
    bytes than version 8 gives it; each element is coded under the decay of code
    min(15, b + (0, 2, 4, 5)[c]), c = min(3, min(|left|, 2) + min(|up|, 2)), as SPEC.md's
    decoder reads it."""
    from nfcodec.testing import SPEC_CONTEXT_WEIGHTS, SPEC_DECAYS, _spec_decode, _spec_start, _spec_symbols

    big = np.zeros((12, 16), np.int64)
    big[2:6, 3:9] = np.random.default_rng(5).integers(1, 4, (4, 6)) * np.array([[1, -1, 1, -1, 1, -1]])
    priors = entropy.fit_shared_priors([big], [12], codes=entropy.CONTEXT_CODES)
    assert priors[0].contexts
    context_bytes = entropy.encode([big], priors, codes=entropy.CONTEXT_CODES)
    plain = entropy.fit_shared_priors([big], [12], codes=entropy.PLAIN_CODES)
    assert len(context_bytes) < len(entropy.encode([big], plain, codes=entropy.PLAIN_CODES))
    base = entropy.DECAY_CODES.index(priors[0].decay)
    assert priors[0].context_decays() == tuple(entropy.DECAY_CODES[min(15, base + shift)] for shift in (0, 2, 4, 5))
    assert contexts(np.array([[0, 3, -1], [1, -2, 0]])).tolist() == [[0, 0, 2], [0, 3, 3]]
    words = list(struct.unpack(f"<{-(-len(context_bytes) // 4)}I", context_bytes + bytes(-len(context_bytes) % 4)))
    state = _spec_start(words)
    (code,), state = _spec_symbols(state, words, [w * 4096 for w in SPEC_CONTEXT_WEIGHTS], 1)
    assert code == 16 + base and SPEC_DECAYS[base] == priors[0].decay
    spec = _spec_decode(state, words, [big.shape], [(12, priors[0].peak, code)], True)[0]
    np.testing.assert_array_equal(spec, big.astype(np.float32) * step_size(12))
    got, _ = entropy.decode_with_decays([big.shape], (12,), priors[0].peak, context_bytes, "frame", entropy.CONTEXT_CODES)
    np.testing.assert_array_equal(got[0], big)


def test_a_version_7_pframe_of_an_odd_count_of_decays_ends_in_a_zero_nibble():

    data, header = moving(7)
    body = body_of(data, records(data)[2])
    body[4] = body[4][:-1] + bytes([body[4][-1] | 0x10])
    with pytest.raises(CorruptRecordError, match="zero high nibble"):
        PFrame.from_body(body, header, "frame 1", 7)


@pytest.mark.parametrize("version", [6, 7])
@pytest.mark.parametrize("change, five, message", [
    (lambda b: b, True, "no 'motion_block' in a version 5 header"),
    (lambda b: {**b, "architecture": {**b["architecture"], "motion_block": 0}}, False,
     "'motion_block' an integer in \\[1, 32768\\]"),
    (lambda b: {**b, "architecture": {k: v for k, v in b["architecture"].items() if k != "motion_block"}}, False,
     "'motion_block' in a version {version} header"),
    (lambda b: {**b, "steps": {**b["steps"], "pframe": b["steps"]["pframe"][1:]}}, False, "'pframe' as 9 step codes"),
])
def test_versions_6_and_7_headers_are_the_moving_latent_field(change, five, message, version):
    assert Header.from_body(V11.to_body(), "header", version=version) == V11
    with pytest.raises(CorruptRecordError, match=message.format(version=version)):
        Header.from_body(change(V11.to_body()), "header", version=5 if five else version)


@pytest.mark.parametrize("version", [6, 7])
def test_a_frequency_field_in_versions_6_and_7_is_a_damaged_header(version):
    with pytest.raises(CorruptRecordError, match=f"'motion_block' in a version {version} header"):
        Header.from_body(V5.to_body(), "header", version=version)


def test_the_version_table_says_what_each_version_has():
    from nfcodec.format import READABLE_VERSIONS, WRITTEN_VERSIONS, written_version

    assert READABLE_VERSIONS == tuple(range(1, 15)) and WRITTEN_VERSIONS == (5, 14)
    assert [v for v in READABLE_VERSIONS if features(v).predicted_grids] == [7, 8, 9, 10, 11, 12, 13, 14]
    assert [v for v in READABLE_VERSIONS if features(v).predicted_motion] == [10, 11, 12, 13, 14]
    assert [v for v in READABLE_VERSIONS if features(v).modelled_grids] == [11, 12, 13, 14]
    assert [v for v in READABLE_VERSIONS if features(v).residual] == [12, 13, 14]
    assert [v for v in READABLE_VERSIONS if features(v).bframes] == [13, 14]
    assert [v for v in READABLE_VERSIONS if features(v).bframe_motions] == [14]
    assert [v for v in READABLE_VERSIONS if features(v).body == "map"] == [1, 2]
    assert [features(v).decay_codes for v in (7, 8, 9, 10, 11, 12, 13, 14)] == ([None, entropy.PLAIN_CODES]
                                                                               + [entropy.CONTEXT_CODES] * 6)
    assert [written_version(h) for h in (HEADER, V3, V5, V7, V11, replace(V7, steps=None))] == [2, 4, 5, 14, 11, 4]


def test_a_pframe_codes_its_motion_grid_predicted_where_that_is_shorter():
    """A smooth motion grid (a pan) is coded as the residuals of its dy and its dx rows'
    predictions, flagged by the low bit of 2 x peak + flag; a few isolated vectors as they are.
    Either way the reader, and SPEC.md's decoder, rebuild the same motion, and the record is
    the shorter of the two forms."""
    from nfcodec.coding.leb128 import read_leb128
    from nfcodec.testing import SpecStream

    rng = np.random.default_rng(10)
    shapes = MOVING.matrix_shapes(8, 6)
    rows, columns = MOVING.motion_shape(8, 6)
    pan = np.concatenate([np.full((rows // 2, columns), 2.5), np.tile(np.linspace(-1, 1, columns), (rows // 2, 1))])
    alone = np.zeros((rows, columns))
    alone[1, 1] = 1.5
    records_ = [IFrame(0, [0.3 * t for t in _rng_layers(rng, shapes)])]
    for k, motion in ((1, pan), (2, alone)):
        factors = _rng_layers(rng, MOVING.factor_shapes(2, 8, 6))
        records_.append(PFrame(k, k - 1, 2, factors[:4], [0.05 * b for b in factors[4:]], motion=motion.astype(np.float32),
                               residual=np.zeros(shapes[0], np.float32)))
    data = _written(V7, records_)
    reader = StreamReader(io.BytesIO(data), "mem")
    spec = SpecStream(data)
    for k, (span, predicted) in enumerate(zip(records(data)[2:4], (True, False)), start=1):
        body = body_of(data, span)
        head, _ = read_leb128(body[4], 0, 3, "peak")
        assert head & 1 == predicted, k
        record = reader.read_frame(k)
        np.testing.assert_array_equal(record.motion, records_[k].motion)  # on the grid of 2^-3 already
        other = _code_form(record, not predicted)
        assert len(body[4]) <= len(other), k
    for k in (1, 2):
        for mine, theirs in zip(spec.weights(k), nfcodec_weights(data, k)):
            np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-5)


def _code_form(record: PFrame, predicted: bool) -> bytes:
    """The ``data`` of ``record`` in a version 12 stream with ``V7``'s header, its motion grid predicted or not."""
    from nfcodec.coding.entropy import CONTEXT_CODES
    from nfcodec.coding.priors import code_tensors

    return code_tensors(record.tensors(), list(V7.steps.pframe), "test", int(predicted), CONTEXT_CODES, 2, predicted)[0]


def nfcodec_weights(data: bytes, frame: int) -> list[np.ndarray]:
    """Frame ``frame``'s matrices as nfcodec decodes ``data``."""
    import nfcodec

    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        return [w.numpy() for w in stream.weights(frame)]


def test_a_version_10_prediction_flag_needs_a_peak():
    """h = 1 (the flag set, peak 0) is no form a writer leaves: the record is damaged."""
    data, header = moving(10)
    body = body_of(data, records(data)[2])
    with pytest.raises(CorruptRecordError, match="no prediction flag with a peak of 0"):
        PFrame.from_body(body[:4] + [b"\x01"], header, "frame 1", 10)
