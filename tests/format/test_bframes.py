"""B-frames (format 13; two motion grids, format 14): their records, the index of kinds, how a reader
checks their references, and the rule that rebuilds them."""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest
import torch

import nfcodec
from nfcodec.errors import CorruptRecordError
from nfcodec.field import blend, kind_of, rebuild
from nfcodec.format import BFrame, PFrame, StreamReader, as_stored
from nfcodec.format.records import Index, IndexEntry
from nfcodec.testing import Pipe, SpecStream, body_of, records, reframe

from .test_format import V7, _written, make_moving_stream


def bframe_stream(second_reference: int = 2) -> bytes:
    """make_moving_stream's records in five frames: 0 the I-frame, 1 a B-frame on frames 0 and
    ``second_reference`` (frame 1's motion grid to move frame 0, its negation to move the other),
    2 a P-frame on frame 0, 3 a B-frame on frames 2 and 4 that repeats their blend (rank 0), 4 a
    P-frame on frame 2."""
    _, written = make_moving_stream()
    iframe, p1, p2 = written[:3]
    both = np.concatenate([p1.motion, -p1.motion])
    frames = [iframe, BFrame(*_fields(replace(p1, ref=0, motion=both)), forward=second_reference),
              replace(p2, frame=2, ref=0),
              BFrame(3, 2, 0, [], [], forward=4), replace(p1, frame=4, ref=2)]
    return _written(V7, frames)


def _fields(record: PFrame) -> list:
    return [record.frame, record.ref, record.rank, record.lora_A, record.lora_B, record.steps, record.motion,
            record.residual]


def test_a_bframe_record_keeps_both_references_and_its_update():
    data = bframe_stream()
    reader = StreamReader(io.BytesIO(data), "mem")
    assert [(e.kind, e.ref, e.forward) for e in reader.entries] == [
        ("iframe", None, None), ("bframe", 0, 2), ("pframe", 0, None), ("bframe", 2, 4), ("pframe", 2, None)]
    record = reader.read_frame(1)
    assert isinstance(record, BFrame) and record.references() == (0, 2) and record.rank == 2
    assert body_of(data, records(data)[2])[:5] == [3, 1, 1, 1, 2]  # [3, frame, back, ahead, rank, data]
    assert body_of(data, records(data)[4]) == [3, 3, 1, 1, 0]  # a repeat of the blend: no data
    stored = as_stored(record, V7)
    assert type(stored) is BFrame and stored.forward == 2
    assert all(np.array_equal(a, b) for a, b in zip(stored.tensors(), record.tensors()))


def test_the_index_of_kinds_folds_a_p_frame_on_the_frame_before_and_doubles_other_distances():
    entries = [IndexEntry(0, 0, "iframe", None, 300), IndexEntry(1, 300, "bframe", 0, 20, 2),
               IndexEntry(2, 320, "pframe", 0, 200), IndexEntry(3, 520, "pframe", 2, 90)]
    body = Index(entries).to_body(13)
    # 2 x 300 then 0; 2 x 20, 2 x 1 + 1 and 1; 2 x 200 then 2 x 2; 2 x 90 + 1
    assert body[1] == bytes([0xD8, 0x04, 0, 40, 3, 1, 0x90, 0x03, 4, 0xB5, 0x01])
    assert Index.from_body(body, "index", 13).entries == entries
    with pytest.raises(CorruptRecordError, match="a distance other than 1"):
        Index.from_body([2, bytes([40, 2])], "index", 13)  # a P-frame at distance 1 belongs in the size
    with pytest.raises(CorruptRecordError, match="B-frame's distances in \\[1, 16\\]"):
        Index.from_body([2, bytes([0xD8, 0x04, 0, 40, 3, 17])], "index", 13)


