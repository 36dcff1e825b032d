// The fields of SPEC.md sections 3 and 4 on the CPU: a frame's weights from its chain (LoRA
// updates, motion), the per-axis tables a renderer reads (grid positions, frequency phases), and
// a reference renderer. render.js evaluates the same field per pixel on the GPU.

/** Keys' cubic kernel k_a at offset d (SPEC.md 3.2). */
export function keys(d, a) {
  const x = Math.abs(d);
  if (x <= 1) return (a + 2) * x ** 3 - (a + 3) * x ** 2 + 1;
  if (x < 2) return a * x ** 3 - 5 * a * x ** 2 + 8 * a * x - 4 * a;
  return 0;
}

const clamp = (v, low, high) => (v < low ? low : v > high ? high : v);

/** Bicubic read of a (rows, cols) grid at row position v, column position u, indices clamped (SPEC.md 3.2, step 3). */
function readAt(grid, rows, cols, v, u, a) {
  const i0 = Math.floor(v);
  const j0 = Math.floor(u);
  let sum = 0;
  for (let m = -1; m <= 2; m++) {
    const wy = keys(v - i0 - m, a);
    if (wy === 0) continue;
    const row = clamp(i0 + m, 0, rows - 1) * cols;
    let inner = 0;
    for (let n = -1; n <= 2; n++) inner += keys(u - j0 - n, a) * grid[row + clamp(j0 + n, 0, cols - 1)];
    sum += wy * inner;
  }
  return sum;
}

/** Position of pixel centre `index` of a rendering `count` long on a grid axis of `samples` (SPEC.md 3.2, step 2). */
export const gridPosition = (index, samples, count) => ((2 * index + 1) * samples - count) / (2 * count);

/** Per sample p of an axis of `count` samples: the motion grid's (of `samples` along it) 4 clamped indices and weights at p's position. */
function motionKernels(count, samples) {
  const at = new Int32Array(count * 4);
  const weights = new Float64Array(count * 4);
  for (let p = 0; p < count; p++) {
    const u = gridPosition(p, samples, count);
    const u0 = Math.floor(u);
    for (let n = 0; n < 4; n++) {
      at[p * 4 + n] = clamp(u0 + n - 1, 0, samples - 1);
      weights[p * 4 + n] = keys(u - u0 - (n - 1), -0.5);
    }
  }
  return { at, weights };
}

/** The (m, n) motion values `half` read bicubically at every sample of a (rows, cols) grid, separably (along x, then y). */
function motionAtSamples(half, m, n, rows, cols) {
  const x = motionKernels(cols, n);
  const y = motionKernels(rows, m);
  const along = new Float64Array(m * cols);
  for (let r = 0; r < m; r++) {
    for (let j = 0; j < cols; j++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += x.weights[j * 4 + k] * half[r * n + x.at[j * 4 + k]];
      along[r * cols + j] = s;
    }
  }
  const out = new Float64Array(rows * cols);
  for (let i = 0; i < rows; i++) {
    for (let j = 0; j < cols; j++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += y.weights[i * 4 + k] * along[y.at[i * 4 + k] * cols + j];
      out[i * cols + j] = s;
    }
  }
  return out;
}

/**
 * A grid moved by a (2m, n) motion grid of a `width` x `height` stream (SPEC.md 4.1), in binary64,
 * stored as float32. A sample no motion reaches (both displacements exactly 0) keeps its value.
 */
export function warp(grid, motion, m, n, width, height) {
  const { rows, cols, data } = grid;
  const out = new Float32Array(rows * cols);
  const dy = motionAtSamples(motion.subarray(0, m * n), m, n, rows, cols);
  const dx = motionAtSamples(motion.subarray(m * n), m, n, rows, cols);
  for (let i = 0; i < rows; i++) {
    for (let j = 0; j < cols; j++) {
      const p = i * cols + j;
      out[p] = dy[p] === 0 && dx[p] === 0 ? data[p] : readAt(data, rows, cols, i + (dy[p] * rows) / height, j + (dx[p] * cols) / width, -0.5);
    }
  }
  return { rows, cols, data: out };
}

