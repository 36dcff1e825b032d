// The coding layer of SPEC.md, sections 1 and 2.5, in plain JavaScript: LEB128, CRC-32, step
// codes, the two-sided geometric frequency tables, the rANS stream, contexts and predicted grids.
// It knows nothing of records or fields; stream.js builds on it.

/** A stream or record that breaks SPEC.md: the player shows it as damaged, never as a frame. */
export class DamagedError extends Error {
  constructor(message) {
    super(message);
    this.name = "DamagedError";
  }
}

/** Throw DamagedError(message) unless `condition` holds. */
export function check(condition, message) {
  if (!condition) throw new DamagedError(message);
}

/** The unsigned LEB128 of at most `maxBytes` bytes at `at` of `bytes`: [value, offset after it]. */
export function leb128(bytes, at, maxBytes) {
  let value = 0;
  for (let n = 0; n < maxBytes; n++) {
    check(at + n < bytes.length, "a LEB128 runs past its bytes");
    const byte = bytes[at + n];
    value += (byte & 0x7f) * 2 ** (7 * n);
    if (!(byte & 0x80)) return [value, at + n + 1];
  }
  throw new DamagedError(`a LEB128 longer than ${maxBytes} bytes`);
}

const CRC_TABLE = (() => {
  const table = new Uint32Array(256);
  for (let n = 0; n < 256; n++) {
    let c = n;
    for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
    table[n] = c >>> 0;
  }
  return table;
})();

/** CRC-32/ISO-HDLC of `bytes` (zlib's crc32), as an unsigned 32-bit number. */
export function crc32(bytes) {
  let c = 0xffffffff;
  for (let i = 0; i < bytes.length; i++) c = CRC_TABLE[(c ^ bytes[i]) & 0xff] ^ (c >>> 8);
  return (c ^ 0xffffffff) >>> 0;
}

/** The step of step code `code` (SPEC.md 2.5, "Step codes"): (4 + s mod 4) x 2^-(s div 4 + 2), exact in binary32. */
export function stepValue(code) {
  return (4 + (code % 4)) * 2 ** -(Math.floor(code / 4) + 2);
}

/** SPEC.md 2.5, "Decay codes": the decay of each code k < 16. */
export const DECAYS = [0, 1, 7, 23, 52, 90, 128, 162, 189, 210, 224, 235, 242, 246, 250, 252];
/** The shifts sigma_c of contexts c = 0 ... 3. */
const CONTEXT_SHIFTS = [0, 2, 4, 5];
/** The weights u_k of the 32 decay codes of a P-frame (each code's frequency is 4096 u_k). */
const CODE_WEIGHTS = [715, 4, 2, 157, 65, 461, 1633, 133, 4, 2, 2, 2, 2, 2, 2, 2,
  2, 2, 78, 214, 439, 141, 14, 2, 2, 2, 2, 2, 2, 2, 2, 2];
const PRECISION = 2 ** 24;
/** The largest peak a record may have (SPEC.md section 7). */
export const MAX_PEAK = 2 ** 15;

/** A frequency table: `freq[i]` and cumulative `cum[i]` (cum has one entry more, ending at 2^24). */
function table(freq) {
  const cum = new Float64Array(freq.length + 1);
  for (let i = 0; i < freq.length; i++) cum[i + 1] = cum[i] + freq[i];
  return { freq: Float64Array.from(freq), cum };
}

const CODE_TABLE = table(CODE_WEIGHTS.map((u) => u * 4096));
const tables = new Map();
/** The most tables kept: a modelled record at peak 2^15 asks for 64 of about 1 MB each. */
const MOST_TABLES = 96;

/**
 * The table of integers in [-peak, peak] under `decay` (SPEC.md 2.5, "Frequencies"), exact, cached;
 * `split`: centred half a step above 0 (SPEC.md 2.5, "Modelled grids").
 */
