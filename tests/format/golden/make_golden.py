"""Makes the golden streams of tests/format/golden: small streams of every format version 1 to 14 and
what they decode to. Run by hand only, never by the tests.

These files were made with nfcodec 0.9.6's writers at commit bb0ba5b (the last commit whose
production code still wrote versions 1 to 8), by::

    git worktree add /tmp/golden bb0ba5b && cp tests/format/golden/make_golden.py /tmp/golden/tests/format/golden/
    cd /tmp/golden && python -m tests.format.golden.make_golden tests/format/golden   # then copy the files back

Later commits' writers write versions 5 and 9 (then 10) only, so the streams of versions 1 to 9 come
from bb0ba5b alone. The version 10 streams were made by nfcodec 0.9.8's writer at 4deba92, the
first to write it, the version 11 streams by the writer after it, the version 12 streams by the
writer of nfcodec 0.9.8 after that, the version 13 streams by the writer after that, and the version
14 streams by the writer after that, each by
``python -m tests.format.golden.make_golden --current tests/format/golden`` (which makes the
current version's streams only). Each
stream ``NAME.nfv`` comes with ``NAME.npz``: ``frames`` (every frame as ``nfcodec.open(path)[k]``
renders it, uint8, (n, H, W, 3)) and ``w{k}_{i}`` (matrix i of frame k's field, float32).
The streams, by version (the versions that have both field kinds have one stream of each):

- v1_mlp: msgpack tensor maps, float16, a u32 record length; v2_mlp_float32 and
  v2_mlp_int_deflate: version 2's ``coding`` (int8 I-frames, int6 factors, deflated);
- v3_mlp, v4_mlp, v4_latent: entropy-coded tensors, each with its own step, peak and decay;
- v5_mlp_draft: a real encode with the draft preset, as the mlp, draft and paper presets write
  version 5 today; v5_latent: the latent field without motion, steps in the header;
- v6_moving, v7_moving, v8_moving: the latent field with motion, the same integers as v9_moving
  in each version's records (u8 decays and an index of offsets; 4-bit decay codes, predicted
  grids and an index of sizes; decay codes in the rANS stream);
- v9_moving: contexted tensors (a clustered motion grid and factors); v9_default: a real
  encode with the default preset;
- v10_moving: v9_moving's records, frame 2's motion grid made a smooth pan that the writer codes
  predicted (frame 1's as it is); v10_default: a real encode with the default preset;
- v11_moving: v10_moving's records as today's writer writes them; v11_modelled: at 48x32, an
  I-frame of a noisy checkerboard that a context model made by hand codes (modelled grids), then
  P-frames without motion; v11_default: a real encode with the default preset (its I-frame, too
  small for a model to pay, has predicted grids);
- v12_moving: v11_moving's records, each P-frame with a residual of grid 0 (a clustered patch in
  frame 1, none in frame 2); v12_default: a real encode with the default preset;
- v13_bframes: v12_moving's records in five frames: frame 1's as a B-frame on frames 0 and 2,
  frame 2's on frame 0 (distance 2), a repeat of the blend of frames 2 and 4 as B-frame 3, and
  frame 1's again as frame 4 on frame 2; v13_default: 4 frames of a real encode with the default
  preset (an I-frame, a B-frame, a P-frame at distance 2, the last frame a P-frame at distance 1);
- v14_bframes: v13_bframes's records, B-frame 1 with two motion grids (frame 2's pan, to move frame
  0, and its negation, to move frame 2), which the writer codes predicted; v14_default: 4 frames
  of a real encode with the default preset (an I-frame, a B-frame that repeats the blend, then
  P-frames at distances 2 and 1).
"""

from __future__ import annotations

import io
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

import nfcodec
from nfcodec.format import Architecture, BFrame, Coding, Header, IFrame, LatentArchitecture, PFrame, StepCodes
from nfcodec.format.records import Index, IndexEntry