def test_b_frames_decode_to_the_blend_of_their_references_plus_their_update_in_any_order():
    data = bframe_stream()
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        forward = [stream.weights(k) for k in range(5)]
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        backward = [stream.weights(k) for k in reversed(range(5))][::-1]
        repeat = stream.weights(3)
        blend = [x * 0.5 + y * 0.5 for x, y in zip(stream.weights(2), stream.weights(4))]
    assert all(torch.equal(a, b) for f, g in zip(forward, backward) for a, b in zip(f, g))
    assert all(torch.equal(a, b) for a, b in zip(repeat, blend))
    spec = SpecStream(data)
    for k in range(5):
        for got, want in zip(spec.weights(k), forward[k]):
            np.testing.assert_allclose(got, want.numpy(), rtol=0, atol=1e-5)


def test_a_b_frame_moves_each_reference_by_its_own_grid_before_the_blend():
    """Version 14: content that moves across the three frames lands in both references at its place
    in the B-frame, where moving their blend would keep two half-strength copies."""
    data = bframe_stream()
    header = StreamReader(io.BytesIO(data), "mem").header
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        record = StreamReader(io.BytesIO(data), "mem").read_frame(1)
        before, after, got = stream.weights(0), stream.weights(2), stream.weights(1)
    half = len(record.motion) // 2
    kind = kind_of(header.architecture)
    moved = [kind.moved(w, torch.from_numpy(m), header.width, header.height)
             for w, m in ((before, record.motion[:half]), (after, record.motion[half:]))]
    update = replace(record, motion=None)
    want = rebuild(PFrame(*_fields(update)), blend(*moved, 1, 1), torch.device("cpu"))
    assert all(torch.equal(a, b) for a, b in zip(got, want))
    old = rebuild(PFrame(*_fields(replace(record, motion=record.motion[:half]))), blend(before, after, 1, 1),
                  torch.device("cpu"), header=header)
    assert not all(torch.equal(a, b) for a, b in zip(got, old))


def test_a_version_14_b_frame_needs_both_motion_grids():
    _, written = make_moving_stream()
    one = BFrame(*_fields(replace(written[1], ref=0)), forward=2)
    with pytest.raises(ValueError, match="a bframe of this stream has a motion grid of"):
        one.to_body(V7)


def test_a_pipe_decodes_a_b_frame_from_the_records_it_holds():
    data = bframe_stream()
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        expected = list(stream)
    with nfcodec.open(Pipe(data), device="cpu") as stream:
        np.testing.assert_array_equal(np.stack(list(stream)), np.stack(expected))


def test_a_b_frame_on_a_b_frame_is_damaged_and_says_why():
    data = bframe_stream(second_reference=3)
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        with pytest.raises(CorruptRecordError, match="frame 1 refers to frame 3, expected an I- or P-frame, found a B-frame"):
            stream[1]
        stream[2]  # the frames that do not depend on it decode


def test_a_b_frame_whose_later_reference_was_cut_off_is_damaged():
    data = bframe_stream()
    spans = records(data)
    cut = data[: spans[3][0]]  # frames 0 and 1: frame 1's later reference, frame 2, is not there
    with nfcodec.open(io.BytesIO(cut), device="cpu") as stream:
        stream[0]
        with pytest.raises(CorruptRecordError, match="frame 1 is a B-frame on frame 2, which the stream does not have"):
            stream[1]


def test_a_p_frame_on_a_b_frame_is_damaged():
    data = bframe_stream()
    spans = records(data)
    body = body_of(data, spans[5])  # frame 4, a P-frame on frame 2
    body[2] = 1  # now on frame 3, a B-frame
    hostile = reframe(data[: spans[-1][0]], spans[5], body)  # and no index
    with nfcodec.open(io.BytesIO(hostile), device="cpu") as stream:
        with pytest.raises(CorruptRecordError, match="frame 4 refers to frame 3, expected an I- or P-frame, found a B-frame"):
            stream[4]
    body[2] = 3  # on frame 1, a B-frame that does not depend on frame 4
    hostile = reframe(data[: spans[-1][0]], spans[5], body)
    with nfcodec.open(io.BytesIO(hostile), device="cpu") as stream:
        stream[1]  # the B-frame decodes, and its weights are kept ...
        with pytest.raises(CorruptRecordError, match="frame 4 refers to frame 1, expected an I- or P-frame, found a B-frame"):
            stream[4]  # ... which changes nothing
