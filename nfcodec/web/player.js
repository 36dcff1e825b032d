// <nfv-player>: an .nfv stream played in the page as a video element plays a video.
//
//   <script type="module" src="player.js"></script>
//   <nfv-player src="clip.nfv" autoplay loop></nfv-player>
//
// Attributes: src, autoplay, loop, controls="none" (no control bar). Methods: play(), pause(),
// seek(frame), step(delta). Properties: currentFrame, frameCount, fps (achieved), stream
// (decoder.js), renderer (render.js). Events: loadedmetadata, frame {frame, time}, play, pause,
// seeked {frame}, ended, damaged {frame, message}, progress {frames} (a growing stream gained
// frames), error {message}.

import { NfvStream } from "./decoder.js";
import { Renderer } from "./render.js";

const POLL_MS = 500;

const TEMPLATE = `
<style>
  :host { display: inline-block; position: relative; font: 13px system-ui, sans-serif; color: #eee; background: #000; }
  canvas { display: block; width: 100%; height: auto; image-rendering: auto; }
  .bar { display: flex; gap: 6px; align-items: center; padding: 4px 6px; background: #222; }
  .bar[hidden] { display: none; }
  button { background: #444; color: #eee; border: 0; border-radius: 3px; padding: 2px 8px; cursor: pointer; font: inherit; }
  input[type=range] { flex: 1; min-width: 60px; }
  .note { position: absolute; left: 6px; top: 6px; padding: 2px 6px; background: #a00c; border-radius: 3px; }
  .note:empty { display: none; }
  output { white-space: nowrap; font-variant-numeric: tabular-nums; }
</style>
<canvas part="canvas"></canvas>
<div class="note" part="note"></div>
<div class="bar" part="controls">
  <button class="back" title="previous frame">|&#x25C0;</button>
  <button class="toggle" title="play">&#x25B6;</button>
  <button class="forward" title="next frame">&#x25B6;|</button>
  <input class="seek" type="range" min="0" max="0" value="0" step="1" aria-label="seek">
  <output class="time">0:00.00</output>
  <output class="number">frame 0 / 0</output>
  <output class="rate"></output>
</div>`;

/** Seconds as m:ss.cc. */
function clock(seconds) {
  const m = Math.floor(seconds / 60);
  return `${m}:${(seconds - 60 * m).toFixed(2).padStart(5, "0")}`;
}

export class NfvPlayer extends HTMLElement {
  static get observedAttributes() {
    return ["src", "controls"];
  }

  constructor() {
    super();
    this.attachShadow({ mode: "open" }).innerHTML = TEMPLATE;
    const $ = (selector) => this.shadowRoot.querySelector(selector);
    this.canvas = $("canvas");
    this.ui = { note: $(".note"), bar: $(".bar"), toggle: $(".toggle"), seek: $(".seek"), time: $(".time"), number: $(".number"), rate: $(".rate") };
    this.ui.toggle.onclick = () => (this.playing ? this.pause() : this.play());
    $(".back").onclick = () => this.step(-1);
    $(".forward").onclick = () => this.step(1);
    this.ui.seek.oninput = () => this.seek(Number(this.ui.seek.value));
    this.currentFrame = -1;
    this.shown = null;
    this.playing = false;
    this.fps = 0;
    this.queue = Promise.resolve();
    this.resizer = new ResizeObserver(() => this.fitCanvas());
  }

  connectedCallback() {
    this.resizer.observe(this.canvas);
  }

  disconnectedCallback() {
    this.resizer.disconnect();
    this.pause();
    clearTimeout(this.poller);
  }

  attributeChangedCallback(name, _old, value) {
    if (name === "controls") this.ui.bar.hidden = value === "none";
    if (name === "src" && value) this.load(value);
  }

  /** The number of frames known (a growing stream's rises as it is written). */
  get frameCount() {
    return this.stream ? this.stream.length : 0;
  }

  get src() {
    return this.getAttribute("src");
  }

  set src(value) {
    this.setAttribute("src", value);
  }

  emit(name, detail = {}) {
    this.dispatchEvent(new CustomEvent(name, { detail }));
  }

  /** Open a stream and show its first frame. */
  async load(url) {
    this.pause();
    clearTimeout(this.poller);
    this.currentFrame = -1;
    try {
      this.stream = await NfvStream.open(new URL(url, document.baseURI).href);
      this.renderer = this.renderer || new Renderer(this.canvas);
      this.renderer.setStream(this.stream.header);
      const { width, height } = this.stream.header;
      this.canvas.style.aspectRatio = `${width} / ${height}`;
      if (!this.style.width) this.style.width = `${width}px`;
      this.fitCanvas(false);
      this.updateBar();
      this.emit("loadedmetadata", { width, height, frames: this.frameCount, complete: this.stream.complete });
      if (this.stream.live) this.poll();
      if (this.frameCount) await this.seek(0);
      if (this.hasAttribute("autoplay")) this.play();
    } catch (error) {
      this.note(`cannot play ${url}: ${error.message}`);
      this.emit("error", { message: error.message });
    }
  }

