// A stream as a player sees it: opened from a URL, its frames' records fetched as a seek needs
// them (with the index: the records of the frame's chain alone), its weights rebuilt along the
// chain (SPEC.md section 4) and cached for the next frame. A stream without an index (still being
// written, or cut) is scanned as its bytes arrive, damaged runs skipped (SPEC.md section 6).

import { DamagedError, leb128 } from "./coding.js";
import { HttpSource } from "./fetch.js";
import { applyUpdate, blend, blendMoved } from "./field.js";
import {
  FOOTER_SIZE, PREAMBLE_SIZE, SYNC, frameOf, iframeWeights, parseHeader, parseIndex, pframeUpdate, preambleVersion,
  readRecord, recordKind,
} from "./stream.js";

const FOOTER_MAGIC = "NFVINDEX";
/** Frames whose weights stay cached: the last decoded and the I-frames of their chains. */
const CACHED = 4;

/** Concatenate two byte arrays. */
function join(a, b) {
  const out = new Uint8Array(a.length + b.length);
  out.set(a);
  out.set(b, a.length);
  return out;
}

export class NfvStream {
  /** Open the stream at `url`: its header and, where it has one, its index. */
  static async open(url, options = {}) {
    const stream = new NfvStream(new HttpSource(url, options), url);
    await stream.start();
    return stream;
  }

  constructor(source, url) {
    this.source = source;
    this.url = url;
    /** Per frame number: {offset, size, distance, body?, damaged?}. */
    this.frames = [];
    /** True once the index or the end of a finished file is known. */
    this.complete = false;
    this.cache = new Map();
    this.pending = new Uint8Array(0);
    /** Why the stream is read the way it is, when that is worth saying (no index), else null. */
    this.note = null;
  }

  async start() {
    let first = await this.source.start();
    this.version = preambleVersion(first);
    let header = readRecord(first, PREAMBLE_SIZE);
    if (!header && first.length > PREAMBLE_SIZE + 8) {
      // A header longer than the first read: fetch the rest of it, as its length says.
      const [length, at] = leb128(first, PREAMBLE_SIZE + 4, 4);
      first = join(first, await this.source.read(first.length, at + 4 + length - first.length));
      header = readRecord(first, PREAMBLE_SIZE);
    }
    if (!header) throw new DamagedError("the header record is cut");
    this.header = parseHeader(header.body, this.version);
    this.headerEnd = PREAMBLE_SIZE + header.size;
    const size = this.source.size;
    if (size !== null && size >= this.headerEnd + FOOTER_SIZE && (await this.readIndex(first, size))) return;
    // No usable index: scan what came and the rest of the file; a NAME.part then grows (refresh).
    this.pending = first.subarray(this.headerEnd);
    this.scanBase = this.headerEnd;
    this.scan();
    if (!this.complete && first.length < (size ?? 0)) await this.refresh();
    if (!this.live && !this.complete) {
      this.complete = true;
      this.note = `no index: the stream is cut or its index is damaged; ${this.frames.length} frames found by scanning`;
    }
  }

  /** True while the stream is an encoder's NAME.part, which may grow and is then renamed NAME. */
  get live() {
    return this.url.endsWith(".part") && !this.complete;
  }

  /** Use the index named by the footer; false where there is none or it is damaged. */
  async readIndex(first, size) {
    const footer = size <= first.length ? first.subarray(size - FOOTER_SIZE, size) : await this.source.read(size - FOOTER_SIZE, FOOTER_SIZE);
    if (footer.length !== FOOTER_SIZE || new TextDecoder().decode(footer.subarray(8)) !== FOOTER_MAGIC) return false;
    const view = new DataView(footer.buffer, footer.byteOffset, 16);
    const offset = view.getUint32(0, true) + view.getUint32(4, true) * 2 ** 32;
    if (offset < this.headerEnd || offset >= size - FOOTER_SIZE) return false;
    const bytes = size <= first.length ? first.subarray(offset, size - FOOTER_SIZE)
      : await this.source.read(offset, size - FOOTER_SIZE - offset);
    try {
      const record = readRecord(bytes, 0);
      if (!record || record.size !== size - FOOTER_SIZE - offset) return false;
      this.frames = parseIndex(this.header, record.body, this.headerEnd, offset).map((e) => ({ ...e }));
    } catch (error) {
      if (error instanceof DamagedError) return false;
      throw error;
    }
    // Records that came with the first read need no second fetch.
    for (const entry of this.frames) {
      if (entry.offset + entry.size <= first.length) entry.bytes = first.slice(entry.offset, entry.offset + entry.size);
    }
    this.complete = true;
    this.indexed = true;
    return true;
  }

