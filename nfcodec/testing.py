"""Stream mutations for robustness tests and the reliability benchmark, the
way ``numpy.testing`` serves numpy's tests: a helper module of the package that
the package itself never imports (it needs the decoder, so it sits on top).

:func:`mutate` damages a stream the ways storage and networks do (bit flips,
cuts, lost or repeated spans) and the ways a hostile writer would (bodies
rewritten with absurd values and a fresh, valid checksum, so the parser under
the CRC is exercised too). :func:`read_everything` then drives the decoder
through the whole stream; a test asserts that only nfcodec's own errors come out.
:class:`SpecStream` and :func:`spec_render` decode a frame from SPEC.md alone, in
plain Python and numpy, to check that the text and the reference decoder agree.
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
from nfcodec.coding.leb128 import leb128
from nfcodec.format import READABLE_VERSIONS, Header, LatentArchitecture, features
from nfcodec.format.framing import PREAMBLE, head_size, parse_head

#: Values a hostile body may put anywhere.
NASTY: list[Any] = [
    None, True, -1, 0, 1, 2**31, 2**32 - 1, 2**40, 2**63 - 1, -(2**63), 1e308, float("nan"), float("inf"),
    "", "iframe", "pframe", "index", "float16", "float64", b"", b"\x00" * 7, [], [0] * 3, [2**30, 2**30], {},
    {"dtype": "float32", "shape": [2**14, 2**14], "data": b""}, {"dtype": "float32", "shape": [1, 1], "data": b"\0\0\x80\x7f"},
    b"\xff" * 5, b"\x00\xff\xff\x02\xff", b"\x01\x00\x00\x00", b"\x00\x00\x00\x00", b"\x80\x80\x80\x80\x01",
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


def _version(data: bytes) -> int:
    """The preamble's version of ``data``, taken as 3 where it has none this reader reads."""
    version = PREAMBLE.unpack_from(data)[1] if len(data) >= PREAMBLE.size else 3
    return version if version in READABLE_VERSIONS else 3


def records(data: bytes) -> list[tuple[int, int]]:
    """(offset, size) of every record of an intact stream, header first."""
    version, spans, offset = _version(data), [], PREAMBLE.size
    while (head := head_length(data, offset)) is not None:
        parsed = parse_head(data[offset:offset + head_size(version)], version)
        assert parsed is not None, f"an intact head at byte {offset}"
        length = parsed[0]
        spans.append((offset, head + length))
        offset += head + length
    return spans


def head_length(data: bytes, offset: int) -> int | None:
    """Bytes of the intact record head at ``offset`` (None when there is none)."""
    version = _version(data)
    try:
        parsed = parse_head(data[offset:offset + head_size(version)], version)
    except nfcodec.CorruptRecordError:
        return None
    return None if parsed is None else parsed[2]


def reframe(data: bytes, span: tuple[int, int], body: Any) -> bytes:
    """``data`` with the record at ``span`` replaced by ``body``, framed with a valid checksum."""
    offset, size = span
    payload = msgpack.packb(body, use_bin_type=True)
    return data[:offset] + fake_head(_version(data), len(payload), zlib.crc32(payload)) + payload + data[offset + size:]


def body_of(data: bytes, span: tuple[int, int]) -> Any:
    """The decoded body of the record at ``span``."""
    offset, size = span
    head = head_length(data, offset)
    assert head is not None, f"a record at byte {offset}"
    return msgpack.unpackb(bytes(data[offset + head : offset + size]), raw=False)


def fake_head(version: int, length: int, crc: int) -> bytes:
    """A record head of format ``version`` claiming ``length`` body bytes and checksum ``crc``."""
    if features(version).head == "u32":
        return struct.pack("<4sII", b"NFRC", length, crc)
    return b"NFRC" + leb128(length) + struct.pack("<I", crc)


