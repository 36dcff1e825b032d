// A frame's field evaluated per pixel on the GPU (WebGL2): SPEC.md section 3 in a fragment
// shader. The weights come from field.js; the per-axis tables (grid positions, or the frequency
// encoding's sines and cosines) are computed on the CPU in double precision, as SPEC.md pins them,
// and read by the shader, so the GPU does the bicubic reads and the MLP.

import { axisTables } from "./field.js";

const VERTEX = `#version 300 es
void main() {
  vec2 corner = vec2(float((gl_VertexID & 1) * 4 - 1), float((gl_VertexID & 2) * 2 - 1));
  gl_Position = vec4(corner, 0.0, 1.0);
}`;

/**
 * The MLP as GLSL: h0 in, colour out. With `unrolled` (weights in the uniform block), straight-line
 * code with every weight at a constant index, which software renderers run far faster than an
 * indexed uniform array (on SwiftShader, the MLP was most of a frame's time); else loops with
 * constant bounds over weight(n).
 */
function mlpSource(header, unrolled) {
  const layers = header.shapes.slice(header.levels);
  const last = layers.length;
  const out = `  colour = vec4(clamp(vec3(h${last}[0], h${last}[1], h${last}[2]), 0.0, 1.0), 1.0);`;
  let offset = 0;
  const code = layers.map(([rows, cols], i) => {
    const at = offset;
    offset += rows * cols;
    const activate = (s) => (i + 1 < last ? `max(${s}, 0.0)` : s);
    if (unrolled) {
      const w = (n) => `packed[${n >> 2}].${"xyzw"[n & 3]}`;
      const lines = Array.from({ length: rows }, (_, o) => {
        const terms = Array.from({ length: cols - 1 }, (_, c) => ` + ${w(at + o * cols + c)} * h${i}[${c}]`).join("");
        return `  h${i + 1}[${o}] = ${activate(`${w(at + o * cols + cols - 1)}${terms}`)};`;
      });
      return [`  float h${i + 1}[${rows}];`, ...lines].join("\n");
    }
    return `  float h${i + 1}[${rows}];
  for (int o = 0; o < ${rows}; o++) {
    float s = weight(${at} + o * ${cols} + ${cols - 1});
    for (int c = 0; c < ${cols - 1}; c++) s += weight(${at} + o * ${cols} + c) * h${i}[c];
    h${i + 1}[o] = ${activate("s")};
  }`;
  });
  return [...code, out].join("\n");
}

/** The most weights an MLP is unrolled for: the default field has 451; unrolled, the draft preset's 2 211 made its
 * page test (6 frames, 12 draws) take 4.0 s in SwiftShader, against 1.5 s in a loop. */
const UNROLLED = 1024;

/** The fragment shader of a stream's field: its weights as a uniform block when `uniformFloats` holds them. */
function fragmentSource(header, uniformFloats) {
  const parameters = header.shapes.slice(header.levels).reduce((sum, [r, c]) => sum + r * c, 0);
  const inUniforms = parameters <= uniformFloats;
  const inputs = header.latent ? header.levels : 4 * header.frequencies;
  const input = header.latent
    ? `  for (int l = 0; l < ${header.levels}; l++) h0[l] = gridRead(l, i, j);`
    : `  for (int k = 0; k < ${header.frequencies}; k++) {
    h0[k] = texelFetch(columns, ivec2(j, k), 0).r;
    h0[${header.frequencies} + k] = texelFetch(rows, ivec2(i, k), 0).r;
    h0[${2 * header.frequencies} + k] = texelFetch(columns, ivec2(j, ${header.frequencies} + k), 0).r;
    h0[${3 * header.frequencies} + k] = texelFetch(rows, ivec2(i, ${header.frequencies} + k), 0).r;
  }`;
  return `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2D;
uniform sampler2D grids;      // the latent grids stacked by rows: grid l from row gridAt[l]
uniform int gridAt[16];
uniform sampler2D columns;    // the latent field: per column j and grid l, texel (j, l), the bicubic read's 4 weights
uniform sampler2D columnAt;   //   and its 4 clamped columns; the frequency MLP: texel (j, c), channel c of the phases
uniform sampler2D rows;       // the same per row i
uniform sampler2D rowAt;
uniform int height;
${inUniforms
    ? `layout(std140) uniform Weights { vec4 packed[${Math.max(1, Math.ceil(parameters / 4))}]; };
float weight(int n) { return packed[n >> 2][n & 3]; }`
    : `uniform sampler2D layers;    // the MLP's weights, layer after layer, row-major, 4096 a texture row
float weight(int n) { return texelFetch(layers, ivec2(n & 4095, n >> 12), 0).r; }`}
out vec4 colour;

float gridRead(int l, int i, int j) {
  vec4 wx = texelFetch(columns, ivec2(j, l), 0);
  ivec4 cx = ivec4(texelFetch(columnAt, ivec2(j, l), 0));
  vec4 wy = texelFetch(rows, ivec2(i, l), 0);
  ivec4 ry = ivec4(texelFetch(rowAt, ivec2(i, l), 0)) + gridAt[l];
  float sum = 0.0;
  for (int m = 0; m < 4; m++) {
    int r = ry[m];
    vec4 g = vec4(texelFetch(grids, ivec2(cx.x, r), 0).r, texelFetch(grids, ivec2(cx.y, r), 0).r,
                  texelFetch(grids, ivec2(cx.z, r), 0).r, texelFetch(grids, ivec2(cx.w, r), 0).r);
    sum += wy[m] * dot(wx, g);
  }
  return sum;
}

void main() {
  int j = int(gl_FragCoord.x);
  int i = height - 1 - int(gl_FragCoord.y);
  float h0[${inputs}];
${input}
${mlpSource(header, inUniforms && parameters <= UNROLLED)}
}`;
}