/** `weights` with their grids moved by a (2m, n) `motion` grid (SPEC.md 4.1), the layers as they are. */
export function moveGrids(header, weights, motion) {
  const [rows2, cols] = header.motion;
  return weights.map((w, i) => (i >= header.levels ? w : warp(w, motion, rows2 / 2, cols, header.width, header.height)));
}

/**
 * A B-frame's reference (SPEC.md section 4): each weight before x a + after x b, a = ahead /
 * (back + ahead) and b = back / (back + ahead) rounded to binary32, every product and sum too.
 */
export function blend(before, after, back, ahead) {
  const a = Math.fround(ahead / (back + ahead));
  const b = Math.fround(back / (back + ahead));
  return before.map((w, i) => {
    const other = after[i].data;
    const data = new Float32Array(w.data.length);
    for (let n = 0; n < data.length; n++) data[n] = Math.fround(w.data[n] * a) + Math.fround(other[n] * b);
    return { rows: w.rows, cols: w.cols, data };
  });
}

/**
 * A version 14 B-frame's reference (SPEC.md section 4): `before` moved by the upper half of `motion`
 * and `after` by the lower half, then blended.
 */
export function blendMoved(header, before, after, back, ahead, motion) {
  const half = motion.length / 2;
  return blend(moveGrids(header, before, motion.subarray(0, half)), moveGrids(header, after, motion.subarray(half)),
    back, ahead);
}

/**
 * The weights of a P-frame from its reference's `weights` and its `update` (SPEC.md section 4), as new arrays:
 * moved, plus B·A/r, plus a version 12 residual on grid 0.
 */
export function applyUpdate(header, weights, update) {
  if (update.rank === 0) return weights;
  const moved = update.motion ? moveGrids(header, weights, update.motion) : weights;
  return moved.map((w, i) => {
    const r = update.ranks[i];
    const a = update.a[i];
    const b = update.b[i];
    const data = new Float32Array(w.data);
    const { rows, cols } = w;
    for (let p = 0; p < rows; p++) {
      for (let q = 0; q < cols; q++) {
        let s = 0;
        for (let k = 0; k < r; k++) s = Math.fround(s + Math.fround(b[p * r + k] * a[k * cols + q]));
        data[p * cols + q] = Math.fround(data[p * cols + q] + Math.fround(s / r));
      }
    }
    if (i === 0 && update.residual) {
      for (let n = 0; n < data.length; n++) data[n] = Math.fround(data[n] + update.residual[n]);
    }
    return { rows, cols, data };
  });
}

/** Pixel-centre coordinates along an axis `count` pixels long, in SPEC.md 3.1's binary32 arithmetic. */
export function axisCoordinates(count, halfExtent) {
  const f = Math.fround;
  const extent = f(halfExtent);
  return Float64Array.from({ length: count }, (_, j) => f(f(f(f(j * 2) + 1) / count - 1) * extent));
}

/**
 * The bicubic read of grids along one axis of a rendering `count` pixels long (SPEC.md 3.2,
 * steps 2 and 3): for pixel p and grid l (of `sizes[l]` samples along the axis; grid 0 with
 * alpha = -3/4, the others -1/2), the 4 kernel weights and the 4 clamped sample indices, at
 * [(l * count + p) * 4 + n]. The read is separable, so a pixel's value of grid l is
 * sum_m wy[m] sum_n wx[n] G[iy[m], ix[n]].
 */
function axisKernels(count, sizes) {
  const weights = new Float32Array(count * sizes.length * 4);
  const indices = new Float32Array(count * sizes.length * 4);
  sizes.forEach((samples, l) => {
    const a = l === 0 ? -0.75 : -0.5;
    for (let p = 0; p < count; p++) {
      const u = gridPosition(p, samples, count);
      const u0 = Math.floor(u);
      for (let n = 0; n < 4; n++) {
        const at = (l * count + p) * 4 + n;
        weights[at] = keys(u - u0 - (n - 1), a);
        indices[at] = clamp(u0 + n - 1, 0, samples - 1);
      }
    }
  });
  return { weights, indices };
}

