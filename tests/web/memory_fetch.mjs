// A fetch() over bytes in memory that answers Range requests as an HTTP server does (206 with
// Content-Range, 416 past the end), or ignores them (200, the whole file), for node's tests.

/** fetch(url, {headers}) over `bytes`; `ranges: false` answers every request with the whole file. */
export function byteRangeFetch(bytes, { ranges = true } = {}) {
  return async (_url, { headers = {} } = {}) => {
    const asked = headers.Range && ranges ? /^bytes=(\d*)-(\d*)$/.exec(headers.Range) : null;
    if (!asked) return new Response(bytes.slice(), { status: 200 });
    let start = Number(asked[1]);
    let end = asked[2] ? Math.min(bytes.length, Number(asked[2]) + 1) : bytes.length;
    if (!asked[1]) {
      start = Math.max(0, bytes.length - Number(asked[2]));
      end = bytes.length;
    }
    if (start >= bytes.length) return new Response(null, { status: 416, headers: { "Content-Range": `bytes */${bytes.length}` } });
    return new Response(bytes.slice(start, end), {
      status: 206, headers: { "Content-Range": `bytes ${start}-${end - 1}/${bytes.length}` },
    });
  };
}