  /** The number of frames known so far that can be shown: of a growing stream, up to a B-frame whose later reference has yet to come. */
  get length() {
    let n = this.frames.length;
    while (!this.complete && n > 0 && this.frames[n - 1].ahead && n - 1 + this.frames[n - 1].ahead >= this.frames.length) n--;
    return n;
  }

  /** Frame k's chain: k, its reference, ..., back to its I-frame (SPEC.md section 4); every frame on it an I- or P-frame. */
  chain(k) {
    const out = [k];
    for (;;) {
      const f = out[out.length - 1];
      const entry = this.frames[f];
      if (!entry || entry.damaged) throw new DamagedError(`frame ${f}: ${entry?.damaged ?? "not in the stream"}`);
      if (entry.ahead) throw new DamagedError(`frame ${out[out.length - 2]}: refers to frame ${f}, a B-frame`);
      if (entry.distance === 0) return out;
      out.push(f - entry.distance);
    }
  }

  /** Fetch the records of `frames` not yet at hand, contiguous ones in one range request. */
  async fetchRecords(frames) {
    const missing = frames.filter((k) => !this.frames[k].body && !this.frames[k].bytes).sort((a, b) => a - b);
    const runs = [];
    for (const k of missing) {
      const run = runs[runs.length - 1];
      const e = this.frames[k];
      if (run && run.end === e.offset) { run.frames.push(k); run.end += e.size; } else runs.push({ start: e.offset, end: e.offset + e.size, frames: [k] });
    }
    await Promise.all(runs.map(async (run) => {
      const bytes = await this.source.read(run.start, run.end - run.start);
      for (const k of run.frames) {
        const e = this.frames[k];
        e.bytes = bytes.slice(e.offset - run.start, e.offset - run.start + e.size);
      }
    }));
  }

  /** The checked body of frame k's record (from the index's bytes); marks the frame damaged when it is. */
  body(k) {
    const entry = this.frames[k];
    if (entry.body) return entry.body;
    try {
      const record = readRecord(entry.bytes, 0, entry.offset);
      if (!record || record.size !== entry.size) throw new DamagedError(`the record at byte ${entry.offset} is cut`);
      const frame = frameOf(this.header, record.body);
      if (frame.frame !== k || frame.distance !== entry.distance || frame.ahead !== (entry.ahead ?? 0)) {
        throw new DamagedError(`the record at byte ${entry.offset} is not the index's`);
      }
      entry.body = record.body;
      delete entry.bytes;
      return entry.body;
    } catch (error) {
      throw this.damage(k, error);
    }
  }

  /** Frame k's weights (field.js matrices); DamagedError when its chain passes a damaged record. */
  async weights(k) {
    if (!(k >= 0 && k < this.frames.length)) throw new RangeError(`frame ${k} of ${this.frames.length}`);
    if (this.cache.has(k)) return this.remember(k, this.cache.get(k));
    if (this.frames[k].ahead && !this.frames[k].damaged) return this.bframeWeights(k);
    const chain = this.chain(k);
    const start = chain.findIndex((f) => this.cache.has(f));
    const todo = start < 0 ? chain : chain.slice(0, start);
    await this.fetchRecords(todo);
    let weights = start < 0 ? null : this.remember(chain[start], this.cache.get(chain[start]));
    for (const f of todo.reverse()) {
      const body = this.body(f);
      try {
        weights = weights === null ? iframeWeights(this.header, body) : applyUpdate(this.header, weights, pframeUpdate(this.header, body));
      } catch (error) {
        throw this.damage(f, error);
      }
      if (this.frames[f].distance === 0 || f === k) this.remember(f, weights);
    }
    return weights;
  }