def _rewrite_body(rng: random.Random, data: bytearray) -> None:
    """Replace one value inside one record's body and fix its checksum."""
    span = rng.choice(records(bytes(data)))
    try:
        body = body_of(bytes(data), span)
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
    data[:] = reframe(bytes(data), span, body)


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
                offset = rng.choice(spans)[0]
                lie = rng.choice((0, 1, 2**28, 2**32 - 1, rng.randrange(2**20)))
                if features(_version(bytes(data))).head == "u32":
                    struct.pack_into("<I", data, offset + 4, lie)
                else:
                    data[offset + 4 : offset + 4 + rng.randint(1, 4)] = leb128(lie)
        elif kind == 6 and records(bytes(data)):  # hostile body with a valid checksum
            _rewrite_body(rng, data)
        elif kind == 7:  # a fake record head in the middle
            data[at:at] = fake_head(_version(bytes(data)), rng.randrange(2**16), rng.randrange(2**32))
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


#: SPEC.md section 8 as the spec decoder reads it, kept apart from the reader's own table
#: (``nfcodec.format.versions``) so that the two are checked against each other: per version 3 to 13,
#: (header steps, motion, predicted grids and an index of sizes, 4-bit decay codes, decay codes
#: in the rANS stream, contexts and a folded index, a motion grid that may be predicted, a P-frame's
#: residual of its finest grid, B-frames and an index of kinds).
SPEC_VERSIONS = {3: (False,) * 9, 4: (False,) * 9,
                 5: (True, False, False, False, False, False, False, False, False),
                 6: (True, True, False, False, False, False, False, False, False),
                 7: (True, True, True, True, False, False, False, False, False),
                 8: (True, True, True, False, True, False, False, False, False),
                 9: (True, True, True, False, True, True, False, False, False),
                 10: (True, True, True, False, True, True, True, False, False),
                 11: (True, True, True, False, True, True, True, False, False),
                 12: (True, True, True, False, True, True, True, True, False),
                 13: (True, True, True, False, True, True, True, True, True),
                 14: (True, True, True, False, True, True, True, True, True)}  # 14: a B-frame's two motion grids