/** Grids {rows, cols, data} stacked by rows into one (sum of rows, widest) float texture's data. */
function stack(grids) {
  const width = Math.max(1, ...grids.map((m) => m.cols));
  const height = grids.reduce((sum, m) => sum + m.rows, 0);
  const data = new Float32Array(width * height);
  const at = [];
  let row = 0;
  for (const m of grids) {
    for (let r = 0; r < m.rows; r++) data.set(m.data.subarray(r * m.cols, (r + 1) * m.cols), (row + r) * width);
    at.push(row);
    row += m.rows;
  }
  return { width, height, data, at };
}

/** The MLP's weights, layer after layer, row-major, in one array of `length` floats (zero-padded). */
function flatten(layers, length) {
  const out = new Float32Array(length);
  let at = 0;
  for (const m of layers) {
    out.set(m.data, at);
    at += m.data.length;
  }
  return out;
}

const UNITS = { grids: 0, columns: 1, columnAt: 2, rows: 3, rowAt: 4, layers: 5 };

/** Renders a stream's frames into a canvas with WebGL2. */
export class Renderer {
  /** `canvas` (an HTMLCanvasElement or OffscreenCanvas); throws where WebGL2 with float textures is missing. */
  constructor(canvas) {
    this.canvas = canvas;
    const gl = canvas.getContext("webgl2", { antialias: false, depth: false, preserveDrawingBuffer: true, premultipliedAlpha: false });
    if (!gl) throw new Error("this browser has no WebGL2");
    this.gl = gl;
    this.textures = {};
    this.tablesFor = null;
    this.renderer = (() => {
      const info = gl.getExtension("WEBGL_debug_renderer_info");
      return info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
    })();
  }

  /** Compile the field of `header` (a parsed header, stream.js). */
  setStream(header) {
    const gl = this.gl;
    const shader = (type, source) => {
      const s = gl.createShader(type);
      gl.shaderSource(s, source);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(`shader: ${gl.getShaderInfoLog(s)}`);
      return s;
    };
    const uniformFloats = gl.getParameter(gl.MAX_UNIFORM_BLOCK_SIZE) / 4;
    const program = gl.createProgram();
    gl.attachShader(program, shader(gl.VERTEX_SHADER, VERTEX));
    gl.attachShader(program, shader(gl.FRAGMENT_SHADER, fragmentSource(header, uniformFloats)));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(`program: ${gl.getProgramInfoLog(program)}`);
    if (this.program) gl.deleteProgram(this.program);
    this.program = program;
    this.header = header;
    this.tablesFor = null;
    this.parameters = header.shapes.slice(header.levels).reduce((sum, [r, c]) => sum + r * c, 0);
    this.inUniforms = this.parameters <= uniformFloats;
    gl.useProgram(program);
    for (const [name, unit] of Object.entries(UNITS)) gl.uniform1i(gl.getUniformLocation(program, name), unit);
    if (this.inUniforms) {
      gl.uniformBlockBinding(program, gl.getUniformBlockIndex(program, "Weights"), 0);
      this.weightBuffer = this.weightBuffer || gl.createBuffer();
      gl.bindBufferBase(gl.UNIFORM_BUFFER, 0, this.weightBuffer);
    }
  }

