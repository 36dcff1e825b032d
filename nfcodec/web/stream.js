// The stream format of SPEC.md (sections 1, 2, 6 and 7) for versions 14 and 5, the ones nfcodec
// writes, and versions 10 to 13 (14 without modelled grids, P-frame residuals, B-frames or a
// B-frame's two motion grids):
// preamble, record framing and CRC, header, I-frame, P-frame and B-frame records, the index.
// Records come in as bytes; where the bytes come from is fetch.js's business.

import { decode as unpackMsgpack } from "./vendor/msgpack/index.mjs";
import {
  DamagedError, MAX_PEAK, Rans, check, contextModel, crc32, decayCodes, integers, leb128, modelledGrid, stepValue,
  unpredict, words,
} from "./coding.js";

export const MAGIC = [0x89, 0x4e, 0x46, 0x56, 0x0d, 0x0a, 0x1a, 0x0a];
export const SYNC = [0x4e, 0x46, 0x52, 0x43];
export const PREAMBLE_SIZE = 12;
export const FOOTER_SIZE = 16;
/** The versions this player reads: those nfcodec writes, and 10 to 13. */
export const VERSIONS = [5, 10, 11, 12, 13, 14];
/** The most frames a B-frame lies from either of its references (SPEC.md section 2.4). */
export const MAX_BFRAME_DISTANCE = 16;
const MAX_VALUES = 2 ** 24;
const RECORD_KINDS = { 0: "iframe", 1: "pframe", 2: "index", 3: "bframe" };

/** The format version of a preamble; throws DamagedError for a file that is not a stream this player reads. */
export function preambleVersion(bytes) {
  check(bytes.length >= PREAMBLE_SIZE && MAGIC.every((b, i) => bytes[i] === b), "not an .nfv stream");
  const version = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength).getUint32(8, true);
  check(VERSIONS.includes(version), `format version ${version}: this player reads versions 5 and 10 to 14`);
  return version;
}

/**
 * The record at `at` of `bytes` (byte `base + at` of the file): {body, size}, its body decoded from msgpack; null when
 * `bytes` end before it does (a stream still growing, or cut), DamagedError when it is damaged.
 */
export function readRecord(bytes, at, base = 0) {
  const where = base + at;
  if (at + 5 > bytes.length) return null;
  check(SYNC.every((b, i) => bytes[at + i] === b), `no record sync at byte ${where}`);
  let length = 0;
  let h = 0;
  for (;;) {
    if (at + 4 + h >= bytes.length) return null;
    const byte = bytes[at + 4 + h];
    length += (byte & 0x7f) * 2 ** (7 * h);
    h += 1;
    if (!(byte & 0x80)) break;
    check(h < 4, `a record length of more than 4 bytes at byte ${where}`);
  }
  const start = at + 8 + h;
  if (start + length > bytes.length) return null;
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const payload = bytes.subarray(start, start + length);
  check(crc32(payload) === view.getUint32(at + 4 + h, true), `the record at byte ${where} fails its CRC-32`);
  let body;
  try {
    body = unpackMsgpack(payload, { useBigInt64: false });
  } catch (error) {
    throw new DamagedError(`the record at byte ${where} is not msgpack: ${error.message}`);
  }
  return { body, size: 8 + h + length };
}

const isInt = (v) => Number.isInteger(v);
const inRange = (v, low, high) => isInt(v) && v >= low && v <= high;

/** Ceil(a / b) for positive integers. */
const ceilDiv = (a, b) => Math.floor((a + b - 1) / b);

/**
 * A stream's header (SPEC.md 2.1 and 2.2), checked, with what decoding needs derived:
 * `shapes` [rows, cols] of the K parameter matrices, `levels` N (0 for the frequency MLP),
 * `motion` [2m, n] or null, the step codes.
 */
