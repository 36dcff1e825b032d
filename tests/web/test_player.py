"""The browser player: its JavaScript decoder under node's test runner, then the page in headless
Chromium (Debian's package, driven by Playwright) against ``nfcodec.open(path)[k]``; and the
``serve`` and ``export-web`` commands."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import nfcodec
from nfcodec.cli import cli
from nfcodec.web import make_server, player_url

from .conftest import KEYINT

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: SwiftShader gives WebGL2 with float textures on a machine without a GPU.
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
#: SPEC.md's tolerance, which the GPU meets too: one level, on at most 0.1 % of a frame's pixels
#: (rounded up: one pixel of the tests' smallest frames is more).
SPEC_SHARE = 0.001
#: The page's player element, in the scripts the tests run in it.
PLAYER = "document.querySelector('nfv-player')"


def test_the_javascript_decoder_matches_nfcodec_under_node(fixtures_folder):
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (Debian: apt-get install nodejs)")
    result = subprocess.run([node, "--test", str(ROOT / "tests" / "web" / "decoder.test.mjs")],
                            env={**os.environ, "NFV_FIXTURES": str(fixtures_folder)}, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
    assert "# fail 0" in result.stdout


# -- the page in a real browser ---------------------------------------------------------


@pytest.fixture(scope="module")
def server(web_streams, tmp_path_factory):
    """``nfcodec serve``'s server on a free port, for the finished streams and a growing one."""
    growing = tmp_path_factory.mktemp("growing") / "live.nfv"
    growing.with_name("live.nfv.part").write_bytes(b"")
    httpd = make_server([*web_streams.values(), growing], port=0)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    httpd.growing = growing  # type: ignore[attr-defined]
    yield httpd
    httpd.shutdown()
    httpd.server_close()


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium with WebGL2 through SwiftShader; skipped, saying why, where it cannot start."""
    if CHROMIUM is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[test]')")
    with sync_playwright() as driver:
        try:
            chromium = driver.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        except Exception as exc:  # noqa: BLE001 - any launch failure is a reason to skip, stated
            pytest.skip(f"Chromium does not start here: {str(exc).splitlines()[0]}")
        yield chromium
        chromium.close()


@pytest.fixture
def page(browser, server):
    page = browser.new_page(device_scale_factor=1)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    yield page
    page.close()
    assert not errors, errors


def open_player(page, server, name: str, width: int | None = None) -> None:
    """The player page on stream ``name``, its first frame shown, the player ``width`` CSS pixels wide."""
    file = name if name.endswith((".nfv", ".part")) else f"{name}.nfv"
    page.goto(f"{player_url(server)}?src=streams/{file}")
    page.wait_for_function(f"() => {{ const p = {PLAYER}; return p.shown === 0 || p.ui.note.textContent; }}")
    note = page.evaluate("() => document.querySelector('nfv-player').ui.note.textContent")
    assert not note, note
    if width:
        page.evaluate(f"(w) => {{ const p = {PLAYER}; p.style.width = w + 'px'; p.fitCanvas(); }}", width)


def shown_pixels(page, frame: int) -> np.ndarray:
    """Frame ``frame`` as the canvas shows it, (h, w, 3) uint8, read back from WebGL."""
    width, height, data = page.evaluate("""async (k) => {
        const p = document.querySelector('nfv-player');
        await p.seek(k);
        return [p.canvas.width, p.canvas.height, Array.from(p.renderer.pixels())];
    }""", frame)
    return np.array(data, np.uint8).reshape(height, width, 4)[:, :, :3]


def assert_within_tolerance(ours: np.ndarray, theirs: np.ndarray) -> None:
    """At most one level off, on at most SPEC_SHARE of the pixels (rounded up)."""
    delta = np.abs(ours.astype(int) - theirs.astype(int)).max(axis=2)
    assert delta.max() <= 1, f"a pixel {delta.max()} levels off"
    assert (delta > 0).sum() <= np.ceil(delta.size * SPEC_SHARE), f"{(delta > 0).sum()} of {delta.size} pixels off by a level"


@pytest.mark.parametrize("name", ["v14_default", "v14_bframes", "v13_default", "v13_bframes", "v12_default",
                                  "v12_moving", "v11_default", "v11_modelled", "v10_default", "v10_moving",
                                  "v5_mlp_draft", "v5_latent", "default_sequential", "default_low_delay",
                                  "default_independent", "draft_sequential", "mlp", "paper"])
def test_the_page_renders_every_frame_as_nfcodec_does(page, server, web_streams, name):
    open_player(page, server, name)
    with nfcodec.open(web_streams[name], device="cpu") as stream:
        count = len(stream)
        out_of_order = sorted(range(count), key=lambda k: (5 * k + 2) % count)  # of six: 2, 1, 0, 5, 4, 3
        for k in [*out_of_order, *range(count)]:
            assert_within_tolerance(shown_pixels(page, k), stream.frame(k))


@pytest.mark.parametrize("name", ["default_sequential", "mlp"])
def test_a_larger_canvas_renders_more_pixels_of_the_field(page, server, web_streams, name):
    with nfcodec.open(web_streams[name], device="cpu") as stream:
        size = (2 * stream.width, 2 * stream.height)
        open_player(page, server, name, width=size[0])
        ours = shown_pixels(page, len(stream) - 1)
        assert ours.shape[:2] == (size[1], size[0])
        assert_within_tolerance(ours, stream.frame(len(stream) - 1, size))


def test_a_seek_to_the_last_frame_fetches_only_its_chain(page, server, web_streams):
    path = web_streams["seek_keyint"]
    open_player(page, server, "seek_keyint")
    fetched, ranges = page.evaluate("""async () => {
        const p = document.querySelector('nfv-player');
        const before = p.stream.bytesFetched;
        await p.seek(49);
        return [p.stream.bytesFetched - before, p.stream.source.ranges];
    }""")
    with nfcodec.open(path, device="cpu") as stream:
        index = stream.index
        needed = sum(index[k].size for k in range(50 - KEYINT, 50))
        expected_last = stream.frame(49)
    assert fetched == needed, (fetched, needed, ranges)
    # In all: the first read, the footer, the index, and that chain.
    index_record = path.stat().st_size - 16 - (index[-1].offset + index[-1].size)
    total = page.evaluate("() => document.querySelector('nfv-player').stream.bytesFetched")
    assert total <= 4096 + 16 + index_record + needed, ranges
    assert_within_tolerance(shown_pixels(page, 49), expected_last)


def test_a_stream_still_being_written_plays_as_it_grows(page, server, web_streams):
    """Frames 1 and 3 are B-frames (on frames 0 and 2, 2 and 4): each is shown once its later reference lands."""
    source = web_streams["default_sequential"].read_bytes()
    part = server.growing.with_name("live.nfv.part")
    with nfcodec.open(web_streams["default_sequential"], device="cpu") as stream:
        index = stream.index
        ends = [e.offset + e.size for e in index]
        expected = [stream.frame(k) for k in range(len(stream))]
    assert [e.kind for e in index[:5]] == ["iframe", "bframe", "pframe", "bframe", "pframe"]
    part.write_bytes(source[: ends[1]])
    open_player(page, server, "live.nfv.part")
    page.wait_for_function("() => document.querySelector('nfv-player').frameCount === 1")
    with part.open("ab") as file:  # frames 2 and 3 land, the next one half written
        file.write(source[ends[1]: ends[3] + 7])
    page.wait_for_function("() => document.querySelector('nfv-player').frameCount === 3", timeout=10_000)
    assert_within_tolerance(shown_pixels(page, 1), expected[1])
    with part.open("ab") as file:
        file.write(source[ends[3] + 7:])
    part.rename(server.growing)  # the encoder finished: index, footer, then the final name
    page.wait_for_function("() => document.querySelector('nfv-player').stream.complete", timeout=10_000)
    assert page.evaluate("() => document.querySelector('nfv-player').frameCount") == len(expected)
    assert_within_tolerance(shown_pixels(page, len(expected) - 1), expected[-1])


def test_a_damaged_record_shows_the_last_good_frame_with_a_note(page, server, web_streams, tmp_path):
    data = bytearray(web_streams["default_low_delay"].read_bytes())
    with nfcodec.open(web_streams["default_low_delay"], device="cpu") as stream:
        entry = stream.index[3]
        last_good = stream.frame(2)
    data[entry.offset + entry.size - 3] ^= 0x10
    damaged = server.growing.with_name("damaged.nfv")
    damaged.write_bytes(bytes(data))
    server.RequestHandlerClass.streams["damaged.nfv"] = damaged
    open_player(page, server, "damaged.nfv")
    shown_pixels(page, 2)
    page.evaluate("""() => { const p = document.querySelector('nfv-player');
        window.damage = null; p.addEventListener('damaged', (e) => { window.damage = e.detail; }); }""")
    assert_within_tolerance(shown_pixels(page, 4), last_good)
    detail = page.evaluate("() => window.damage")
    assert detail["frame"] == 4 and "frame 3" in detail["message"]
    assert "showing frame 2" in page.evaluate("() => document.querySelector('nfv-player').ui.note.textContent")
    page.screenshot(path=str(tmp_path / "damaged.png"))


def test_the_player_plays_and_raises_its_events(page, server, web_streams):
    open_player(page, server, "default_sequential")
    events = page.evaluate("""() => new Promise((resolve) => {
        const p = document.querySelector('nfv-player');
        const seen = [];
        for (const name of ['play', 'frame', 'pause', 'ended']) p.addEventListener(name, () => seen.push(name));
        p.addEventListener('ended', () => resolve([seen, p.currentFrame, p.fps]));
        p.play();
    })""")
    seen, last, fps = events
    assert seen[0] == "play" and seen[-2:] == ["pause", "ended"] and seen.count("frame") == 5
    assert last == 5 and fps > 0
    if os.environ.get("NFV_SCREENSHOT"):  # the README's picture: NFV_SCREENSHOT=docs/player.png
        page.set_viewport_size({"width": 540, "height": 560})
        page.evaluate(f"async () => {{ const p = {PLAYER}; p.style.width = '480px'; p.fitCanvas(); await p.seek(2); }}")
        page.screenshot(path=os.environ["NFV_SCREENSHOT"])


# -- the commands ----------------------------------------------------------------------


def test_serve_prints_its_url_and_answers_range_requests(web_streams):
    path = web_streams["v10_default"]
    process = subprocess.Popen([sys.executable, "-m", "nfcodec", "serve", str(path), "--port", "0"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        url = process.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:") and url.endswith("?src=streams/v10_default.nfv")
        base = url.split("?")[0]
        page = urllib.request.urlopen(base).read().decode()
        assert "<nfv-player>" in page
        assert json.loads(urllib.request.urlopen(base + "streams.json").read()) == ["streams/v10_default.nfv"]
        request = urllib.request.Request(base + "streams/v10_default.nfv", headers={"Range": "bytes=-16"})
        size = path.stat().st_size
        with urllib.request.urlopen(request) as response:
            assert response.status == 206
            assert response.headers["Content-Range"] == f"bytes {size - 16}-{size - 1}/{size}"
            assert response.read() == path.read_bytes()[-16:]
        head = urllib.request.Request(base + "streams/v10_default.nfv", method="HEAD")
        with urllib.request.urlopen(head) as response:
            assert response.status == 200 and response.headers["Content-Length"] == str(size) and response.read() == b""
        with urllib.request.urlopen(urllib.request.Request(base + "player.js", method="HEAD")) as response:
            assert response.headers["Content-Type"] == "text/javascript"
        past = urllib.request.Request(base + "streams/v10_default.nfv", headers={"Range": f"bytes={size}-"})
        with pytest.raises(urllib.error.HTTPError) as error:
            urllib.request.urlopen(past)
        assert error.value.code == 416
        with pytest.raises(urllib.error.HTTPError) as error:
            urllib.request.urlopen(base + "../pyproject.toml")
        assert error.value.code == 404
    finally:
        process.terminate()
        process.wait(timeout=10)


def test_serve_and_export_web_refuse_bad_input_in_one_line(web_streams, tmp_path):
    def run(*args: str) -> tuple[int, str]:
        result = CliRunner().invoke(cli, list(args))
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("nfcodec: error: "), result.output
        return result.exit_code, lines[0]

    status, message = run("serve", str(tmp_path / "none.nfv"), "--port", "0")
    assert status == 1 and "no such stream" in message
    part = tmp_path / "half.nfv.part"
    with nfcodec.open(web_streams["v10_default"], device="cpu") as stream:
        two_frames = stream.index[1].offset + stream.index[1].size
    part.write_bytes(web_streams["v10_default"].read_bytes()[:two_frames])
    status, message = run("export-web", str(part), str(tmp_path / "site"))
    assert status == 2 and "unfinished" in message
    assert not (tmp_path / "site").exists()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    status, message = run("export-web", str(web_streams["v10_default"]), str(tmp_path / "full"))
    assert status == 1 and "not empty" in message
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"


def test_export_web_writes_a_folder_a_static_server_serves(web_streams, tmp_path, browser):
    site = tmp_path / "site"
    result = subprocess.run([sys.executable, "-m", "nfcodec", "export-web", str(web_streams["v10_default"]),
                             str(web_streams["mlp"]), str(site)], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert result.returncode == 0, result.stderr
    assert json.loads((site / "streams.json").read_text()) == ["streams/v10_default.nfv", "streams/mlp.nfv"]
    # Python's plain static server ignores Range: the player falls back to whole-file reads.
    static = subprocess.Popen([sys.executable, "-u", "-m", "http.server", "0", "--bind", "127.0.0.1", "-d", str(site)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = static.stdout.readline()
        port = int(line.split("port ")[1].split()[0])
        page = browser.new_page(device_scale_factor=1)
        page.goto(f"http://127.0.0.1:{port}/index.html")
        page.wait_for_function("() => document.querySelector('nfv-player').shown === 0")
        with nfcodec.open(web_streams["v10_default"], device="cpu") as stream:
            assert_within_tolerance(shown_pixels(page, 2), stream.frame(2))
        assert page.evaluate("() => document.querySelector('nfv-player').stream.source.whole !== null")
        page.close()
    finally:
        static.terminate()
        static.wait(timeout=10)