  /** Upload float `data` of `width` x `height` texels (`channels` 1 or 4) to texture unit `unit`. */
  upload(unit, width, height, data, channels = 1) {
    const gl = this.gl;
    const limit = gl.getParameter(gl.MAX_TEXTURE_SIZE);
    if (width > limit || height > limit) throw new Error(`a ${width} x ${height} table exceeds this GPU's textures (${limit})`);
    gl.activeTexture(gl.TEXTURE0 + unit);
    let texture = this.textures[unit];
    if (!texture) {
      texture = this.textures[unit] = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, texture);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    }
    gl.bindTexture(gl.TEXTURE_2D, texture);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 4);
    const [internal, format] = channels === 4 ? [gl.RGBA32F, gl.RGBA] : [gl.R32F, gl.RED];
    gl.texImage2D(gl.TEXTURE_2D, 0, internal, width, height, 0, format, gl.FLOAT, data);
  }

  /** Upload a frame's weights (field.js: the K parameter matrices). */
  setWeights(weights) {
    const gl = this.gl;
    const levels = this.header.levels;
    if (levels) {
      const grids = stack(weights.slice(0, levels));
      this.upload(UNITS.grids, grids.width, grids.height, grids.data);
      gl.uniform1iv(gl.getUniformLocation(this.program, "gridAt"), Int32Array.from(grids.at));
    } else {
      this.upload(UNITS.grids, 1, 1, new Float32Array(1));
    }
    if (this.inUniforms) {
      gl.bindBuffer(gl.UNIFORM_BUFFER, this.weightBuffer);
      gl.bufferData(gl.UNIFORM_BUFFER, flatten(weights.slice(levels), 4 * Math.max(1, Math.ceil(this.parameters / 4))), gl.DYNAMIC_DRAW);
    } else {
      const rows = Math.ceil(this.parameters / 4096);
      this.upload(UNITS.layers, 4096, rows, flatten(weights.slice(levels), 4096 * rows));
    }
  }

  /** The per-axis tables of a `width` x `height` rendering (field.js), as textures. */
  uploadTables(width, height) {
    const tables = axisTables(this.header, width, height);
    if (this.header.latent) {
      const levels = this.header.levels;
      this.upload(UNITS.columns, width, levels, tables.columns.weights, 4);
      this.upload(UNITS.columnAt, width, levels, tables.columns.indices, 4);
      this.upload(UNITS.rows, height, levels, tables.rows.weights, 4);
      this.upload(UNITS.rowAt, height, levels, tables.rows.indices, 4);
    } else {
      this.upload(UNITS.columns, width, tables.channels, transpose(tables.columns, width, tables.channels));
      this.upload(UNITS.rows, height, tables.channels, transpose(tables.rows, height, tables.channels));
      this.upload(UNITS.columnAt, 1, 1, new Float32Array(1));
      this.upload(UNITS.rowAt, 1, 1, new Float32Array(1));
    }
    this.tablesFor = `${width}x${height}`;
  }

  /** Draw the field at the canvas's size (its width and height attributes: its real pixels). */
  render() {
    const gl = this.gl;
    const { width, height } = this.canvas;
    if (this.tablesFor !== `${width}x${height}`) this.uploadTables(width, height);
    gl.uniform1i(gl.getUniformLocation(this.program, "height"), height);
    gl.viewport(0, 0, width, height);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
  }

  /** The canvas's pixels as RGBA bytes, row 0 at the top (what nfcodec.open(path)[k] holds, plus alpha). */
  pixels() {
    const gl = this.gl;
    const { width, height } = this.canvas;
    const raw = new Uint8Array(width * height * 4);
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, raw);
    const out = new Uint8Array(raw.length);
    for (let r = 0; r < height; r++) out.set(raw.subarray((height - 1 - r) * width * 4, (height - r) * width * 4), r * width * 4);
    return out;
  }
}

/** A (count, channels) row-major table as (channels, count): texel (p, c) of a count x channels texture. */
function transpose(table, count, channels) {
  const out = new Float32Array(table.length);
  for (let p = 0; p < count; p++) for (let c = 0; c < channels; c++) out[c * count + p] = table[p * channels + c];
  return out;
}