export function frequencies(peak, decay, split = false) {
  const key = (peak * 256 + decay) * 2 + (split ? 1 : 0);
  let found = tables.get(key);
  if (found) return found;
  const w = [1n << 32n];
  for (let j = 1; j <= peak; j++) w.push((w[j - 1] * BigInt(decay)) >> 8n);
  const free = BigInt(PRECISION - (2 * peak + 1));
  const weight = (q) => (split ? w[q >= 1 ? q - 1 : -q] : w[Math.abs(q)]);
  let total = 0n;
  for (let q = -peak; q <= peak; q++) total += weight(q);
  const shares = [];
  for (let q = -peak; q <= peak; q++) shares.push(Number((weight(q) * free) / total));
  shares[peak] += Number(free) - shares.reduce((a, b) => a + b, 0);
  found = table(shares.map((g) => g + 1));
  if (tables.size >= MOST_TABLES) tables.clear();
  tables.set(key, found);
  return found;
}

/**
 * The rANS decoder of SPEC.md 2.5, "rANS stream": a 64-bit state held as two 32-bit halves
 * (`hi`, `lo`) so that every step is exact in doubles, the words read as a stack from the end.
 */
export class Rans {
  constructor(words) {
    this.words = words;
    this.left = words.length;
    this.hi = 0;
    this.lo = 0;
    if (this.left) {
      this.lo = this.pop();
      check(this.lo !== 0, "a rANS stream ends in a zero word");
      if (this.left) {
        this.hi = this.lo;
        this.lo = this.pop();
      }
    }
  }

  pop() {
    this.left -= 1;
    return this.words[this.left];
  }

  /** The next symbol's index under `tab` (from frequencies() or the decay codes' table). */
  symbol(tab) {
    const { freq, cum } = tab;
    const t = this.lo & 0xffffff;
    let low = 0;
    let high = freq.length - 1;
    while (low < high) {
      const mid = (low + high + 1) >> 1;
      if (cum[mid] <= t) low = mid;
      else high = mid - 1;
    }
    const f = freq[low];
    // x / 2^24 = qh * 2^24 + ql; x' = qh f 2^24 + ql f + t - c, split back into halves.
    const ql = ((this.hi & 0xffff) * 256) + (this.lo >>> 24);
    const qh = this.hi >>> 16;
    const a = qh * f;
    const lowPart = (a % 256) * PRECISION + ql * f + (t - cum[low]);
    this.hi = Math.floor(a / 256) + Math.floor(lowPart / 2 ** 32);
    this.lo = lowPart % 2 ** 32;
    if (this.hi === 0 && this.left) {
      this.hi = this.lo;
      this.lo = this.pop();
    }
    return low;
  }

  /** Check that the stream ended where its symbols did: state 0 and no word left. */
  finish() {
    check(this.hi === 0 && this.lo === 0 && this.left === 0, "a rANS stream does not end where its symbols do");
  }
}

/** The u32 words of `bytes` (little-endian), zero-padded to whole words. */
export function words(bytes) {
  const out = new Uint32Array(Math.ceil(bytes.length / 4));
  for (let i = 0; i < bytes.length; i++) out[i >> 2] += bytes[i] * 2 ** (8 * (i & 3));
  return out;
}

/** `count` decay codes of a P-frame (SPEC.md 2.5, "P-frame data"). */
export function decayCodes(rans, count) {
  return Array.from({ length: count }, () => rans.symbol(CODE_TABLE));
}

/**
 * The integers of a (rows, cols) tensor under `peak` as an Int32Array in row-major order:
 * one table of decay `decay` (`code` null), or the P-frame decay code `code`, by contexts when >= 16.
 */
export function integers(rans, rows, cols, peak, { decay = 0, code = null } = {}) {
  const q = new Int32Array(rows * cols);
  if (!peak) return q;
  if (code !== null && code >= 16) {
    const tabs = CONTEXT_SHIFTS.map((s) => frequencies(peak, DECAYS[Math.min(15, code - 16 + s)]));
    for (let i = 0; i < rows; i++) {
      for (let j = 0; j < cols; j++) {
        const left = j > 0 ? Math.min(2, Math.abs(q[i * cols + j - 1])) : 0;
        const up = i > 0 ? Math.min(2, Math.abs(q[(i - 1) * cols + j])) : 0;
        q[i * cols + j] = rans.symbol(tabs[Math.min(3, left + up)]) - peak;
      }
    }
    return q;
  }
  const tab = frequencies(peak, code === null ? decay : DECAYS[code]);
  for (let n = 0; n < q.length; n++) q[n] = rans.symbol(tab) - peak;
  return q;
}