export function parseHeader(body, version) {
  check(body && typeof body === "object" && !Array.isArray(body) && body.type === "header", "the first record is not a header");
  check(!("coding" in body) && !("dtype" in body), "a header with keys of versions 1 and 2");
  const { width, height, fps, mode, rank, architecture: arch, steps } = body;
  check(inRange(width, 1, 32768) && inRange(height, 1, 32768) && width * height <= 2 ** 26, "the header's size is out of range");
  check(Array.isArray(fps) && fps.length === 2 && fps.every((v) => inRange(v, 1, 2 ** 31 - 1)), "the header's fps is not two ints");
  check(mode === "sequential" || mode === "independent", `the header's mode ${JSON.stringify(mode)} is not known`);
  check(inRange(rank, 1, 4096), "the header's rank is out of range");
  check(arch && typeof arch === "object" && arch.activation === "relu" && arch.in_features === 2 && arch.out_features === 3,
    "the header's field is not a ReLU field from (x, y) to RGB");
  check(inRange(arch.hidden_width, 1, 16384) && inRange(arch.hidden_layers, 0, 64), "the header's MLP is out of range");
  const latent = arch.encoding === "latent";
  check(latent || arch.encoding === "frequency", `the header's encoding ${JSON.stringify(arch.encoding)} is not known`);
  if (latent) check(inRange(arch.levels, 1, 16), "the header's levels are out of range");
  else check(inRange(arch.frequencies, 1, 32), "the header's frequencies are out of range");
  const block = arch.motion_block;
  check(version >= 10 ? latent && block !== undefined : block === undefined,
    `a version ${version} header with ${block === undefined ? "no" : "a"} motion block`);
  if (block !== undefined) check(inRange(block, 1, 32768), "the header's motion block is out of range");
  const levels = latent ? arch.levels : 0;
  const dims = [latent ? levels : 4 * arch.frequencies, ...Array(arch.hidden_layers).fill(arch.hidden_width), 3];
  const shapes = [];
  for (let l = 0; l < levels; l++) shapes.push([ceilDiv(height, 2 ** l), ceilDiv(width, 2 ** l)]);
  for (let i = 0; i + 1 < dims.length; i++) shapes.push([dims[i + 1], dims[i] + 1]);
  const motion = block === undefined ? null : [2 * ceilDiv(height, block), ceilDiv(width, block)];
  const residual = version >= 12 && motion ? shapes[0] : null;
  const k = shapes.length;
  const codes = (list, n) => Array.isArray(list) && list.length === n && list.every((v) => inRange(v, 0, 255));
  check(steps && codes(steps.iframe, k) && codes(steps.pframe, 2 * k + (motion ? 1 : 0) + (residual ? 1 : 0)),
    "the header's steps do not fit its field");
  const count = (list) => list.reduce((sum, [r, c]) => sum + r * c, 0);
  const factors = shapes.reduce((sum, [r, c]) => {
    const ri = latent ? Math.min(rank, r, c) : rank;
    return sum + ri * (r + c);
  }, 0);
  const moving = (motion ? motion[0] * motion[1] : 0) + (residual ? residual[0] * residual[1] : 0);
  check(count(shapes) <= MAX_VALUES && factors + moving <= MAX_VALUES,
    "the header's field holds more than 2^24 values a frame");
  return {
    version, width, height, fps, mode, rank, latent, levels, shapes, motion, residual, block,
    frequencies: latent ? 0 : arch.frequencies, hiddenLayers: arch.hidden_layers, hiddenWidth: arch.hidden_width,
    steps: { iframe: steps.iframe, pframe: steps.pframe }, encoder: body.encoder, settings: body.settings ?? {},
  };
}

/** The kind ("iframe", "pframe" or "index") of a record's body; DamagedError for anything else. */
export function recordKind(body) {
  check(Array.isArray(body) && body.length && body[0] in RECORD_KINDS, "a record that is neither a frame nor the index");
  return RECORD_KINDS[body[0]];
}

/**
 * {frame, distance, ahead, rank} of a frame record's body (distance 0 for an I-frame; ahead, a
 * B-frame's distance to its later reference, 0 for the others), checked against the header.
 */
