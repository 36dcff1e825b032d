"""The browser player: its files (an ES module and a page, in this folder), a local server with
range requests (``nfcodec serve``) and a folder a static host serves as it is
(``nfcodec export-web``).

The player (``player.js``, the ``<nfv-player>`` element) reads streams by HTTP range requests:
the footer and the index first, then only the records a seek needs. So any web server that
honours ``Range`` (nginx, S3, GitHub Pages, this module's) serves it; one that does not is read
whole. It sits on top of the package like the CLI: it opens streams only to check them.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Iterable
from http import HTTPStatus
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote, urlsplit

from ..decoder import open as open_stream
from ..errors import MissingFileError, OutputExistsError, SettingsError

#: The folder of the player's files.
ASSETS = Path(__file__).parent
#: The player's files, relative to ASSETS: what a page needs to play a stream.
PLAYER_FILES = ("index.html", "player.js", "decoder.js", "fetch.js", "stream.js", "coding.js", "field.js", "render.js")
#: A stream's partial file, as the encoder writes it (``NAME.part``, renamed ``NAME`` when finished).
PART = ".part"
_RANGE = re.compile(r"bytes=(\d*)-(\d*)$")
_TYPES = {".js": "text/javascript", ".mjs": "text/javascript", ".html": "text/html; charset=utf-8",
          ".json": "application/json", ".nfv": "application/octet-stream", ".part": "application/octet-stream"}


def player_files() -> list[Path]:
    """Every file the player needs, relative to :data:`ASSETS` (its vendored msgpack included)."""
    vendored = sorted(p.relative_to(ASSETS) for p in (ASSETS / "vendor").rglob("*") if p.is_file())
    return [Path(name) for name in PLAYER_FILES] + vendored


def stream_name(path: str | Path) -> str:
    """The name a stream is served under: its file name, without the encoder's ``.part``."""
    name = Path(path).name
    return name[: -len(PART)] if name.endswith(PART) else name


def _served_streams(paths: Iterable[str | Path]) -> dict[str, Path]:
    """{name: final path} of the streams to serve; each must exist, finished or as its ``.part``."""
    streams: dict[str, Path] = {}
    for given in paths:
        path = Path(given)
        final = path.with_name(stream_name(path))
        if not final.is_file() and not final.with_name(final.name + PART).is_file():
            raise MissingFileError(f"{given}: no such stream (nor {final.name}{PART}, an encode in progress)")
        if final.name in streams:
            raise SettingsError(f"two streams named {final.name}: serve streams of different names")
        streams[final.name] = final
    return streams


def byte_range(header: str | None, size: int) -> tuple[int, int] | None | str:
    """The span [start, end) a ``Range`` header asks of ``size`` bytes: None to send the whole
    file (no header, or one this server does not serve, as several ranges), "unsatisfiable" for
    a range that starts at or past the end (RFC 9110, section 14)."""
    match = _RANGE.match(header.strip()) if header else None
    if not match or match.group(0) == "bytes=-":
        return None
    first, last = match.groups()
    if not first:  # the last N bytes
        count = int(last)
        return (max(0, size - count), size) if count else "unsatisfiable"
    start = int(first)
    end = min(size, int(last) + 1) if last else size
    if start >= size or end <= start:
        return "unsatisfiable"
    return start, end