  /** Size the canvas's pixels to its displayed size times the device pixel ratio, and redraw. */
  fitCanvas(redraw = true) {
    if (!this.stream) return;
    const box = this.canvas.getBoundingClientRect();
    const ratio = window.devicePixelRatio || 1;
    const width = Math.max(1, Math.round(box.width * ratio));
    const height = Math.max(1, Math.round((width * this.stream.header.height) / this.stream.header.width));
    if (width === this.canvas.width && height === this.canvas.height) return;
    this.canvas.width = width;
    this.canvas.height = height;
    if (redraw && this.shown) this.renderer.render();
  }

  /** Follow a stream still being written: fetch what it grew by, every POLL_MS. */
  poll() {
    this.poller = setTimeout(async () => {
      try {
        if (await this.stream.refresh()) {
          this.updateBar();
          this.emit("progress", { frames: this.frameCount, complete: this.stream.complete });
        }
      } catch (error) {
        this.note(`reading ${this.src}: ${error.message}`);
      }
      if (this.stream.live) this.poll();
    }, POLL_MS);
  }

  /** Show frame k (queued behind any frame being decoded); a damaged frame leaves the last good one shown, with a note. */
  seek(k) {
    this.queue = this.queue.then(() => this.show(k, true));
    return this.queue;
  }

  async show(k, seeked) {
    if (!this.stream) return;
    const frame = Math.max(0, Math.min(this.frameCount - 1, Math.round(k)));
    this.currentFrame = frame;
    try {
      const weights = await this.stream.weights(frame);
      this.renderer.setWeights(weights);
      this.fitCanvas(false);
      this.renderer.render();
      this.shown = frame;
      this.note(this.stream.note ?? "");
    } catch (error) {
      if (error.name !== "DamagedError") throw error;
      const message = `frame ${frame} is damaged: ${this.shown === null ? "nothing to show" : `showing frame ${this.shown}`}`;
      this.note(message);
      this.emit("damaged", { frame, message: error.message });
    }
    this.updateBar();
    this.emit("frame", { frame, time: this.time(frame) });
    if (seeked) this.emit("seeked", { frame });
  }

  /** Move by `delta` frames and pause. */
  step(delta) {
    this.pause();
    return this.seek(this.currentFrame + delta);
  }

  /** The presentation time of frame k in seconds (frame k is shown at k den / num). */
  time(k) {
    const [num, den] = this.stream.header.fps;
    return (k * den) / num;
  }

  /** Play from the current frame at the stream's rate, or as fast as decoding allows; the fps achieved shows in the bar. */
  play() {
    if (this.playing || !this.stream) return;
    this.playing = true;
    this.ui.toggle.innerHTML = "&#x275A;&#x275A;";
    this.emit("play");
    if (this.currentFrame >= this.frameCount - 1 && this.stream.complete) this.currentFrame = -1;
    const [num, den] = this.stream.header.fps;
    const interval = (1000 * den) / num;
    const shownAt = [];
    const tick = async () => {
      if (!this.playing) return;
      const started = performance.now();
      const next = this.currentFrame + 1;
      if (next >= this.frameCount) {
        if (this.stream.live) {
          this.timer = setTimeout(tick, POLL_MS / 5);
          return;
        }
        if (!this.hasAttribute("loop")) {
          this.pause();
          this.emit("ended");
          return;
        }
        this.currentFrame = -1;
      }
      await (this.queue = this.queue.then(() => this.show(this.currentFrame + 1, false)));
      shownAt.push(performance.now());
      if (shownAt.length > 30) shownAt.shift();
      if (shownAt.length > 1) this.fps = (1000 * (shownAt.length - 1)) / (shownAt[shownAt.length - 1] - shownAt[0]);
      this.ui.rate.textContent = `${this.fps.toFixed(1)} fps`;
      this.timer = setTimeout(tick, Math.max(0, interval - (performance.now() - started)));
    };
    tick();
  }

  pause() {
    if (!this.playing) return;
    this.playing = false;
    clearTimeout(this.timer);
    this.ui.toggle.innerHTML = "&#x25B6;";
    this.emit("pause");
  }

  note(text) {
    this.ui.note.textContent = text;
  }

  updateBar() {
    const { seek, time, number } = this.ui;
    const last = Math.max(0, this.frameCount - 1);
    seek.max = String(last);
    seek.value = String(Math.max(0, this.currentFrame));
    const at = Math.max(0, this.currentFrame);
    time.textContent = `${clock(this.time(at))} / ${clock(this.time(this.frameCount))}`;
    number.textContent = `frame ${at + 1} / ${this.frameCount}${this.stream.complete ? "" : "+"}`;
  }
}

customElements.define("nfv-player", NfvPlayer);