export function frameOf(header, body) {
  const kind = recordKind(body);
  check(kind !== "index", "the index where a frame was expected");
  const frame = body[1];
  if (kind === "iframe") {
    check((body.length === 4 || (body.length === 5 && header.version >= 11)) && inRange(frame, 0, 2 ** 40)
      && body.slice(2).every((b) => b instanceof Uint8Array), "an I-frame record of the wrong form");
    return { frame, distance: 0, ahead: 0, rank: 0 };
  }
  const bframe = kind === "bframe";
  check(!bframe || header.version >= 13, "a B-frame in a stream of a version before 13");
  const [distance, ahead, rank] = bframe ? body.slice(2, 5) : [body[2], 0, body[3]];
  check(inRange(frame, 1, 2 ** 40) && inRange(distance, 1, bframe ? Math.min(frame, MAX_BFRAME_DISTANCE) : frame)
    && (!bframe || inRange(ahead, 1, MAX_BFRAME_DISTANCE)) && inRange(rank, 0, header.rank), "a P-frame record out of range");
  const elements = (rank === 0 ? 4 : header.version >= 10 ? 5 : 6) + (bframe ? 1 : 0);
  check(body.length === elements && body.slice(elements - (rank === 0 ? 0 : header.version >= 10 ? 1 : 2)).every((b) => b instanceof Uint8Array),
    "a P-frame record of the wrong form");
  return { frame, distance, ahead, rank };
}

/** A tensor of integers q times `step`, as float32. */
function scaled(q, step) {
  const out = new Float32Array(q.length);
  for (let n = 0; n < q.length; n++) out[n] = q[n] * step;
  return out;
}

/** The peak and decays of an I-frame's (or version 5 P-frame's) `priors`. */
function priors(bytes, count) {
  const [peak, at] = leb128(bytes, 0, 3);
  check(peak <= MAX_PEAK, "a peak above 2^15");
  check(bytes.length === at + (peak ? count : 0), "priors of the wrong length");
  return { peak, decays: Array.from({ length: count }, (_, i) => (peak ? bytes[at + i] : 0)) };
}

/**
 * The tensors of a record of whole-word `priors` and `code` (I-frames; version 5 P-frames), the
 * first `modelled` coded by the context `model` (a version 11 I-frame's grids).
 */
function wholeWordTensors(priorBytes, code, shapes, steps, model = null, modelled = 0) {
  const { peak, decays } = priors(priorBytes, shapes.length);
  check(code.length % 4 === 0 && (code.length === 0) === (peak === 0), "a rANS stream of the wrong length");
  const rans = new Rans(words(code));
  const out = shapes.map(([rows, cols], i) => (i < modelled ? modelledGrid(rans, rows, cols, peak, model)
    : integers(rans, rows, cols, peak, { decay: decays[i] })));
  rans.finish();
  return out.map((q, i) => ({ q, step: stepValue(steps[i]) }));
}

/** The K parameter matrices of an I-frame record (SPEC.md 2.3), each {rows, cols, data: Float32Array}. */
export function iframeWeights(header, body) {
  const model = body.length === 5 ? contextModel(body[4]) : null;
  const modelled = model ? header.levels : 0;
  const tensors = wholeWordTensors(body[2], body[3], header.shapes, header.steps.iframe, model, modelled);
  return tensors.map(({ q, step }, i) => {
    const [rows, cols] = header.shapes[i];
    if (header.version >= 10 && !model && i < header.levels) unpredict(q, rows, cols);
    return { rows, cols, data: scaled(q, step) };
  });
}

/** The factor shapes of a P-frame of rank `rank`: ranks r_i, then A_i (r_i, cols_i) and B_i (rows_i, r_i). */
function factorShapes(header, rank) {
  const ranks = header.shapes.map(([r, c]) => (header.latent ? Math.min(rank, r, c) : rank));
  return {
    ranks,
    shapes: [...header.shapes.map(([, c], i) => [ranks[i], c]), ...header.shapes.map(([r], i) => [r, ranks[i]])],
  };
}

/**
 * A P-frame record's update (SPEC.md 2.4 and 2.5): {rank, ranks, motion (Float32Array of the
 * (2m, n) grid, a version 14 B-frame's two such grids one above the other, or null), a, b
 * (Float32Arrays), residual (Float32Array of grid 0's shape, version 12, or null)}; rank 0 (a
 * repeat) has no factors.
 */
