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

/** The fragment shader of a stream's field; WIDTH is the widest layer input or output. */
function fragmentSource(header) {
  const inputs = header.latent ? header.levels : 4 * header.frequencies;
  const width = Math.max(inputs, header.hiddenWidth, 3) + 1;
  return `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2D;
#define LATENT ${header.latent ? 1 : 0}
#define INPUTS ${inputs}
#define CHANNELS ${header.latent ? header.levels : 2 * header.frequencies}
#define OCTAVES ${header.frequencies}
#define LAYERS ${header.shapes.length - header.levels}
#define WIDTH ${width}
uniform sampler2D grids;      // the latent grids stacked by rows: grid l from row gridAt[l].x
uniform ivec3 gridAt[16];     // (first row, rows, cols) of each grid
uniform sampler2D columns;    // per column j, texel (j, c): channel c of the axis table
uniform sampler2D rows;       // per row i, texel (i, c)
uniform sampler2D layers;     // the MLP's weights stacked by rows: layer i from row layerAt[i].x
uniform ivec3 layerAt[LAYERS];  // (first row, rows, cols) of each layer; the last column is the bias
uniform int height;
out vec4 colour;

float keys(float d, float a) {
  float x = abs(d);
  if (x <= 1.0) return ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
  if (x < 2.0) return ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
  return 0.0;
}

float gridRead(int l, float v, float u, float a) {
  ivec3 g = gridAt[l];
  float fi = floor(v);
  float fj = floor(u);
  int i0 = int(fi);
  int j0 = int(fj);
  float sum = 0.0;
  for (int m = -1; m <= 2; m++) {
    int row = g.x + clamp(i0 + m, 0, g.y - 1);
    float inner = 0.0;
    for (int n = -1; n <= 2; n++) {
      inner += keys(u - fj - float(n), a) * texelFetch(grids, ivec2(clamp(j0 + n, 0, g.z - 1), row), 0).r;
    }
    sum += keys(v - fi - float(m), a) * inner;
  }
  return sum;
}

void main() {
  int j = int(gl_FragCoord.x);
  int i = height - 1 - int(gl_FragCoord.y);
  float h[WIDTH];
  float z[WIDTH];
#if LATENT
  for (int c = 0; c < CHANNELS; c++) {
    float v = texelFetch(rows, ivec2(i, c), 0).r;
    float u = texelFetch(columns, ivec2(j, c), 0).r;
    h[c] = gridRead(c, v, u, c == 0 ? -0.75 : -0.5);
  }
#else
  for (int k = 0; k < OCTAVES; k++) {
    h[k] = texelFetch(columns, ivec2(j, k), 0).r;
    h[OCTAVES + k] = texelFetch(rows, ivec2(i, k), 0).r;
    h[2 * OCTAVES + k] = texelFetch(columns, ivec2(j, OCTAVES + k), 0).r;
    h[3 * OCTAVES + k] = texelFetch(rows, ivec2(i, OCTAVES + k), 0).r;
  }
#endif
  int count = INPUTS;
  for (int layer = 0; layer < LAYERS; layer++) {
    ivec3 at = layerAt[layer];
    for (int o = 0; o < at.y; o++) {
      int row = at.x + o;
      float s = texelFetch(layers, ivec2(at.z - 1, row), 0).r;
      for (int c = 0; c < count; c++) s += texelFetch(layers, ivec2(c, row), 0).r * h[c];
      z[o] = layer + 1 < LAYERS ? max(s, 0.0) : s;
    }
    count = at.y;
    for (int o = 0; o < count; o++) h[o] = z[o];
  }
  colour = vec4(clamp(vec3(h[0], h[1], h[2]), 0.0, 1.0), 1.0);
}`;
}

/** Matrices {rows, cols, data} stacked by rows into one (sum of rows, widest) float texture's data. */
function stack(matrices) {
  const width = Math.max(1, ...matrices.map((m) => m.cols));
  const height = matrices.reduce((sum, m) => sum + m.rows, 0);
  const data = new Float32Array(width * height);
  const at = [];
  let row = 0;
  for (const m of matrices) {
    for (let r = 0; r < m.rows; r++) data.set(m.data.subarray(r * m.cols, (r + 1) * m.cols), (row + r) * width);
    at.push(row, m.rows, m.cols);
    row += m.rows;
  }
  return { width, height, data, at };
}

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
    const program = gl.createProgram();
    gl.attachShader(program, shader(gl.VERTEX_SHADER, VERTEX));
    gl.attachShader(program, shader(gl.FRAGMENT_SHADER, fragmentSource(header)));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(`program: ${gl.getProgramInfoLog(program)}`);
    if (this.program) gl.deleteProgram(this.program);
    this.program = program;
    this.header = header;
    this.tablesFor = null;
    gl.useProgram(program);
    ["grids", "columns", "rows", "layers"].forEach((name, unit) => gl.uniform1i(gl.getUniformLocation(program, name), unit));
  }

  /** Upload R32F `data` of `width` x `height` texels to texture unit `unit`. */
  upload(unit, width, height, data) {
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
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.R32F, width, height, 0, gl.RED, gl.FLOAT, data);
  }

  /** Upload a frame's weights (field.js: the K parameter matrices). */
  setWeights(weights) {
    const gl = this.gl;
    const levels = this.header.levels;
    if (levels) {
      const grids = stack(weights.slice(0, levels));
      this.upload(0, grids.width, grids.height, grids.data);
      gl.uniform3iv(gl.getUniformLocation(this.program, "gridAt"), Int32Array.from(grids.at));
    } else {
      this.upload(0, 1, 1, new Float32Array(1));
    }
    const layers = stack(weights.slice(levels));
    this.upload(3, layers.width, layers.height, layers.data);
    gl.uniform3iv(gl.getUniformLocation(this.program, "layerAt"), Int32Array.from(layers.at));
  }

  /** Draw the field at the canvas's size (its width and height attributes: its real pixels). */
  render() {
    const gl = this.gl;
    const { width, height } = this.canvas;
    if (this.tablesFor !== `${width}x${height}`) {
      const tables = axisTables(this.header, width, height);
      this.upload(1, width, tables.channels, transpose(tables.columns, width, tables.channels));
      this.upload(2, height, tables.channels, transpose(tables.rows, height, tables.channels));
      this.tablesFor = `${width}x${height}`;
    }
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
