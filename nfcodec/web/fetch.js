// Bytes of a stream over HTTP: range requests where the server honours them (RFC 9110 section
// 14), the whole file where it does not, and the growing tail of a file still being written.

/** Bytes of the first request: the preamble and header, and the first records of a small stream. */
const FIRST_READ = 4096;

/** A stream file at a URL, read by byte ranges; counts every body byte it fetches in `bytesFetched`. */
export class HttpSource {
  constructor(url, { fetchImpl = globalThis.fetch.bind(globalThis) } = {}) {
    this.url = url;
    this.fetch = fetchImpl;
    this.bytesFetched = 0;
    this.requests = 0;
    /** The Range header of every request, in order (null: the whole file). */
    this.ranges = [];
    /** The whole file as fetched when the server ignores ranges, else null. */
    this.whole = null;
    /** The file's size as the last response gave it. */
    this.size = null;
  }

  /** GET `range` ("bytes=A-B", "bytes=A-" or null); {status, bytes, total}. */
  async get(range) {
    const headers = range ? { Range: range } : {};
    const response = await this.fetch(this.url, { headers, cache: "no-store" });
    this.requests += 1;
    this.ranges.push(range);
    if (response.status === 416) {
      const total = /\/(\d+)/.exec(response.headers.get("Content-Range") || "");
      return { status: 416, bytes: new Uint8Array(0), total: total ? Number(total[1]) : null };
    }
    if (!response.ok) throw new Error(`${this.url}: HTTP ${response.status}`);
    const bytes = new Uint8Array(await response.arrayBuffer());
    this.bytesFetched += bytes.length;
    let total = bytes.length;
    if (response.status === 206) {
      const match = /\/(\d+|\*)\s*$/.exec(response.headers.get("Content-Range") || "");
      total = match && match[1] !== "*" ? Number(match[1]) : null;
    }
    return { status: response.status, bytes, total };
  }

  /** The first bytes of the file (FIRST_READ of them) and its size; the whole file where ranges are ignored. */
  async start() {
    const { status, bytes, total } = await this.get(`bytes=0-${FIRST_READ - 1}`);
    if (status === 200) this.whole = bytes;
    this.size = total;
    return bytes;
  }

  /** `length` bytes at `offset` (fewer at the end of the file). */
  async read(offset, length) {
    if (this.whole) return this.whole.subarray(offset, offset + length);
    if (length <= 0) return new Uint8Array(0);
    const { status, bytes, total } = await this.get(`bytes=${offset}-${offset + length - 1}`);
    if (status === 416) return new Uint8Array(0);
    if (total !== null) this.size = total;
    return status === 200 ? bytes.subarray(offset, offset + length) : bytes;
  }

  /** The bytes from `offset` to the file's current end (a growing file's new tail; empty when none came). */
  async tail(offset) {
    if (this.whole) {
      const { bytes } = await this.get(null);
      this.whole = bytes;
      return bytes.subarray(offset);
    }
    const { status, bytes, total } = await this.get(`bytes=${offset}-`);
    if (total !== null) this.size = total;
    if (status === 416) return new Uint8Array(0);
    return status === 200 ? bytes.subarray(offset) : bytes;
  }
}
