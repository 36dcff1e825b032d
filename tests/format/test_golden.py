"""Golden streams of every format version 1 to 9 (tests/format/golden, made by its make_golden.py with
0.9.6's writers) decode to the frames and matrices they decoded to when they were written."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

import nfcodec
from nfcodec.format import READABLE_VERSIONS, VERSION, WRITTEN_VERSIONS, StreamReader, StreamWriter
from nfcodec.testing import Pipe, SpecStream, records

GOLDEN = Path(__file__).resolve().parent / "golden"
STREAMS = sorted(path.stem for path in GOLDEN.glob("*.nfv"))


def version_of(name: str) -> int:
    """The format version a golden stream's name starts with (``v7_moving``: 7)."""
    return int(name.split("_")[0][1:])


def expected(name: str) -> tuple[np.ndarray, list[list[np.ndarray]]]:
    """The frames and each frame's matrices that golden stream ``name`` decodes to."""
    with np.load(GOLDEN / f"{name}.npz") as saved:
        frames = saved["frames"]
        matrices = [[saved[f"w{k}_{i}"] for i in range(sum(key.startswith(f"w{k}_") for key in saved.files))]
                    for k in range(len(frames))]
    return frames, matrices


def test_every_readable_version_has_golden_streams():
    assert {version_of(name) for name in STREAMS} == set(READABLE_VERSIONS) == set(range(1, VERSION + 1))
    assert sum((GOLDEN / f"{name}{ext}").stat().st_size for name in STREAMS for ext in (".nfv", ".npz")) < 260_000


@pytest.mark.parametrize("name", STREAMS)
def test_a_golden_stream_decodes_to_its_frames_exactly(name):
    path = GOLDEN / f"{name}.nfv"
    frames, matrices = expected(name)
    with nfcodec.open(path, device="cpu") as stream:
        assert stream.version == version_of(name) and len(stream) == len(frames)
        for k in range(len(stream)):
            for i, (got, want) in enumerate(zip(stream.weights(k), matrices[k], strict=True)):
                np.testing.assert_array_equal(got.numpy(), want, err_msg=f"frame {k}, matrix {i}")
            np.testing.assert_array_equal(stream[k], frames[k], err_msg=f"frame {k}")


@pytest.mark.parametrize("name", STREAMS)
def test_a_golden_stream_scans_as_its_index_reads(name):
    """Without its index (cut as if its writer died) and through a pipe, a stream's records
    are found by scanning, and they are the ones the index lists."""
    data = (GOLDEN / f"{name}.nfv").read_bytes()
    indexed = StreamReader(io.BytesIO(data), name)
    assert indexed.complete and indexed.note is None
    cut = StreamReader(io.BytesIO(data[:records(data)[-1][0]]), name)
    assert not cut.complete and cut.entries == indexed.entries
    piped = StreamReader(Pipe(data), name)
    while piped.scan_next():
        pass
    assert piped.complete and piped.entries == indexed.entries


@pytest.mark.parametrize("name", [name for name in STREAMS if version_of(name) >= 3])
def test_the_spec_decoder_reads_a_golden_stream(name):
    """SpecStream, written from SPEC.md alone, gives every frame's matrices within an ulp of the
    largest value the matrix has held (4 more per P-frame moved, in binary64, as section 4.1 says)."""
    spec = SpecStream((GOLDEN / f"{name}.nfv").read_bytes())
    _, matrices = expected(name)
    largest = [0.0] * len(matrices[0])
    for k, want in enumerate(matrices):
        for i, (mine, theirs) in enumerate(zip(spec.weights(k), want, strict=True)):
            largest[i] = max(largest[i], float(np.abs(theirs).max()))
            ulp = np.spacing(np.float32(largest[i])) * (1 + (4 * k if spec.motion else 0))
            assert np.abs(mine - theirs).max() <= ulp, f"frame {k}, matrix {i}"


@pytest.mark.parametrize("name", [name for name in STREAMS if version_of(name) in WRITTEN_VERSIONS])
def test_the_writer_rewrites_a_golden_stream_of_its_versions_byte_for_byte(name):
    """The records a golden version 5 or 9 stream decodes to, written again by today's writer,
    give the stream's bytes: the writer's half of the byte check, without a fit."""
    data = (GOLDEN / f"{name}.nfv").read_bytes()
    reader = StreamReader(io.BytesIO(data), name)
    out = io.BytesIO()
    writer = StreamWriter(out, reader.header)
    for k in range(len(reader.entries)):
        writer.write_frame(reader.read_frame(k))
    writer.close()
    assert out.getvalue() == data