/** The decays of the context model's 32 codes (SPEC.md 2.5, "Modelled grids"). */
const MODEL_DECAYS = [5, 9, 14, 22, 32, 44, 57, 72, 87, 102, 118, 132, 146, 159, 171, 182,
  191, 200, 208, 214, 220, 225, 230, 233, 237, 239, 242, 244, 246, 247, 249, 250];
const NEIGHBOURS = [[-1, -1], [-1, 0], [-1, 1], [0, -1], [0, -2], [-2, 0]];

/** A context model's layers ([weights, biases, inputs]) from its 164 bytes (SPEC.md 2.5, "Modelled grids"). */
export function contextModel(bytes) {
  check(bytes instanceof Uint8Array && bytes.length === 164, "a context model that is not 164 bytes");
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const int8 = (at, n) => Array.from({ length: n }, (_, i) => view.getInt8(at + i));
  const int16 = (at, n) => Array.from({ length: n }, (_, i) => view.getInt16(at + 2 * i, true));
  return [[int8(0, 48), int16(128, 8), 6], [int8(48, 64), int16(144, 8), 8], [int8(112, 16), int16(160, 2), 8]];
}

/**
 * A modelled grid's integers (rows, cols) as an Int32Array, front by front, each element's
 * prediction and table from `model` (contextModel()) and its residual from `rans` under `peak`.
 */
export function modelledGrid(rans, rows, cols, peak, model) {
  const q = new Int32Array(rows * cols);
  for (let t = 0; t < 2 * (rows - 1) + cols; t++) {
    for (let i = Math.max(0, Math.ceil((t - cols + 1) / 2)); i <= Math.min(rows - 1, t >> 1); i++) {
      const j = t - 2 * i;
      let a = NEIGHBOURS.map(([di, dj]) => {
        const y = i + di;
        const x = j + dj;
        return 256 * (y >= 0 && x >= 0 && x < cols ? Math.max(-255, Math.min(255, q[y * cols + x])) : 0);
      });
      model.forEach(([weights, biases, inputs], layer) => {
        a = biases.map((b, o) => {
          let sum = 32 * b;
          for (let n = 0; n < inputs; n++) sum += weights[o * inputs + n] * a[n];
          const v = Math.floor(sum / 32);
          return layer < 2 ? Math.max(0, v) : v;
        });
      });
      const h = Math.max(-(2 ** 16), Math.min(2 ** 16, Math.floor((a[0] + 64) / 128)));
      const k = Math.max(0, Math.min(31, Math.floor((a[1] + 128) / 256)));
      const split = ((h % 2) + 2) % 2 === 1;
      const e = peak ? rans.symbol(frequencies(peak, MODEL_DECAYS[k], split)) - peak : 0;
      const value = Math.floor(h / 2) + e;
      check(Math.abs(value) <= MAX_PEAK, "a modelled grid rebuilds a value above 2^15");
      q[i * cols + j] = value;
    }
  }
  return q;
}

/** Rebuild a predicted grid's integers in place from its residuals (SPEC.md 2.5, "Predicted grids"). */
export function unpredict(e, rows, cols) {
  for (let i = 0; i < rows; i++) {
    for (let j = 0; j < cols; j++) {
      const n = i * cols + j;
      let guess = 0;
      if (i === 0) guess = j ? e[n - 1] : 0;
      else if (j === 0) guess = e[n - cols];
      else guess = Math.floor((3 * e[n - 1] + 2 * e[n - cols] - e[n - cols - 1] + 2) / 4);
      e[n] += guess;
      check(Math.abs(e[n]) <= MAX_PEAK, "a predicted grid rebuilds a value above 2^15");
    }
  }
  return e;
}
