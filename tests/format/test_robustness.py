"""Reading damaged, cut, hostile and live streams; crash-safe and resumable encoding."""

from __future__ import annotations

import io
import random
import struct
from collections import Counter

import numpy as np
import pytest

import nfcodec
from nfcodec.coding import step_code
from nfcodec.encoder import PRESETS, Encoder, EncodeSettings, Preset, Schedule
from nfcodec.errors import CorruptRecordError, NfcodecError, StreamError
from nfcodec.format import Architecture, Header, IFrame, PFrame, StepCodes, StreamWriter, features
from nfcodec.format.framing import PREAMBLE, pack_record
from nfcodec.testing import Pipe, body_of, fake_head, head_length, mutate, read_everything, records, reframe

#: A network of 99 weights: a whole stream is about 2 kB, so every byte offset can be tried.
MICRO = Preset("micro", Architecture(frequencies=2, hidden_width=8, hidden_layers=1),
               Schedule(lr=1e-2, max_iterations=20), Schedule(lr=1e-2, max_iterations=5), "tests only")


def encode_micro(frames: list[np.ndarray], mode: str = "sequential", keyint: int | None = 3) -> bytes:
    buffer = io.BytesIO()
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(PRESETS, MICRO.name, MICRO)  # settings name their preset: the tests' one joins the table
        settings = EncodeSettings(preset=MICRO.name, mode=mode, rank=2, keyint=keyint)
        encoder = Encoder(buffer, settings, width=8, height=6, fps=(24, 1), device="cpu")
        for frame in frames:
            encoder.encode(frame)
        encoder.close()
    return buffer.getvalue()


@pytest.fixture(scope="module")
def micro_frames(synthetic_frames) -> list[np.ndarray]:
    return [np.ascontiguousarray(f[::4, ::4]) for f in synthetic_frames] + [synthetic_frames[0][1::4, ::4]]


@pytest.fixture(scope="module")
def micro(micro_frames) -> bytes:
    """Seven frames, sequential, I-frames at 0, 3 and 6."""
    return encode_micro(micro_frames)


def decode_all(data: bytes | io.RawIOBase) -> list[np.ndarray]:
    source = io.BytesIO(data) if isinstance(data, bytes) else data
    with nfcodec.open(source, device="cpu") as stream:
        return list(stream)


def handmade(mode: str, frames: int = 5, close: bool = True) -> bytes:
    """A stream built with the format layer alone (no encoder): frame 0 an I-frame
    of small random weights, then rank-2 P-frames on frame 0 (independent) or
    on the frame before (sequential)."""
    rng = np.random.default_rng(5)
    shapes = MICRO.architecture.layer_shapes()
    step = step_code(2**-8)
    header = Header(width=8, height=6, fps=(24, 1), mode=mode, rank=2, architecture=MICRO.architecture, encoder="test",
                    steps=StepCodes((step,) * len(shapes), (step,) * (2 * len(shapes))))
    buffer = io.BytesIO()
    writer = StreamWriter(buffer, header)
    writer.write_frame(IFrame(0, [rng.normal(0, 0.3, s).astype(np.float32) for s in shapes], [step] * len(shapes)))
    for k in range(1, frames):
        writer.write_frame(PFrame(k, k - 1 if mode == "sequential" else 0, 2,
                                  [rng.normal(0, 0.3, (2, i)).astype(np.float32) for _, i in shapes],
                                  [rng.normal(0, 0.3, (o, 2)).astype(np.float32) for o, _ in shapes],
                                  [step] * (2 * len(shapes))))
    if close:
        writer.close()
    return buffer.getvalue()


def flip(data: bytes, offset: int, bit: int = 0) -> bytes:
    damaged = bytearray(data)
    damaged[offset] ^= 1 << bit
    return bytes(damaged)


def test_keyframes_every_n_frames_are_in_the_index(micro):
    with nfcodec.open(io.BytesIO(micro), device="cpu") as stream:
        assert [(e.kind, e.ref) for e in stream.index] == [
            ("iframe", None), ("pframe", 0), ("pframe", 1), ("iframe", None), ("pframe", 3), ("pframe", 4),
            ("iframe", None)]
        assert stream.header.settings["keyint"] == 3


def test_independent_p_frames_refer_to_their_own_keyframe(micro_frames):
    data = encode_micro(micro_frames, mode="independent")
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        assert [e.ref for e in stream.index] == [None, 0, 0, None, 3, 3, None]