class PlayerHandler(SimpleHTTPRequestHandler):
    """Serves the player's files at ``/`` and each stream at ``/streams/NAME`` with range requests;
    ``/streams.json`` lists the streams. A stream being encoded is served as ``NAME.part``
    until it is finished, then as ``NAME``."""

    streams: dict[str, Path] = {}

    def log_message(self, format: str, *args: Any) -> None:
        """Quiet: the server prints its URL and nothing per request."""

    #: Whether the request is a HEAD: the headers of a GET, no body.
    head_only = False

    def do_HEAD(self) -> None:
        """What a GET of the same path would answer, without its body."""
        self.head_only = True
        self.do_GET()

    def _write(self, data: bytes) -> None:
        """Send ``data`` as the body, unless the request is a HEAD."""
        if not self.head_only:
            self.wfile.write(data)

    def do_GET(self) -> None:
        """A file of the player, the list of streams, or a stream's bytes."""
        path = unquote(urlsplit(self.path).path)
        if path == "/streams.json":
            names = [f"streams/{quote(name + ('' if file.is_file() else PART))}" for name, file in self.streams.items()]
            self._send_bytes(json.dumps(names).encode(), ".json")
        elif path.startswith("/streams/"):
            self._send_stream(path[len("/streams/"):])
        else:
            relative = Path(path.lstrip("/") or "index.html")
            if relative in player_files():
                self._send_file(ASSETS / relative)
            else:
                self.send_error(HTTPStatus.NOT_FOUND, "not a file of the player")

    def _send_stream(self, name: str) -> None:
        final = self.streams.get(stream_name(name))
        file = None if final is None else final if not name.endswith(PART) else final.with_name(final.name + PART)
        if file is None or not file.is_file():
            self.send_error(HTTPStatus.NOT_FOUND, "no such stream")
            return
        self._send_file(file)

    def _send_bytes(self, data: bytes, suffix: str) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", _TYPES.get(suffix, "application/octet-stream"))
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self._write(data)

    def _send_file(self, file: Path) -> None:
        """``file`` whole, or the byte range asked for (206), or 416 past its end."""
        try:
            handle = file.open("rb")
        except OSError:
            self.send_error(HTTPStatus.NOT_FOUND, "no such file")
            return
        with handle:
            size = handle.seek(0, 2)
            span = byte_range(self.headers.get("Range"), size)
            if span == "unsatisfiable":
                self.send_response(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE)
                self.send_header("Content-Range", f"bytes */{size}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            start, end = span if isinstance(span, tuple) else (0, size)
            handle.seek(start)
            data = handle.read(end - start)
        self.send_response(HTTPStatus.PARTIAL_CONTENT if isinstance(span, tuple) else HTTPStatus.OK)
        if isinstance(span, tuple):
            self.send_header("Content-Range", f"bytes {start}-{start + len(data) - 1}/{size}")
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Content-Type", _TYPES.get(file.suffix, "application/octet-stream"))
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self._write(data)


def make_server(streams: Iterable[str | Path], host: str = "127.0.0.1", port: int = 8000) -> ThreadingHTTPServer:
    """A server of the player and ``streams`` (not started: call ``serve_forever``); port 0 picks a free one."""
    handler = type("Handler", (PlayerHandler,), {"streams": _served_streams(streams)})
    return ThreadingHTTPServer((host, port), handler)


def player_url(server: ThreadingHTTPServer) -> str:
    """The URL of the player page that ``server`` serves."""
    host, port = server.server_address[:2]
    return f"http://{host!s}:{port}/"


def export_web(streams: Iterable[str | Path], directory: str | Path, overwrite: bool = False) -> list[Path]:
    """Write the player and copies of finished ``streams`` into ``directory``, with ``streams.json``
    listing them: a folder any static web server serves as it is. Returns the streams written.
    An existing non-empty ``directory`` is written into only with ``overwrite``."""
    sources = [Path(p) for p in streams]
    for source in sources:
        if not source.is_file():
            raise MissingFileError(f"{source}: no such stream")
        with open_stream(source, device="cpu") as stream:
            if not stream.complete:
                raise SettingsError(f"{source}: the stream is unfinished; export it once its encode has finished")
    names = [stream_name(p) for p in sources]
    if len(set(names)) != len(names):
        raise SettingsError("two streams of the same name: export streams of different names")
    target = Path(directory)
    if target.exists() and (not target.is_dir() or any(target.iterdir())) and not overwrite:
        raise OutputExistsError(f"{target} exists and is not empty (use --force to write into it)")
    (target / "streams").mkdir(parents=True, exist_ok=True)
    for relative in player_files():
        (target / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ASSETS / relative, target / relative)
    written = []
    for source, name in zip(sources, names):
        shutil.copyfile(source, target / "streams" / name)
        written.append(target / "streams" / name)
    (target / "streams.json").write_text(json.dumps([f"streams/{quote(n)}" for n in names]))
    return written
