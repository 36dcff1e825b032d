"""Stream mutations for robustness tests and the reliability benchmark, the
way ``numpy.testing`` serves numpy's tests: a helper module of the package that
the package itself never imports (it needs the decoder, so it sits on top).

:func:`mutate` damages a stream the ways storage and networks do (bit flips,
cuts, lost or repeated spans) and the ways a hostile writer would (bodies
rewritten with absurd values and a fresh, valid checksum, so the parser under
the CRC is exercised too). :func:`read_everything` then drives the decoder
through the whole stream; a test asserts that only nfcodec's own errors come out.
:func:`spec_weights` and :func:`spec_render` decode a frame from SPEC.md alone, in
numpy, to check that the text and the reference decoder agree.
"""

from __future__ import annotations

import io
import random
import struct
import zlib
from typing import Any, BinaryIO

import msgpack
import numpy as np

import nfcodec
from nfcodec.format import Header, StreamReader
from nfcodec.format.container import PREAMBLE, RECORD_HEAD

#: Values a hostile body may put anywhere.
NASTY: list[Any] = [
    None, True, -1, 0, 1, 2**31, 2**32 - 1, 2**40, 2**63 - 1, -(2**63), 1e308, float("nan"), float("inf"),
    "", "iframe", "pframe", "index", "float16", "float64", b"", b"\x00" * 7, [], [0] * 3, [2**30, 2**30], {},
    {"dtype": "float32", "shape": [2**14, 2**14], "data": b""}, {"dtype": "float32", "shape": [1, 1], "data": b"\0\0\x80\x7f"},
]


class Pipe(io.RawIOBase):
    """A non-seekable binary file over bytes, as a pipe or socket would be."""

    def __init__(self, data: bytes) -> None:
        self._data = io.BytesIO(data)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readinto(self, buffer: Any) -> int:
        chunk = self._data.read(min(len(buffer), 4093))  # short reads, as pipes give
        buffer[: len(chunk)] = chunk
        return len(chunk)


def records(data: bytes) -> list[tuple[int, int]]:
    """(offset, size) of every record of an intact stream, header first."""
    spans, offset = [], PREAMBLE.size
    while offset + RECORD_HEAD.size <= len(data):
        sync, length, _ = RECORD_HEAD.unpack_from(data, offset)
        if sync != b"NFRC":
            break
        spans.append((offset, RECORD_HEAD.size + length))
        offset += RECORD_HEAD.size + length
    return spans


def _rewrite_body(rng: random.Random, data: bytearray) -> None:
    """Replace one value inside one record's body and fix its checksum."""
    offset, size = rng.choice(records(bytes(data)))
    try:
        body = msgpack.unpackb(bytes(data[offset + RECORD_HEAD.size : offset + size]), raw=False)
    except Exception:  # an earlier mutation already broke this record
        return
    target: Any = body
    for _ in range(rng.randint(1, 4)):
        slots = list(target) if isinstance(target, dict) else range(len(target)) if isinstance(target, list) else []
        if not slots:
            break
        slot = rng.choice(slots)
        if rng.random() < 0.5 or not isinstance(target[slot], (dict, list)):
            target[slot] = rng.choice(NASTY)
            break
        target = target[slot]
    payload = msgpack.packb(body, use_bin_type=True)
    data[offset : offset + size] = RECORD_HEAD.pack(b"NFRC", len(payload), zlib.crc32(payload)) + payload


def mutate(rng: random.Random, stream: bytes) -> bytes:
    """One randomly damaged copy of ``stream``."""
    data = bytearray(stream)
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        kind = rng.randrange(9)
        n = len(data)
        if n == 0:
            break
        at = rng.randrange(n)
        if kind == 0:  # bit flip
            data[at] ^= 1 << rng.randrange(8)
        elif kind == 1:  # random bytes
            data[at : at + rng.randint(1, 16)] = rng.randbytes(rng.randint(1, 16))
        elif kind == 2:  # cut
            del data[at:]
        elif kind == 3:  # lost span
            del data[at : at + rng.randint(1, 512)]
        elif kind == 4:  # repeated span
            data[at:at] = data[at : at + rng.randint(1, 512)]
        elif kind == 5:  # a length field that lies
            spans = records(bytes(data))
            if spans:
                offset, _ = rng.choice(spans)
                struct.pack_into("<I", data, offset + 4, rng.choice((0, 1, 2**28, 2**32 - 1, rng.randrange(2**20))))
        elif kind == 6 and records(bytes(data)):  # hostile body with a valid checksum
            _rewrite_body(rng, data)
        elif kind == 7:  # a fake record head in the middle
            data[at:at] = RECORD_HEAD.pack(b"NFRC", rng.randrange(2**16), rng.randrange(2**32))
        else:  # zeroed span, as a bad sector reads
            data[at : at + rng.randint(1, 4096)] = bytes(min(rng.randint(1, 4096), n - at))
    return bytes(data)


def read_everything(source: BinaryIO) -> int:
    """Open ``source`` and decode every frame it has, the way ``play`` does:
    a damaged frame is skipped. Returns the frames decoded."""
    decoded = 0
    with nfcodec.open(source, device="cpu") as stream:
        for k in stream.frame_numbers():
            try:
                stream.frame(k)
                decoded += 1
            except nfcodec.CorruptRecordError:
                pass
    return decoded


# -- a second decoder, written from SPEC.md alone ---------------------------------


def spec_axis(count: int, half_extent: float) -> np.ndarray:
    """Pixel-centre coordinates along one axis of a rendering ``count`` pixels
    long, in the float32 arithmetic SPEC.md section 3.1 pins down, one rounding per step."""
    f32 = np.float32
    v = np.arange(count, dtype=f32) * f32(2)
    v = v + f32(1)
    v = v / f32(count)
    v = v - f32(1)
    return v * f32(half_extent)


def spec_weights(reader: StreamReader, frame: int) -> list[np.ndarray]:
    """Layer weights of ``frame`` by SPEC.md section 4, in numpy float32: the I-frame's
    layers, then each update (B @ A) / r of the chain, in chain order."""
    chain = [frame]
    while reader.entries[chain[-1]].kind != "iframe":
        chain.append(reader.entries[chain[-1]].ref)
    weights = [w.copy() for w in reader.read_frame(chain.pop()).layers]
    for k in reversed(chain):
        record = reader.read_frame(k)
        if record.rank:
            weights = [w + (b @ a) / np.float32(record.rank) for w, a, b in zip(weights, record.lora_A, record.lora_B)]
    return weights


def spec_render(header: Header, weights: list[np.ndarray], width: int, height: int,
                dtype: type = np.float64) -> np.ndarray:
    """Render a frame by SPEC.md section 3 as an (H, W, 3) uint8 array: float32
    coordinates and phases as pinned there, then sin, cos and the MLP in ``dtype``."""
    longer = max(header.width, header.height)
    xs = spec_axis(width, header.width / longer)
    ys = spec_axis(height, header.height / longer)
    coords = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1).reshape(-1, 2)
    octaves = np.float32(2) ** np.arange(header.architecture.frequencies, dtype=np.float32)
    phases = (coords[:, :, None] * octaves).reshape(len(coords), -1).astype(dtype)
    h = np.concatenate([np.sin(phases), np.cos(phases)], axis=1)
    for i, w in enumerate(weights):
        w = w.astype(dtype)
        h = h @ w[:, :-1].T + w[:, -1]
        if i < len(weights) - 1:
            h = np.maximum(h, 0)
    pixels = np.rint(np.clip(h, 0, 1) * dtype(255)).astype(np.uint8)
    return pixels.reshape(height, width, 3)