def test_seeking_starts_at_the_nearest_keyframe(micro, monkeypatch):
    with nfcodec.open(io.BytesIO(micro), device="cpu") as stream:
        reference = list(stream)
        read = []
        original = stream._reader.read_frame
        monkeypatch.setattr(stream._reader, "read_frame", lambda k: read.append(k) or original(k))
        stream._recent.clear()
        np.testing.assert_array_equal(stream[5], reference[5])
        assert read == [3, 4, 5]


def test_truncation_at_every_offset_keeps_every_complete_frame(micro):
    spans = records(micro)
    header_end = spans[0][0] + spans[0][1]
    ends = [offset + size for offset, size in spans[1:8]]
    index_end = spans[8][0] + spans[8][1]
    reference = decode_all(micro)
    for cut in range(len(micro) + 1):
        data = micro[:cut]
        if cut < header_end:
            with pytest.raises(StreamError):
                nfcodec.open(io.BytesIO(data), device="cpu")
            continue
        with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
            complete = sum(end <= cut for end in ends)
            assert len(stream) == complete, cut
            assert stream.complete == (cut >= index_end)  # the index record holds all a reader needs
            if complete:
                np.testing.assert_array_equal(stream[complete - 1], reference[complete - 1])


@pytest.mark.parametrize("indexed", [True, False])
def test_a_damaged_p_frame_fails_only_up_to_the_next_keyframe(micro, indexed):
    spans = records(micro)
    offset, size = spans[2]  # frame 1
    data = flip(micro, offset + size - 5)
    if not indexed:
        data = data[: spans[8][0]]  # drop the index: the reader must scan past the damage
    reference = decode_all(micro)
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        assert len(stream) == 7
        for k in range(7):
            if k in (1, 2):
                with pytest.raises(CorruptRecordError, match=f"frame {k}" + (" depends on damaged frame 1" if k == 2 else "")):
                    stream[k]
            else:
                np.testing.assert_array_equal(stream[k], reference[k])
        assert list(stream.damaged) == [1]


def test_bit_flips_anywhere_in_a_frame_record_are_detected(micro):
    offset, size = records(micro)[5]  # frame 4
    head = head_length(micro, offset)
    rng = random.Random(7)
    positions = [*range(offset, offset + head), *rng.sample(range(offset + head, offset + size), 48)]
    for position in positions:  # every head byte (sync, length, CRC) and a sample of the body
        data = flip(micro, position, rng.randrange(8))
        with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
            assert list(stream.check()) == [4], position
            with pytest.raises(CorruptRecordError, match="frame 4"):
                stream[4]


def test_a_damaged_index_falls_back_to_scanning(micro):
    offset, size = records(micro)[8]
    data = flip(micro, offset + size - 3)
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        assert len(stream) == 7 and not stream.complete and "index unusable" in stream.note
        np.testing.assert_array_equal(np.stack(list(stream)), np.stack(decode_all(micro)))


def test_a_lost_record_is_entered_as_damaged(micro):
    spans = records(micro)
    offset, size = spans[5]  # frame 4 vanishes, the scan finds frame 5 next
    data = micro[:offset] + bytes(size) + micro[offset + size : spans[8][0]]
    reference = decode_all(micro)
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        assert [e.kind for e in stream.index][3:7] == ["iframe", "damaged", "pframe", "iframe"]
        with pytest.raises(CorruptRecordError, match="frame 5 depends on damaged frame 4"):
            stream[5]
        np.testing.assert_array_equal(stream[6], reference[6])


@pytest.mark.parametrize("mode", ["independent", "sequential"])
@pytest.mark.parametrize("how", ["removed", "zeroed"])
def test_a_missing_record_costs_only_its_frame_and_dependants(mode, how):
    intact = handmade(mode, close=False)
    spans = records(intact)
    offset, size = spans[3]  # frame 2: gone without a trace, or a run of zero bytes
    data = intact[:offset] + (b"" if how == "removed" else bytes(size)) + intact[offset + size :]
    reference = decode_all(intact)
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        assert [e.kind for e in stream.index] == ["iframe", "pframe", "damaged", "pframe", "pframe"]
        reason = (f"frame 2 is missing: frame 3 follows frame 1 at byte {offset}" if how == "removed"
                  else "frame 2 is damaged")
        assert reason in stream.damaged[2] and list(stream.damaged) == [2]
        for k in (0, 1):
            np.testing.assert_array_equal(stream[k], reference[k])
        with pytest.raises(CorruptRecordError, match="frame 2"):
            stream[2]
        for k in (3, 4):
            if mode == "independent":  # frames 3 and 4 build on frame 0 only
                np.testing.assert_array_equal(stream[k], reference[k])
            else:
                with pytest.raises(CorruptRecordError, match=f"frame {k} depends on damaged frame 2"):
                    stream[k]