MLP = Architecture(frequencies=2, hidden_width=4, hidden_layers=1)
LATENT = LatentArchitecture(levels=2, hidden_width=4, hidden_layers=1)
MOVING = replace(LATENT, motion_block=4)
#: Step codes of I-frame matrices (2^-6), factors A (2^-6) and B (0.01), motion (2^-3) and a residual (2^-5).
MATRIX, A, B, MOTION, RESIDUAL = 24, 24, 29, 12, 20
SMALL, LARGE = (8, 6), (16, 12)
#: The version 11 stream's size: grids large enough for a context model to pay for its 164 bytes.
WIDE = (48, 32)


def header(architecture, size=SMALL, **changes) -> Header:
    """A test stream's header of ``architecture`` at ``size`` (width, height)."""
    return Header(width=size[0], height=size[1], fps=(25, 1), mode="sequential", rank=2,
                  architecture=architecture, encoder="golden", **changes)


def stream_bytes(version: int, head: Header, records: list, header_body: dict | None = None) -> bytes:
    """The whole stream of ``records`` under ``head`` in format ``version``: its preamble, the
    header (``header_body`` where the version's header is not ``head.to_body()``), the records
    as that version writes them, the index and the footer (0.9.6's container module)."""
    from nfcodec.format.container import FOOTER, FOOTER_MAGIC, MAGIC, PREAMBLE, pack_record

    out = bytearray(PREAMBLE.pack(MAGIC, version) + pack_record(header_body or head.to_body(), version))
    entries = []
    for record in records:
        body = record.to_body(head) if head.coding is not None else record.to_body(head, version)
        data = pack_record(body, version)
        ref = record.ref if isinstance(record, PFrame) else None
        entries.append(IndexEntry(record.frame, len(out), record.type, ref, len(data)))
        out += data
    index = len(out)
    return bytes(out + pack_record(Index(entries).to_body(version), version) + FOOTER.pack(index, FOOTER_MAGIC))


def gaussian(rng, shapes, scale: float) -> list[np.ndarray]:
    return [(scale * rng.standard_normal(shape)).astype(np.float32) for shape in shapes]


def frames(head: Header, seed: int, steps: bool) -> list:
    """An I-frame, two P-frames on the frame before, and a rank-0 repeat of ``head``'s field
    (each record with its step codes where ``steps``: versions 3 and 4)."""
    rng = np.random.default_rng(seed)
    arch, size = head.architecture, (head.width, head.height)
    matrices = arch.matrix_shapes(*size)
    out = [IFrame(0, gaussian(rng, matrices, 0.3), [MATRIX] * len(matrices) if steps else None)]
    for k in (1, 2):
        factors = arch.factor_shapes(2, *size)
        a, b = gaussian(rng, factors[:len(matrices)], 1.0), gaussian(rng, factors[len(matrices):], 0.05)
        out.append(PFrame(k, k - 1, 2, a, b, [A] * len(a) + [B] * len(b) if steps else None))
    out.append(PFrame(3, 2, 0, [], []))
    return out