export function pframeUpdate(header, body) {
  const rank = body[0] === 3 ? body[4] : body[3];  // a B-frame's rank follows its two distances
  const grids = body[0] === 3 && header.version >= 14 ? 2 : 1;  // a version 14 B-frame moves each reference
  if (rank === 0) return { rank, ranks: [], motion: null, a: [], b: [], residual: null };
  const { ranks, shapes } = factorShapes(header, rank);
  const steps = header.steps.pframe;
  let tensors;
  let predicted = false;
  if (header.version === 5) {
    tensors = wholeWordTensors(body[4], body[5], shapes, steps);
  } else {
    const data = body[body.length - 1];
    const all = [[grids * header.motion[0], header.motion[1]], ...shapes, ...(header.residual ? [header.residual] : [])];
    const [h, at] = leb128(data, 0, 3);
    const peak = Math.floor(h / 2);
    predicted = h % 2 === 1;
    check(h !== 1 && peak <= MAX_PEAK, "a P-frame peak of the wrong form");
    const code = data.subarray(at);
    check((code.length === 0) === (peak === 0) && (code.length === 0 || code[code.length - 1] !== 0),
      "a P-frame rANS stream of the wrong form");
    const rans = new Rans(words(code));
    const codes = peak ? decayCodes(rans, all.length) : all.map(() => 0);
    const q = all.map(([rows, cols], i) => integers(rans, rows, cols, peak, { code: codes[i] }));
    rans.finish();
    tensors = q.map((qi, i) => ({ q: qi, step: stepValue(steps[i]) }));
  }
  let motion = null;
  if (header.motion) {
    const { q, step } = tensors.shift();
    if (predicted) {  // each grid's dy rows, then its dx rows, predicted apart
      const [rows2, cols] = header.motion;
      const band = (rows2 / 2) * cols;
      for (let at = 0; at < q.length; at += band) unpredict(q.subarray(at, at + band), rows2 / 2, cols);
    }
    motion = scaled(q, step);
  }
  const values = tensors.map(({ q, step }) => scaled(q, step));
  const residual = header.residual ? values.pop() : null;
  const k = header.shapes.length;
  return { rank, ranks, motion, a: values.slice(0, k), b: values.slice(k), residual };
}

/**
 * The index record's entries (SPEC.md 2.6 and 2.7), each {offset, size, distance}, checked
 * against where the records lie: from `headerEnd` to `indexOffset`.
 */
export function parseIndex(header, body, headerEnd, indexOffset) {
  check(recordKind(body) === "index" && body.length === 2, "an index record of the wrong form");
  const entries = [];
  if (header.version === 5) {
    check(Array.isArray(body[1]), "a version 5 index that is not an array");
    body[1].forEach((entry, k) => {
      check(Array.isArray(entry) && entry.length === 3, "an index entry of the wrong form");
      const [offset, size, distance] = entry;
      check(inRange(offset, headerEnd, indexOffset) && inRange(size, 1, indexOffset - offset) && inRange(distance, 0, k),
        `index entry ${k} lies outside the records`);
      entries.push({ offset, size, distance });
    });
    return entries;
  }
  const bytes = body[1];
  check(bytes instanceof Uint8Array, "a version 10 or 11 index that is not a bin");
  let at = 0;
  let offset = headerEnd;
  while (at < bytes.length) {
    let t;
    [t, at] = leb128(bytes, at, 5);
    let distance = 1;
    let ahead = 0;
    if (t % 2 === 0) {
      [distance, at] = leb128(bytes, at, 4);
      if (header.version >= 13) {  // u = 2 x distance, + 1 for a B-frame, whose distance ahead follows
        if (distance % 2 === 1) [ahead, at] = leb128(bytes, at, 1);
        distance = Math.floor(distance / 2);
        check(ahead === 0 || (distance >= 1 && distance <= MAX_BFRAME_DISTANCE && ahead >= 1 && ahead <= MAX_BFRAME_DISTANCE),
          "a B-frame's index entry out of range");
      }
      check(distance !== 1 || ahead > 0, "an index entry of the wrong form");
    }
    const size = Math.floor(t / 2);
    check(size >= 1 && distance <= entries.length, `index entry ${entries.length} is out of range`);
    entries.push({ offset, size, distance, ahead });
    offset += size;
  }
  check(offset === indexOffset, "the index's records do not end where the index starts");
  return entries;
}