def test_a_frame_number_beyond_the_bytes_read_is_damage():
    intact = handmade("independent", close=False)
    spans = records(intact)
    offset, size = spans[3]  # frame 2 claims to be frame 10^6: more frames than could fit before it
    body = body_of(intact, spans[3])
    body[1:3] = [10**6, 10**6]  # frame 10^6, on frame 0
    data = reframe(intact, spans[3], body)
    spacing = features(5).min_frame_record
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        assert len(stream) == 5 and list(stream.damaged) == [2]
        assert f"at most {offset // spacing} frames fit before byte {offset}" in stream.damaged[2]
        assert len(stream) <= len(data) // spacing


@pytest.mark.parametrize("footer", ["intact", "cut"])
def test_a_damaged_last_frame_is_reported(footer):
    intact = handmade("sequential")
    offset, size = records(intact)[5]  # frame 4, the last
    data = flip(intact, offset + size - 3)
    if footer == "cut":
        data = data[: -struct.calcsize("<Q8s")]  # the scan resyncs onto the intact index
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        assert len(stream) == 5 and stream.complete
        assert list(stream.check()) == [4]
        with pytest.raises(CorruptRecordError, match="frame 4.*checksum"):
            stream[4]
        np.testing.assert_array_equal(stream[3], decode_all(intact)[3])


def test_a_missing_last_frame_is_taken_from_the_index():
    intact = handmade("sequential")
    spans = records(intact)
    offset, size = spans[5]  # frame 4 removed cleanly, footer cut: only the index knows of it
    data = (intact[:offset] + intact[offset + size :])[: -struct.calcsize("<Q8s")]
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        assert len(stream) == 5 and list(stream.damaged) == [4]
        assert f"the index at byte {offset} lists 5 frames, the scan found 4" in stream.damaged[4]


def test_damage_before_an_index_that_disagrees_costs_one_frame():
    intact = handmade("sequential")
    spans = records(intact)
    index_offset = spans[6][0]
    body = body_of(intact, spans[6])
    body[1] = [[0, 1, 0] for k in range(9)]  # sizes that match no record found
    offset, size = spans[5]
    data = flip(intact[:index_offset], offset + size - 3) + pack_record(body)  # and no footer
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        assert len(stream) == 5 and list(stream.damaged) == [4] and stream.complete


def test_a_non_seekable_source_is_read_front_to_back(micro, monkeypatch):
    """A pipe's reader holds the records it scanned last, as many as a B-frame needs (here 2)."""
    frames = decode_all(Pipe(micro))
    np.testing.assert_array_equal(np.stack(frames), np.stack(decode_all(micro)))
    monkeypatch.setattr("nfcodec.format.reader.MAX_BFRAME_DISTANCE", 1)
    with nfcodec.open(Pipe(micro), device="cpu") as stream:
        stream[4]
        np.testing.assert_array_equal(stream[3], frames[3])
        with pytest.raises(StreamError, match="non-seekable"):
            stream[1]


@pytest.mark.slow
def test_fuzzed_streams_raise_only_nfcodec_errors(micro):
    """Any other exception propagates and fails the test; the counts show that
    the inputs reach every outcome, not only the first check."""
    rng = random.Random(2026)
    outcomes: Counter[str] = Counter()
    for tried in range(5000):
        data = mutate(rng, micro)
        for source in (io.BytesIO(data), Pipe(data)) if tried % 10 == 0 else (io.BytesIO(data),):
            try:
                decoded = read_everything(source)
            except NfcodecError:
                outcomes["refused"] += 1
                continue
            outcomes["all 7 frames" if decoded == 7 else "some frames" if decoded else "no frame"] += 1
    assert sum(outcomes.values()) == 5500, outcomes
    assert all(outcomes[kind] >= 100 for kind in ("refused", "all 7 frames", "some frames", "no frame")), outcomes


def test_hostile_lengths_are_refused_before_allocating(micro):
    spans = records(micro)
    offset = spans[1][0]
    for head in (fake_head(3, 2**28 - 1, 0), fake_head(3, 2**28, 0), b"NFRC\xff\xff\xff\xff\x0f\0\0\0\0"):
        data = micro[:offset] + head + b"\x00" * 64
        with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
            assert len(stream) == 0
    with pytest.raises(StreamError):
        nfcodec.open(io.BytesIO(micro[:PREAMBLE.size] + fake_head(3, 2**32 - 1, 0)), device="cpu")