def moving_frames(head: Header) -> list:
    """As :func:`frames`, with motion, its motion grids and factors clustered so that the
    version 9 writer codes some of them by contexts."""
    rng = np.random.default_rng(9)
    size = (head.width, head.height)
    matrices = MOVING.matrix_shapes(*size)
    out = [IFrame(0, gaussian(rng, matrices, 0.3))]
    for k in (1, 2):
        factors = MOVING.factor_shapes(2, *size)
        a, b = gaussian(rng, factors[:len(matrices)], 1.0), gaussian(rng, factors[len(matrices):], 0.05)
        rows, columns = MOVING.motion_shape(*size)
        motion = np.zeros((rows, columns), np.float32)
        motion[1:3, 1:3] = rng.normal(0, 2.0, (2, 2))
        motion[rows // 2 + 1:rows // 2 + 3, 1:3] = rng.normal(0, 2.0, (2, 2))
        a[0][:, columns:] = 0  # grid 0's A: its right-hand columns still
        out.append(PFrame(k, k - 1, 2, a, b, motion=motion))
    out.append(PFrame(3, 2, 0, [], []))
    return out


def with_steps(head: Header) -> Header:
    """``head`` with step codes in its header (version 5 on)."""
    arch, size = head.architecture, (head.width, head.height)
    count = len(arch.matrix_shapes(*size))
    motion = (MOTION,) if arch.motion_shape(*size) else ()
    return replace(head, steps=StepCodes((MATRIX,) * count, motion + (A,) * count + (B,) * count))


def synthetic() -> dict[str, bytes]:
    """The streams made from :func:`frames`, :func:`moving_frames` and each version's writer."""
    streams = {}
    v2 = header(MLP, coding=Coding("float16", "float16", None))
    v1_body = {k: v for k, v in v2.to_body().items() if k != "coding"} | {"dtype": "float16"}
    streams["v1_mlp"] = stream_bytes(1, v2, frames(v2, 1, False), v1_body)
    for name, coding in (("float32", Coding()), ("int_deflate", Coding("int8", "int6", "deflate"))):
        head = header(MLP, coding=coding)
        streams[f"v2_mlp_{name}"] = stream_bytes(2, head, frames(head, 2, False))
    streams["v3_mlp"] = stream_bytes(3, header(MLP), frames(header(MLP), 3, True))
    streams["v4_mlp"] = stream_bytes(4, header(MLP), frames(header(MLP), 4, True))
    streams["v4_latent"] = stream_bytes(4, header(LATENT, LARGE), frames(header(LATENT, LARGE), 5, True))
    five = with_steps(header(LATENT, LARGE))
    streams["v5_latent"] = stream_bytes(5, five, frames(five, 6, False))
    moving = with_steps(header(MOVING, LARGE))
    records = moving_frames(moving)
    for version in (6, 7, 8, 9):
        streams[f"v{version}_moving"] = stream_bytes(version, moving, records)
    return streams


def encoded(preset: str, size: tuple[int, int], count: int, **steps) -> bytes:
    """``count`` frames of the synthetic sample at ``size``, encoded with ``preset`` by today's encoder."""
    from nfcodec.encoder import Encoder, EncodeSettings
    from nfcodec.media import read_frames

    sample = Path(__file__).resolve().parents[3] / "samples" / "synthetic_64x48.mp4"
    buffer = io.BytesIO()
    encoder = Encoder(buffer, EncodeSettings(preset=preset, **steps), width=size[0], height=size[1], fps=(24, 1),
                      device="cpu")
    for image in read_frames(str(sample), size=size, count=count):
        encoder.encode(image)
    encoder.close()
    return buffer.getvalue()


def expected(data: bytes) -> dict[str, np.ndarray]:
    """What ``data`` decodes to: every frame and every frame's matrices."""
    out = {}
    with nfcodec.open(io.BytesIO(data), device="cpu") as stream:
        out["frames"] = np.stack([stream[k] for k in range(len(stream))])
        for k in range(len(stream)):
            for i, w in enumerate(stream.weights(k)):
                out[f"w{k}_{i}"] = w.numpy().astype(np.float32)
    return out


def checkerboard_model():
    """A context model made by hand for a checkerboard: the mean -3/4 of the left neighbour plus
    1/4 of the one two to the left (each through a ReLU pair, odd half steps where they disagree),
    decay code 14 everywhere."""
    from nfcodec.coding.context_model import ContextModel

    w1, w2, w3 = np.zeros((8, 6), np.int64), np.zeros((8, 8), np.int64), np.zeros((2, 8), np.int64)
    w1[0, 3], w1[1, 3], w1[2, 4], w1[3, 4] = 32, -32, 32, -32  # relu(left), relu(-left), the same of (0, -2)
    w2[np.arange(4), np.arange(4)] = 32
    w3[0, :4] = (-24, 24, 8, -8)
    return ContextModel((w1, w2, w3), (np.zeros(8, np.int64), np.zeros(8, np.int64), np.array([0, 14 * 256])))


def current() -> dict[str, bytes]:
    """The version 14 streams, written by today's writer."""
    moving = with_steps(header(MOVING, LARGE))
    moving = replace(moving, steps=replace(moving.steps, pframe=moving.steps.pframe + (RESIDUAL,)))
    records = moving_frames(moving)
    rows, columns = MOVING.motion_shape(LARGE[0], LARGE[1])
    pan = np.concatenate([np.full((rows // 2, columns), 1.25), np.linspace(-1, 1, columns)[None].repeat(rows // 2, 0)])
    records[2] = replace(records[2], motion=pan.astype(np.float32))
    finest = MOVING.grid_shapes(*LARGE)[0]
    patch = np.zeros(finest, np.float32)
    patch[3:6, 4:9] = np.random.default_rng(12).integers(-6, 7, (3, 5)) * 2.0**-5
    records[1] = replace(records[1], residual=patch)
    records[2] = replace(records[2], residual=np.zeros(finest, np.float32))
    frame1, frame2 = records[1], records[2]
    both = np.concatenate([pan, -pan]).astype(np.float32)  # smooth: the writer codes it predicted, in four bands
    bframes = [records[0], BFrame(*astuple_shallow(replace(frame1, ref=0, motion=both)), forward=2),
               replace(frame2, ref=0), BFrame(3, 2, 0, [], [], forward=4), replace(frame1, frame=4, ref=2)]
    return {"v14_bframes": written(moving, bframes),
            "v14_default": encoded("default", LARGE, 4, iframe_iterations=40, pframe_iterations=8)}


def astuple_shallow(record: PFrame) -> list:
    """The fields of ``record`` in order, not copied (``dataclasses.astuple`` copies arrays deeply)."""
    from dataclasses import fields

    return [getattr(record, f.name) for f in fields(record)]


def written(head: Header, records: list) -> bytes:
    """The stream of ``records`` under ``head``, by today's writer."""
    from nfcodec.format import StreamWriter

    buffer = io.BytesIO()
    writer = StreamWriter(buffer, head)
    for record in records:
        writer.write_frame(record)
    writer.close()
    return buffer.getvalue()


def modelled() -> bytes:
    """v11_modelled: at WIDE, an I-frame of a noisy checkerboard coded by :func:`checkerboard_model`,
    then P-frames of v11_moving's kind whose motion is 0 (a warp of alternating values in binary32
    and binary64 would part by more ulps than the golden test allows)."""
    moving = with_steps(header(MOVING, WIDE))
    records = moving_frames(moving)
    levels, step = MOVING.levels, 2.0**-6
    rng = np.random.default_rng(11)
    grids = [(40 * (-1) ** np.add.outer(np.arange(h), np.arange(w)) + rng.integers(-3, 4, (h, w))) * step
             for h, w in MOVING.grid_shapes(*WIDE)]
    records[0] = IFrame(0, [g.astype(np.float32) for g in grids] + records[0].matrices[levels:],
                        context_model=checkerboard_model())
    for k in (1, 2):
        records[k] = replace(records[k], motion=np.zeros_like(records[k].motion))
    return written(moving, records)


def main(folder: str, now: bool) -> None:
    if now:
        streams = current()
    else:
        streams = synthetic()
        streams["v5_mlp_draft"] = encoded("draft", SMALL, 3, iframe_steps=60, pframe_steps=8)
        streams["v9_default"] = encoded("default", LARGE, 3, iframe_steps=40, pframe_steps=8)
    for name, data in streams.items():
        (Path(folder) / f"{name}.nfv").write_bytes(data)
        np.savez_compressed(Path(folder) / f"{name}.npz", **expected(data))
        print(name, data[8], len(data))


if __name__ == "__main__":
    arguments = [a for a in sys.argv[1:] if a != "--current"]
    main(arguments[0] if arguments else str(Path(__file__).resolve().parent), "--current" in sys.argv)