class SpecStream:
    """A version 3 to 14 stream parsed by SPEC.md alone: its own framing, msgpack bodies,
    priors, frequency tables, context model and rANS decoder in plain Python (slow, and exact),
    and the motion of section 4.1 in binary64."""

    def __init__(self, data: bytes) -> None:
        assert data[:8] == b"\x89NFV\r\n\x1a\n"
        self.version = struct.unpack_from("<I", data, 8)[0]
        (steps, motion, self._predicted, self._nibbles, self._packed, self._contexts,
         self._predicted_motion, self._residual, self._bframes) = SPEC_VERSIONS[self.version]
        bodies, offset = [], 12
        while offset < len(data) and data[offset:offset + 4] == b"NFRC":
            length, at = _spec_leb128(data, offset + 4)
            crc = struct.unpack_from("<I", data, at)[0]
            body = data[at + 4 : at + 4 + length]
            assert zlib.crc32(body) == crc
            bodies.append(msgpack.unpackb(body, raw=False))
            offset = at + 4 + length
        self.header = bodies[0]
        self.frames = [b for b in bodies[1:] if b[0] in ((0, 1, 3) if self._bframes else (0, 1))]
        listed = [b[1] for b in bodies[1:] if b[0] == 2]
        #: From version 7, the index's (size, distance) per frame (and a B-frame's distance ahead), as
        #: SPEC.md's "Index record" reads them.
        self.index = _spec_index(listed[0], self._contexts, self._bframes) if listed and self._predicted else None
        arch = self.header["architecture"]
        self.latent = arch["encoding"] == "latent"
        first = arch["levels"] if self.latent else 4 * arch["frequencies"]
        dims = [first] + [arch["hidden_width"]] * arch["hidden_layers"] + [3]
        self.shapes = [(dims[i + 1], dims[i] + 1) for i in range(len(dims) - 1)]
        if self.latent:
            w, h = self.header["width"], self.header["height"]
            self.shapes = [(-(-h // 2**k), -(-w // 2**k)) for k in range(arch["levels"])] + self.shapes
        block = arch.get("motion_block") if motion else None
        assert (block is not None) == motion
        self._steps = steps
        self.motion = None if block is None else (2 * -(-self.header["height"] // block), -(-self.header["width"] // block))
        self._decoded: dict[int, list[np.ndarray]] = {}

    def weights(self, frame: int) -> list[np.ndarray]:
        """Parameter matrices of ``frame`` by SPEC.md section 4, in numpy float32: an I-frame's, a
        P-frame's reference's plus its update (B @ A) / r_i (and a version 12 P-frame's residual R of
        the first matrix after it), a B-frame's update added to the blend of its two references
        (from version 14 each moved by its own motion grid before the blend)."""
        if frame not in self._decoded:
            self._decoded[frame] = self._weights(frame)
        return self._decoded[frame]

    def _weights(self, frame: int) -> list[np.ndarray]:
        body = self.frames[frame]
        steps = self.header["steps"] if self._steps else {}
        levels = self.header["architecture"]["levels"] if self.latent else 0
        if body[0] == 0:
            if len(body) == 5:  # modelled grids (version 11)
                assert self.version >= 11
                return _spec_modelled(body, self.shapes, steps["iframe"], levels)
            weights = self._tensors(body, self.shapes, steps.get("iframe"))
            if self._predicted:
                weights = [spec_unpredict(g, s) for g, s in zip(weights[:levels], steps["iframe"])] + weights[levels:]
            return weights
        if body[0] == 3:  # a B-frame: [3, frame, back, ahead, rank, data]
            back, ahead = body[2], body[3]
            for ref in (frame - back, frame + ahead):
                assert self.frames[ref][0] in (0, 1), "a B-frame refers to I- and P-frames only"
            a, b = np.float32(ahead / (back + ahead)), np.float32(back / (back + ahead))
            pair = (self.weights(frame - back), self.weights(frame + ahead))
            weights = [x * a + y * b for x, y in zip(*pair)]
            rank = body[4]
        else:
            assert self.frames[frame - body[2]][0] in (0, 1), "a P-frame refers to an I- or P-frame"
            weights, rank = self.weights(frame - body[2]), body[3]
        if not rank:
            return weights
        ranks = [min(rank, *shape) if self.latent else rank for shape in self.shapes]
        shapes = [(r, c) for r, (_, c) in zip(ranks, self.shapes)] + [(o, r) for r, (o, _) in zip(ranks, self.shapes)]
        flagged = bool(self.motion) and self._predicted_motion
        dense = bool(self.motion) and self._residual
        both = body[0] == 3 and bool(self.motion) and self.version >= 14  # two grids: each reference moved apart
        grid = self.motion and ((2 * self.motion[0], self.motion[1]) if both else self.motion)
        factors = self._tensors(body, ([grid] if grid else []) + shapes
                                + ([self.shapes[0]] if dense else []), steps.get("pframe"),
                                self._nibbles, self._packed, self._contexts, flagged)
        residual = factors.pop() if dense else None
        if self.motion:
            motion = factors.pop(0)
            if flagged and _spec_leb128(body[-1], 0)[0] & 1:  # each grid's dy rows, then its dx rows, each predicted alone
                bands, code = len(motion) // (self.motion[0] // 2), steps["pframe"][0]
                motion = np.concatenate([spec_unpredict(band, code) for band in np.split(motion, bands)])
            size = (self.header["width"], self.header["height"])
            if both:
                half = self.motion[0]
                moved = [[spec_warp(g, m, *size) for g in w[:levels]] + w[levels:]
                         for w, m in zip(pair, (motion[:half], motion[half:]))]
                weights = [x * a + y * b for x, y in zip(*moved)]
            else:
                weights = [spec_warp(g, motion, *size) for g in weights[:levels]] + weights[levels:]
        a, b = factors[:len(self.shapes)], factors[len(self.shapes):]
        weights = [w + (bb @ aa) / np.float32(r) for w, aa, bb, r in zip(weights, a, b, ranks)]
        if residual is not None:
            weights[0] = weights[0] + residual
        return weights

    @staticmethod
    def _tensors(body: list, shapes: list[tuple[int, int]], steps: list[int] | None,
                 coded: bool = False, packed: bool = False, contexts: bool = False,
                 flagged: bool = False) -> list[np.ndarray]:
        """The tensors of a record's priors and code: each with its own step, peak and decay
        (versions 3 and 4), or the header's ``steps`` under one peak (version 5), a version 7
        P-frame's decays given by 4-bit codes (``coded``), a version 8 P-frame's in its rANS
        stream, after its peak in one bin (``packed``), a version 9 P-frame's from 32 codes,
        16 of them by contexts (``contexts``); a version 10 P-frame with motion (``flagged``) has
        2 P + a flag where the peak P was."""
        if packed:
            assert steps is not None, "packed P-frames take the header's step codes"
            peak, at = _spec_leb128(body[-1], 0)
            if flagged:
                assert peak & 1 == 0 or peak > 1, "no prediction flag with a peak of 0"
                peak >>= 1
            code = body[-1][at:]
            assert not code.endswith(b"\0")
            words = list(struct.unpack(f"<{-(-len(code) // 4)}I", code + bytes(-len(code) % 4)))
            state = _spec_start(words)
            table = SPEC_CONTEXT_WEIGHTS if contexts else SPEC_DECAY_WEIGHTS
            if peak:
                codes, state = _spec_symbols(state, words, [w * 4096 for w in table], len(steps))
            else:
                codes = [0] * len(steps)
            return _spec_decode(state, words, shapes, [(step, peak, code) for step, code in zip(steps, codes)], True)
        priors, code = body[-2], body[-1]
        params, at = [], 0
        if steps is not None:
            assert len(steps) == len(shapes)
            peak, at = _spec_leb128(priors, 0)
            if coded and peak:
                nibbles = [(priors[at + i // 2] >> 4 * (i % 2)) & 15 for i in range(len(steps))]
                decays = [SPEC_DECAYS[n] for n in nibbles]
                at += (len(steps) + 1) // 2
            else:
                decays = [priors[at + i] if peak else 0 for i in range(len(steps))]
                at += len(steps) if peak else 0
            params = list(zip(steps, [peak] * len(steps), decays))
        else:
            for _ in shapes:
                step = priors[at]
                peak, at = _spec_leb128(priors, at + 1)
                decay = 0
                if peak:
                    decay, at = priors[at], at + 1
                params.append((step, peak, decay))
        assert at == len(priors)
        words = list(struct.unpack(f"<{len(code) // 4}I", code))
        return _spec_decode(_spec_start(words), words, shapes, params)


def _spec_start(words: list[int]) -> int:
    """The rANS state a stream of ``words`` starts from (SPEC.md, "rANS stream"), popping its words."""
    state = words.pop() if words else 0
    if words:
        state = (state << 32) | words.pop()
    return state


def _spec_symbols(state: int, words: list[int], freq: list[int], count: int) -> tuple[list[int], int]:
    """``count`` symbol indices under frequencies ``freq`` from the rANS ``state`` and ``words``, and the state after."""
    left = [0]
    for f in freq:
        left.append(left[-1] + f)
    out = []
    for _ in range(count):
        quantile = state & 0xFFFFFF
        i = next(j for j in range(len(freq)) if left[j + 1] > quantile)
        state = (state >> 24) * freq[i] + quantile - left[i]
        if state < 1 << 32 and words:
            state = (state << 32) | words.pop()
        out.append(i)
    return out, state


def _spec_decode(state: int, words: list[int], shapes: list[tuple[int, int]],
                 params: list[tuple[int, int, int]], by_code: bool = False) -> list[np.ndarray]:
    """The tensors of ``shapes`` under their (step, peak, decay), or with ``by_code`` their
    (step, peak, decay code), a code k >= 16 giving each element the decay of code
    min(15, k - 16 + (0, 2, 4, 5)[c]), c = min(3, min(|left|, 2) + min(|up|, 2)), from the
    rANS ``state`` and ``words``, which they use up."""
    out = []
    for (rows, cols), (step, peak, decay) in zip(shapes, params):
        q = [[0] * cols for _ in range(rows)]
        if peak and by_code and decay >= 16:
            tables = [_spec_frequencies(peak, SPEC_DECAYS[min(15, decay - 16 + shift)]) for shift in (0, 2, 4, 5)]
            for i in range(rows):
                for j in range(cols):
                    left = min(2, abs(q[i][j - 1])) if j > 0 else 0
                    up = min(2, abs(q[i - 1][j])) if i > 0 else 0
                    (index,), state = _spec_symbols(state, words, tables[min(3, left + up)], 1)
                    q[i][j] = index - peak
        elif peak:
            indices, state = _spec_symbols(state, words, _spec_frequencies(peak, SPEC_DECAYS[decay] if by_code else decay),
                                           rows * cols)
            q = [[indices[i * cols + j] - peak for j in range(cols)] for i in range(rows)]
        value = np.float32((4 + step % 4) * 2.0 ** -(step // 4 + 2))
        out.append(np.array(q, np.float32).reshape(rows, cols) * value)
    assert state == 0 and not words
    return out


def _spec_modelled(body: list, shapes: list[tuple[int, int]], steps: list[int], levels: int) -> list[np.ndarray]:
    """A version 11 I-frame of 5 elements by SPEC.md section 2.5, "Modelled grids": its grids
    rebuilt front by front from the context model's predictions and tables, then its layers."""
    priors, code, model = body[2], body[3], body[4]
    assert len(model) == 164
    peak, at = _spec_leb128(priors, 0)
    decays = list(priors[at:]) if peak else [0] * len(steps)
    assert len(decays) == len(steps)  # the grids' decays are not read
    signed = [b - 256 if b > 127 else b for b in model[:128]]
    w1, w2, w3 = signed[:48], signed[48:112], signed[112:128]
    biases = [int.from_bytes(model[128 + 2 * i:130 + 2 * i], "little", signed=True) for i in range(18)]
    layers = [(w1, biases[:8], 6, True), (w2, biases[8:16], 8, True), (w3, biases[16:], 8, False)]
    table_of: dict[tuple[int, int], list[int]] = {}
    words = list(struct.unpack(f"<{len(code) // 4}I", code))
    state = _spec_start(words)
    out = []
    for (rows, cols), step in zip(shapes[:levels], steps):
        q = [[0] * cols for _ in range(rows)]
        for t in range(2 * (rows - 1) + cols):
            for i in range(max(0, -(-(t - cols + 1) // 2)), min(rows - 1, t // 2) + 1):
                j = t - 2 * i
                a = [256 * max(-255, min(255, q[i + di][j + dj] if 0 <= i + di and 0 <= j + dj < cols else 0))
                     for di, dj in ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, -2), (-2, 0))]
                for weights, bias, inputs, relu in layers:
                    a = [(sum(weights[o * inputs + n] * a[n] for n in range(inputs)) + 32 * bias[o]) // 32
                         for o in range(len(bias))]
                    a = [max(0, v) for v in a] if relu else a
                h = max(-(1 << 16), min(1 << 16, (a[0] + 64) // 128))
                k = max(0, min(31, (a[1] + 128) // 256))
                e = 0
                if peak:
                    if (k, h % 2) not in table_of:
                        table_of[(k, h % 2)] = _spec_frequencies(peak, SPEC_MODEL_DECAYS[k], split=h % 2 == 1)
                    (index,), state = _spec_symbols(state, words, table_of[(k, h % 2)], 1)
                    e = index - peak
                q[i][j] = h // 2 + e
                assert abs(q[i][j]) <= 1 << 15
        value = np.float32((4 + step % 4) * 2.0 ** -(step // 4 + 2))
        out.append(np.array(q, np.float32) * value)
    return out + _spec_decode(state, words, shapes[levels:], [(s, peak, d) for s, d in zip(steps[levels:], decays[levels:])])


def spec_unpredict(grid: np.ndarray, step: int) -> np.ndarray:
    """A version 7 I-frame's grid from the residuals it stores (as values e x step), by SPEC.md
    section 2, "Predicted grids": each integer rebuilt in row-major order from its prediction."""
    value = (4 + step % 4) * 2.0 ** -(step // 4 + 2)
    e = [[int(v) for v in row] for row in np.rint(grid.astype(np.float64) / value)]
    q = [[0] * len(e[0]) for _ in e]
    for i, row in enumerate(e):
        for j, residual in enumerate(row):
            if i == 0:
                guess = q[0][j - 1] if j else 0
            elif j == 0:
                guess = q[i - 1][0]
            else:
                guess = (3 * q[i][j - 1] + 2 * q[i - 1][j] - q[i - 1][j - 1] + 2) // 4
            q[i][j] = residual + guess
    return np.array(q, np.float32) * np.float32(value)


#: SPEC.md section 2, "Priors": the decay of each code of a version 7 to 9 P-frame.
SPEC_DECAYS = (0, 1, 7, 23, 52, 90, 128, 162, 189, 210, 224, 235, 242, 246, 250, 252)
#: SPEC.md's weights of the 16 decay codes in a version 8 P-frame (each code's frequency is 4096 x its weight).
SPEC_DECAY_WEIGHTS = (1490, 5, 81, 212, 408, 670, 726, 353, 109, 24, 4, 4, 5, 1, 1, 3)
#: SPEC.md section 2.5, "Modelled grids": the decay of each of the context model's 32 codes.
SPEC_MODEL_DECAYS = (5, 9, 14, 22, 32, 44, 57, 72, 87, 102, 118, 132, 146, 159, 171, 182,
                     191, 200, 208, 214, 220, 225, 230, 233, 237, 239, 242, 244, 246, 247, 249, 250)
#: SPEC.md's weights of the 32 decay codes in a version 9 P-frame.
SPEC_CONTEXT_WEIGHTS = (715, 4, 2, 157, 65, 461, 1633, 133, 4, 2, 2, 2, 2, 2, 2, 2,
                        2, 2, 78, 214, 439, 141, 14, 2, 2, 2, 2, 2, 2, 2, 2, 2)


def _spec_index(entries: bytes, folded: bool, kinds: bool = False) -> list[tuple[int, ...]]:
    """(size, distance) per frame of a version 7 to 13 index's bin: two LEB128s (7, 8), or t
    alone for a P-frame at distance 1 (t odd, size t // 2), else t and the distance (9 to 12);
    in version 13 (``kinds``) t and u, the distance u // 2, and for u odd a B-frame's distance ahead
    after them, as (size, distance, ahead)."""
    rows: list[tuple[int, ...]] = []
    at = 0
    while at < len(entries):
        value, at = _spec_leb128(entries, at)
        if folded and value % 2:
            rows.append((value // 2, 1))
            continue
        distance, at = _spec_leb128(entries, at)
        if kinds and distance % 2:
            ahead, at = _spec_leb128(entries, at)
            rows.append((value // 2, distance // 2, ahead))
            continue
        distance = distance // 2 if kinds else distance
        assert not folded or distance != 1
        rows.append((value // 2 if folded else value, distance))
    return rows


def _spec_leb128(data: bytes, at: int) -> tuple[int, int]:
    """An unsigned LEB128 at ``at`` and the offset after it."""
    value = shift = 0
    while True:
        byte = data[at]
        value |= (byte & 0x7F) << shift
        shift, at = shift + 7, at + 1
        if not byte & 0x80:
            return value, at


def _spec_frequencies(peak: int, decay: int, split: bool = False) -> list[int]:
    w = [1 << 32]
    for _ in range(peak):
        w.append(w[-1] * decay >> 8)
    weights = w[::-1] + w[:-1] if split else w[:0:-1] + w
    free = (1 << 24) - len(weights)
    total = sum(weights)
    shares = [x * free // total for x in weights]
    shares[peak] += free - sum(shares)
    return [x + 1 for x in shares]


def _spec_keys(d: np.ndarray, a: float = -0.5) -> np.ndarray:
    """Keys' cubic kernel k_a at offsets ``d`` (SPEC.md section 3.2)."""
    d = np.abs(d)
    return np.where(d <= 1, (a + 2) * d**3 - (a + 3) * d**2 + 1,
                    np.where(d < 2, a * d**3 - 5 * a * d**2 + 8 * a * d - 4 * a, 0.0))


def _spec_grid(grid: np.ndarray, width: int, height: int, kernel: float = -0.5) -> np.ndarray:
    """Grid ``grid`` read at every pixel centre of a ``width`` x ``height`` rendering: the
    4 x 4 sum of SPEC.md section 3.2 per pixel with k_a, a = ``kernel``, in binary64."""
    rows, cols = grid.shape
    u = ((2 * np.arange(width) + 1) * cols - width) / (2 * width)
    v = ((2 * np.arange(height) + 1) * rows - height) / (2 * height)
    j0, i0 = np.floor(u).astype(int), np.floor(v).astype(int)
    out = np.zeros((height, width))
    for a in range(-1, 3):
        for b in range(-1, 3):
            weight = _spec_keys(v - i0 - a, kernel)[:, None] * _spec_keys(u - j0 - b, kernel)[None, :]
            out += weight * grid.astype(np.float64)[np.clip(i0 + a, 0, rows - 1)[:, None], np.clip(j0 + b, 0, cols - 1)[None, :]]
    return out.reshape(-1)


def spec_warp(grid: np.ndarray, motion: np.ndarray, width: int, height: int) -> np.ndarray:
    """``grid`` moved by the (2m, n) ``motion`` of a ``width`` x ``height`` stream, by SPEC.md
    section 4.1 in binary64 (returned in float32, as the decoder holds grids)."""
    rows, cols = grid.shape
    m = motion.shape[0] // 2
    dy = _spec_grid(motion[:m], cols, rows).reshape(rows, cols)
    dx = _spec_grid(motion[m:], cols, rows).reshape(rows, cols)
    v = np.arange(rows)[:, None] + dy * rows / height
    u = np.arange(cols)[None, :] + dx * cols / width
    i0, j0 = np.floor(v).astype(int), np.floor(u).astype(int)
    out = np.zeros((rows, cols))
    for a in range(-1, 3):
        for b in range(-1, 3):
            out += _spec_keys(v - i0 - a) * _spec_keys(u - j0 - b) * \
                grid.astype(np.float64)[np.clip(i0 + a, 0, rows - 1), np.clip(j0 + b, 0, cols - 1)]
    return out.astype(np.float32)


def spec_render(header: Header, weights: list[np.ndarray], width: int, height: int,
                dtype: type = np.float64) -> np.ndarray:
    """Render a frame by SPEC.md section 3 as an (H, W, 3) uint8 array. The frequency MLP:
    float32 coordinates and phases as pinned there, then sin, cos and the MLP in ``dtype``;
    the latent-grid field: its grids read by the 4 x 4 sum of section 3.2, then the MLP."""
    if isinstance(header.architecture, LatentArchitecture):
        levels = header.architecture.levels
        h: np.ndarray = np.stack([_spec_grid(g, width, height, -0.75 if level == 0 else -0.5)
                      for level, g in enumerate(weights[:levels])], axis=1).astype(dtype)
        weights = weights[levels:]
    else:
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
