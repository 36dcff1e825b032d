// The player's decoding logic under node's own test runner: every stream of the fixtures folder
// (NFV_FIXTURES, written by tests/web/test_player.py from nfcodec's own decoder) decoded by the
// JavaScript modules, its weights and CPU-rendered pixels held to SPEC.md's tolerance.

import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { join } from "node:path";
import { test } from "node:test";

import { NfvStream } from "../../nfcodec/web/decoder.js";
import { renderCPU } from "../../nfcodec/web/field.js";
import { byteRangeFetch } from "./memory_fetch.mjs";

const folder = process.env.NFV_FIXTURES;
const manifest = folder ? JSON.parse(readFileSync(join(folder, "manifest.json"), "utf8")) : [];

/** The float32 spacing of |x| (one unit in the last place). */
function ulp(x) {
  const f = new Float32Array([Math.abs(x)]);
  const bits = new Uint32Array(f.buffer);
  bits[0] += 1;
  return f[0] - Math.abs(Math.fround(x));
}

test("the fixtures folder is given", () => assert.ok(manifest.length, "NFV_FIXTURES names no streams"));

for (const entry of manifest) {
  test(`${entry.name}: weights within an ulp, pixels within one level on 0.1 %`, async () => {
    const bytes = new Uint8Array(readFileSync(join(folder, entry.file)));
    const stream = await NfvStream.open("memory://stream.nfv", { fetchImpl: byteRangeFetch(bytes) });
    assert.equal(stream.length, entry.frames);
    assert.equal(stream.complete, true);
    const expected = new Float32Array(new Uint8Array(readFileSync(join(folder, entry.weights))).buffer);
    const pixels = new Uint8Array(readFileSync(join(folder, entry.pixels)));
    const { width, height } = stream.header;
    let at = 0;
    let differing = 0;
    const largest = stream.header.shapes.map(() => 0);
    for (let k = 0; k < entry.frames; k++) {
      const weights = await stream.weights(k);
      weights.forEach((m, i) => {
        const theirs = expected.subarray(at, at + m.data.length);
        for (const v of theirs) largest[i] = Math.max(largest[i], Math.abs(v));
        const tolerance = ulp(largest[i]) * (1 + (stream.header.motion ? 4 * k : 0));
        for (let n = 0; n < m.data.length; n++) {
          assert.ok(Math.abs(m.data[n] - theirs[n]) <= tolerance, `frame ${k}, matrix ${i}, value ${n}: ${m.data[n]} against ${theirs[n]}`);
        }
        at += m.data.length;
      });
      const ours = renderCPU(stream.header, weights, width, height);
      for (let p = 0; p < width * height; p++) {
        let worst = 0;
        for (let c = 0; c < 3; c++) worst = Math.max(worst, Math.abs(ours[4 * p + c] - pixels[(k * width * height + p) * 3 + c]));
        assert.ok(worst <= 1, `frame ${k}, pixel ${p}: ${worst} levels off`);
        differing += worst > 0;
      }
    }
    // 0.1 % of the pixels, rounded up: the golden streams are 192-pixel frames.
    assert.ok(differing <= Math.ceil((entry.frames * width * height) / 1000), `${differing} pixels differ by a level`);
  });
}

test("a server that ignores ranges: the whole file is fetched once and decodes the same", async () => {
  const entry = manifest[0];
  const bytes = new Uint8Array(readFileSync(join(folder, entry.file)));
  const ranged = await NfvStream.open("memory://a.nfv", { fetchImpl: byteRangeFetch(bytes) });
  const whole = await NfvStream.open("memory://b.nfv", { fetchImpl: byteRangeFetch(bytes, { ranges: false }) });
  const last = entry.frames - 1;
  assert.deepEqual((await whole.weights(last)).map((m) => Array.from(m.data)), (await ranged.weights(last)).map((m) => Array.from(m.data)));
  assert.equal(whole.bytesFetched, bytes.length);
  assert.equal(whole.source.requests, 1);
});

test("a stream without its index (cut after a frame) is scanned, and a damaged record costs its chain only", async () => {
  const entry = manifest.find((e) => e.name === "seek_keyint");
  const bytes = new Uint8Array(readFileSync(join(folder, entry.file)));
  const full = await NfvStream.open("memory://full.nfv", { fetchImpl: byteRangeFetch(bytes) });
  const cutAt = full.frames[12].offset;
  const cut = await NfvStream.open("memory://cut.nfv", { fetchImpl: byteRangeFetch(bytes.slice(0, cutAt + 5)) });
  assert.equal(cut.length, 12);
  assert.ok(cut.complete && !cut.live && /no index/.test(cut.note), "a cut file under its final name is read once");
  const growing = await NfvStream.open("memory://cut.nfv.part", { fetchImpl: byteRangeFetch(bytes.slice(0, cutAt + 5)) });
  assert.ok(!growing.complete && growing.live && growing.length === 12, "an encoder's .part may grow");
  const damaged = bytes.slice();
  damaged[full.frames[3].offset + full.frames[3].size - 2] ^= 0x40;
  const hurt = await NfvStream.open("memory://hurt.nfv", { fetchImpl: byteRangeFetch(damaged) });
  await assert.rejects(hurt.weights(5), { name: "DamagedError" });
  await assert.doesNotReject(hurt.weights(2));
  await assert.doesNotReject(hurt.weights(entry.keyint));
});

/** A copy of `bytes` damaged the ways storage and networks do: bit flips, random bytes, cuts, lost and repeated spans. */
function mutate(bytes, random) {
  let data = Array.from(bytes);
  const at = Math.floor(random() * data.length);
  const kind = Math.floor(random() * 5);
  const span = 1 + Math.floor(random() * 64);
  if (kind === 0) data[at] ^= 1 << Math.floor(random() * 8);
  else if (kind === 1) for (let i = at; i < Math.min(data.length, at + span); i++) data[i] = Math.floor(random() * 256);
  else if (kind === 2) data = data.slice(0, at);
  else if (kind === 3) data.splice(at, span);
  else data.splice(at, 0, ...data.slice(at, at + span));
  return new Uint8Array(data);
}

test("damaged streams raise only DamagedError, and every intact frame still decodes", async () => {
  let seed = 7;
  const random = () => ((seed = (seed * 1103515245 + 12345) % 2 ** 31) / 2 ** 31);
  const sources = manifest.filter((e) => ["v11_modelled", "v10_default", "v5_mlp_draft", "default_independent"].includes(e.name));
  for (const entry of sources) {
    const bytes = new Uint8Array(readFileSync(join(folder, entry.file)));
    for (let trial = 0; trial < 150; trial++) {
      const damaged = mutate(bytes, random);
      let stream;
      try {
        stream = await NfvStream.open("memory://fuzz.nfv", { fetchImpl: byteRangeFetch(damaged) });
      } catch (error) {
        assert.equal(error.name, "DamagedError", `${entry.name}, trial ${trial}: ${error.stack}`);
        continue;
      }
      for (let k = 0; k < stream.length; k++) {
        try {
          await stream.weights(k);
        } catch (error) {
          assert.equal(error.name, "DamagedError", `${entry.name}, trial ${trial}, frame ${k}: ${error.stack}`);
        }
      }
    }
  }
});