/**
 * What a renderer reads per axis of a `width` x `height` rendering, {columns, rows, channels}.
 * The latent field: axisKernels of its grids; the frequency MLP: per coordinate its 2L values
 * sin(2^k x) then cos(2^k x) (the encoding is separable by axis, SPEC.md 3.1), (count, 2L) row-major.
 */
export function axisTables(header, width, height) {
  if (header.latent) {
    const grids = header.shapes.slice(0, header.levels);
    return { columns: axisKernels(width, grids.map(([, c]) => c)), rows: axisKernels(height, grids.map(([r]) => r)), channels: header.levels };
  }
  const longer = Math.max(header.width, header.height);
  const L = header.frequencies;
  const phases = (count, extent) => {
    const coords = axisCoordinates(count, extent);
    const out = new Float32Array(count * 2 * L);
    coords.forEach((c, p) => {
      for (let k = 0; k < L; k++) {
        const phase = Math.fround(c * 2 ** k);
        out[p * 2 * L + k] = Math.sin(phase);
        out[p * 2 * L + L + k] = Math.cos(phase);
      }
    });
    return out;
  };
  return { columns: phases(width, header.width / longer), rows: phases(height, header.height / longer), channels: 2 * L };
}

/** The MLP's input h_0 at pixel (i, j) of a `width` x `height` rendering from its axis tables. */
function mlpInput(header, weights, tables, i, j, width, height) {
  if (header.latent) {
    const { columns, rows } = tables;
    return Float64Array.from({ length: header.levels }, (_, l) => {
      const { cols, data } = weights[l];
      const x = (l * width + j) * 4;
      const y = (l * height + i) * 4;
      let sum = 0;
      for (let m = 0; m < 4; m++) {
        const row = rows.indices[y + m] * cols;
        let inner = 0;
        for (let n = 0; n < 4; n++) inner += columns.weights[x + n] * data[row + columns.indices[x + n]];
        sum += rows.weights[y + m] * inner;
      }
      return sum;
    });
  }
  // gamma(p): the sines of x then of y, then the cosines of x then of y.
  const L = header.frequencies;
  const C = tables.channels;
  const h = new Float64Array(4 * L);
  for (let k = 0; k < L; k++) {
    h[k] = tables.columns[j * C + k];
    h[L + k] = tables.rows[i * C + k];
    h[2 * L + k] = tables.columns[j * C + L + k];
    h[3 * L + k] = tables.rows[i * C + L + k];
  }
  return h;
}

/** A frame rendered at `width` x `height` on the CPU (SPEC.md section 3), as RGBA bytes, row 0 at the top. */
export function renderCPU(header, weights, width, height) {
  const tables = axisTables(header, width, height);
  const layers = weights.slice(header.levels);
  const out = new Uint8ClampedArray(width * height * 4);
  for (let i = 0; i < height; i++) {
    for (let j = 0; j < width; j++) {
      let h = mlpInput(header, weights, tables, i, j, width, height);
      layers.forEach(({ rows, cols, data }, layer) => {
        const z = new Float64Array(rows);
        for (let o = 0; o < rows; o++) {
          let s = data[o * cols + cols - 1];
          for (let c = 0; c + 1 < cols; c++) s += data[o * cols + c] * h[c];
          z[o] = layer + 1 < layers.length ? Math.max(s, 0) : s;
        }
        h = z;
      });
      const p = (i * width + j) * 4;
      for (let c = 0; c < 3; c++) out[p + c] = roundHalfEven(clamp(h[c], 0, 1) * 255);
      out[p + 3] = 255;
    }
  }
  return out;
}

function roundHalfEven(v) {
  const r = Math.round(v);
  return r - v === 0.5 && r % 2 ? r - 1 : r;
}