  /**
   * B-frame k's weights: its update added to the blend of its two references' (SPEC.md section 4),
   * in version 14 each moved by its own motion grid before the blend.
   */
  async bframeWeights(k) {
    const { distance, ahead } = this.frames[k];
    const refs = [k - distance, k + ahead];
    for (const r of refs) {
      const entry = this.frames[r];
      if (!entry) throw new DamagedError(`frame ${k}: its reference, frame ${r}, is not in the stream`);
      if (entry.ahead) throw new DamagedError(`frame ${k}: refers to frame ${r}, a B-frame`);
    }
    const before = await this.weights(refs[0]);
    const after = await this.weights(refs[1]);
    await this.fetchRecords([k]);
    const body = this.body(k);
    let weights;
    try {
      const update = pframeUpdate(this.header, body);
      if (this.header.version >= 14 && update.motion) {  // each reference moved by its own grid, then blended
        weights = applyUpdate(this.header, blendMoved(this.header, before, after, distance, ahead, update.motion),
          { ...update, motion: null });
      } else {
        weights = applyUpdate(this.header, blend(before, after, distance, ahead), update);
      }
    } catch (error) {
      throw this.damage(k, error);
    }
    this.remember(k, weights);
    return weights;
  }

  /** `error` of frame k's record: a DamagedError is recorded on the frame and said of it. */
  damage(k, error) {
    if (!(error instanceof DamagedError)) return error;
    const entry = this.frames[k];
    entry.damaged = error.message;
    return new DamagedError(`frame ${k}: ${error.message}`);
  }

  /** Keep frame k's weights as the latest used (the cache drops the least recently used); returns them. */
  remember(k, weights) {
    this.cache.delete(k);
    this.cache.set(k, weights);
    while (this.cache.size > CACHED) this.cache.delete(this.cache.keys().next().value);
    return weights;
  }

  /** Enter every whole record of the scanned bytes (SPEC.md section 6, "Scanning"). */
  scan() {
    let at = 0;
    const bytes = this.pending;
    while (at < bytes.length && !this.complete) {
      let record;
      try {
        record = readRecord(bytes, at, this.scanBase);
      } catch (error) {
        if (!(error instanceof DamagedError)) throw error;
        const next = this.resync(bytes, at + 1);
        if (next === null) break;  // wait for more bytes, or the tail is lost
        at = next;
        continue;
      }
      if (!record) break;
      const offset = this.scanBase + at;
      at += record.size;
      try {
        if (recordKind(record.body) === "index") {
          this.complete = true;
          break;
        }
        const frame = frameOf(this.header, record.body);
        if (frame.frame < this.frames.length || offset < 8 * frame.frame) throw new DamagedError(`a frame ${frame.frame} out of order`);
        for (let e = this.frames.length; e < frame.frame; e++) this.frames.push({ offset, size: 0, distance: 0, ahead: 0, damaged: "its record is lost" });
        this.frames.push({ offset, size: record.size, distance: frame.distance, ahead: frame.ahead, body: record.body });
      } catch (error) {
        if (!(error instanceof DamagedError)) throw error;
      }
    }
    this.scanBase += at;
    this.pending = bytes.subarray(at);
  }

  /** The first offset at or after `from` where an intact record starts, or null. */
  resync(bytes, from) {
    for (let at = from; at + 4 <= bytes.length; at++) {
      if (bytes[at] !== SYNC[0] || bytes[at + 1] !== SYNC[1] || bytes[at + 2] !== SYNC[2] || bytes[at + 3] !== SYNC[3]) continue;
      try {
        if (readRecord(bytes, at)) return at;
      } catch (error) {
        if (!(error instanceof DamagedError)) throw error;
      }
    }
    return null;
  }

  /**
   * Fetch what a stream without an index has grown by and scan it; true when frames were added.
   * A file `NAME.part` that is gone has been finished and renamed: reading goes on from `NAME`,
   * to its index.
   */
  async refresh() {
    if (this.complete) return false;
    const before = this.frames.length;
    let bytes;
    try {
      bytes = await this.source.tail(this.scanBase + this.pending.length);
    } catch (error) {
      if (!this.live) throw error;
      const fetched = this.source.bytesFetched;
      this.url = this.url.slice(0, -".part".length);
      this.source = new HttpSource(this.url, { fetchImpl: this.source.fetch });
      this.source.bytesFetched = fetched;
      bytes = await this.source.tail(this.scanBase + this.pending.length);
    }
    if (bytes.length) {
      this.pending = join(this.pending, bytes);
      this.scan();
    }
    return this.frames.length > before;
  }

  /** Body bytes fetched over the network so far. */
  get bytesFetched() {
    return this.source.bytesFetched;
  }
}
