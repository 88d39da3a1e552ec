// OpenEXR reader for what illumgrid writes: single- or multi-part scanline images,
// NO_COMPRESSION, RLE, ZIPS and ZIP, channels of HALF, FLOAT and UINT.
// Spec: https://openexr.com/en/latest/OpenEXRFileLayout.html

export class ExrFormatError extends Error {
  constructor(message) {
    super(message);
    this.name = 'ExrFormatError';
  }
}

const MAGIC = 20000630;
const FLAG_TILED = 0x200;
const FLAG_LONG_NAMES = 0x400;
const FLAG_DEEP = 0x800;
const FLAG_MULTIPART = 0x1000;

const PIXEL_TYPES = ['uint', 'half', 'float'];
const PIXEL_BYTES = { uint: 4, half: 2, float: 4 };
const COMPRESSIONS = ['none', 'rle', 'zips', 'zip', 'piz', 'pxr24', 'b44', 'b44a', 'dwaa', 'dwab'];
const LINES_PER_BLOCK = { none: 1, rle: 1, zips: 1, zip: 16 };

/** Reads little-endian values from a byte buffer, keeping a cursor. */
class Cursor {
  constructor(buffer, offset = 0) {
    this.view = new DataView(buffer);
    this.bytes = new Uint8Array(buffer);
    this.pos = offset;
  }
  u8() { return this.view.getUint8(this.pos++); }
  i32() { const v = this.view.getInt32(this.pos, true); this.pos += 4; return v; }
  u32() { const v = this.view.getUint32(this.pos, true); this.pos += 4; return v; }
  f32() { const v = this.view.getFloat32(this.pos, true); this.pos += 4; return v; }
  f64() { const v = this.view.getFloat64(this.pos, true); this.pos += 8; return v; }
  u64() {
    const lo = this.view.getUint32(this.pos, true);
    const hi = this.view.getUint32(this.pos + 4, true);
    this.pos += 8;
    return hi * 4294967296 + lo;
  }
  cstring() {
    const start = this.pos;
    while (this.bytes[this.pos] !== 0) {
      if (this.pos >= this.bytes.length) throw new ExrFormatError('unterminated string in header');
      this.pos++;
    }
    const s = new TextDecoder().decode(this.bytes.subarray(start, this.pos));
    this.pos++;
    return s;
  }
}

function readAttributeValue(c, type, size) {
  const end = c.pos + size;
  let value;
  switch (type) {
    case 'int': value = c.i32(); break;
    case 'float': value = c.f32(); break;
    case 'double': value = c.f64(); break;
    case 'string':
      value = new TextDecoder().decode(c.bytes.subarray(c.pos, end));
      break;
    case 'v2i': value = [c.i32(), c.i32()]; break;
    case 'v2f': value = [c.f32(), c.f32()]; break;
    case 'v3i': value = [c.i32(), c.i32(), c.i32()]; break;
    case 'v3f': value = [c.f32(), c.f32(), c.f32()]; break;
    case 'box2i': value = { xMin: c.i32(), yMin: c.i32(), xMax: c.i32(), yMax: c.i32() }; break;
    case 'box2f': value = { xMin: c.f32(), yMin: c.f32(), xMax: c.f32(), yMax: c.f32() }; break;
    case 'floatvector': {
      value = new Float32Array(size / 4);
      for (let i = 0; i < value.length; i++) value[i] = c.f32();
      break;
    }
    case 'm33f': case 'm44f': {
      value = new Float32Array(type === 'm33f' ? 9 : 16);
      for (let i = 0; i < value.length; i++) value[i] = c.f32();
      break;
    }
    case 'stringvector': {
      value = [];
      while (c.pos < end) {
        const n = c.i32();
        value.push(new TextDecoder().decode(c.bytes.subarray(c.pos, c.pos + n)));
        c.pos += n;
      }
      break;
    }
    case 'compression': value = COMPRESSIONS[c.u8()] ?? 'unknown'; break;
    case 'lineOrder': value = c.u8(); break;
    case 'chlist': {
      value = [];
      for (;;) {
        const name = c.cstring();
        if (name === '') break;
        const pixelType = PIXEL_TYPES[c.i32()];
        c.pos += 4; // pLinear + reserved
        const xSampling = c.i32();
        const ySampling = c.i32();
        if (!pixelType) throw new ExrFormatError(`channel ${name} has an unknown pixel type`);
        value.push({ name, type: pixelType, xSampling, ySampling });
      }
      break;
    }
    default:
      value = c.bytes.slice(c.pos, end); // opaque: kept as raw bytes
  }
  c.pos = end;
  return value;
}

function readHeader(c) {
  const attributes = {};
  for (;;) {
    const name = c.cstring();
    if (name === '') return attributes;
    const type = c.cstring();
    const size = c.i32();
    if (size < 0 || c.pos + size > c.bytes.length) {
      throw new ExrFormatError(`attribute ${name} runs past the end of the file`);
    }
    attributes[name] = readAttributeValue(c, type, size);
  }
}

async function inflate(bytes) {
  const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream('deflate'));
  return new Uint8Array(await new Response(stream).arrayBuffer());
}

/** Undoes EXR's ZIP/RLE preprocessing: delta predictor then byte de-interleave. */
function unpredictAndDeinterleave(t) {
  for (let i = 1; i < t.length; i++) t[i] = (t[i - 1] + t[i] - 128) & 0xff;
  const out = new Uint8Array(t.length);
  const half = (t.length + 1) >> 1;
  for (let i = 0, j = 0; j < t.length; i++) {
    out[j++] = t[i];
    if (j < t.length) out[j++] = t[half + i];
  }
  return out;
}

function rleDecode(src, expected) {
  const out = new Uint8Array(expected);
  let i = 0;
  let o = 0;
  const s = new Int8Array(src.buffer, src.byteOffset, src.length);
  while (i < src.length && o < expected) {
    const n = s[i++];
    if (n < 0) {
      out.set(src.subarray(i, i - n), o);
      o -= n;
      i -= n;
    } else {
      out.fill(src[i++], o, o + n + 1);
      o += n + 1;
    }
  }
  return out;
}

async function decodeChunk(packed, compression, expected) {
  if (compression === 'none' || packed.length === expected) return packed;
  if (compression === 'zip' || compression === 'zips') {
    return unpredictAndDeinterleave(await inflate(packed));
  }
  if (compression === 'rle') return unpredictAndDeinterleave(rleDecode(packed, expected));
  throw new ExrFormatError(`compression ${compression} is not supported`);
}

const TYPED = { uint: Uint32Array, half: Uint16Array, float: Float32Array };

async function readPartPixels(buffer, header, offsets, multipart, partIndex) {
  const compression = header.compression;
  const linesPerBlock = LINES_PER_BLOCK[compression];
  if (!linesPerBlock) throw new ExrFormatError(`compression ${compression} is not supported`);
  const dw = header.dataWindow;
  const width = dw.xMax - dw.xMin + 1;
  const height = dw.yMax - dw.yMin + 1;
  const channels = header.channels;
  for (const ch of channels) {
    if (ch.xSampling !== 1 || ch.ySampling !== 1) {
      throw new ExrFormatError(`channel ${ch.name} is subsampled, which is not supported`);
    }
  }
  const lineBytes = channels.reduce((s, ch) => s + width * PIXEL_BYTES[ch.type], 0);
  const out = {};
  const outBytes = {};
  for (const ch of channels) {
    const data = new TYPED[ch.type](width * height);
    out[ch.name] = { type: ch.type, data };
    outBytes[ch.name] = new Uint8Array(data.buffer);
  }
  const view = new DataView(buffer);
  const all = new Uint8Array(buffer);
  await Promise.all(Array.from(offsets, async (offset) => {
    let p = offset;
    if (multipart) {
      const part = view.getInt32(p, true);
      if (part !== partIndex) throw new ExrFormatError(`chunk at ${offset} belongs to part ${part}`);
      p += 4;
    }
    const y = view.getInt32(p, true);
    const size = view.getInt32(p + 4, true);
    p += 8;
    const row0 = y - dw.yMin;
    const rows = Math.min(linesPerBlock, height - row0);
    if (row0 < 0 || rows <= 0 || p + size > all.length) {
      throw new ExrFormatError(`chunk at ${offset} (y=${y}) lies outside the data window`);
    }
    const raw = await decodeChunk(all.subarray(p, p + size), compression, rows * lineBytes);
    if (raw.length !== rows * lineBytes) {
      throw new ExrFormatError(`chunk y=${y} unpacks to ${raw.length} bytes, expected ${rows * lineBytes}`);
    }
    let q = 0;
    for (let r = 0; r < rows; r++) {
      for (const ch of channels) {
        const n = width * PIXEL_BYTES[ch.type];
        outBytes[ch.name].set(raw.subarray(q, q + n), (row0 + r) * n);
        q += n;
      }
    }
  }));
  return { width, height, channels: out };
}

/**
 * Parse an OpenEXR file.
 *
 * @param {ArrayBuffer} buffer  the whole file
 * @returns {Promise<Array<{name: string|undefined, header: object, width: number, height: number,
 *   channels: Object<string, {type: 'half'|'float'|'uint', data: Uint16Array|Float32Array|Uint32Array}>}>>}
 *   one entry per part; each channel's data is row-major (height, width); HALF stays as raw
 *   16-bit words (upload them with gl.HALF_FLOAT or convert with halfToFloat).
 * @throws {ExrFormatError} on anything this reader does not handle or a malformed file
 */
export async function parseExr(buffer) {
  const c = new Cursor(buffer);
  if (buffer.byteLength < 8 || c.i32() !== MAGIC) throw new ExrFormatError('not an OpenEXR file (bad magic number)');
  const version = c.u32();
  if ((version & 0xff) !== 2) throw new ExrFormatError(`OpenEXR version ${version & 0xff} is not supported`);
  if (version & (FLAG_TILED | FLAG_DEEP)) throw new ExrFormatError('tiled or deep OpenEXR files are not supported');
  void FLAG_LONG_NAMES; // names are null-terminated either way
  const multipart = (version & FLAG_MULTIPART) !== 0;
  const headers = [];
  if (multipart) {
    for (;;) {
      if (c.bytes[c.pos] === 0) { c.pos++; break; }
      headers.push(readHeader(c));
    }
  } else {
    headers.push(readHeader(c));
  }
  const offsetTables = headers.map((h) => {
    const dw = h.dataWindow;
    if (!dw || !h.channels) throw new ExrFormatError('a part has no dataWindow or channels');
    if (h.type && h.type !== 'scanlineimage') throw new ExrFormatError(`part type ${h.type} is not supported`);
    const lines = LINES_PER_BLOCK[h.compression];
    if (!lines) throw new ExrFormatError(`compression ${h.compression} is not supported`);
    const count = h.chunkCount ?? Math.ceil((dw.yMax - dw.yMin + 1) / lines);
    const table = new Array(count);
    for (let i = 0; i < count; i++) table[i] = c.u64();
    return table;
  });
  return Promise.all(headers.map(async (header, i) => {
    const pixels = await readPartPixels(buffer, header, offsetTables[i], multipart, i);
    return { name: header.name, header, ...pixels };
  }));
}

const HALF_TABLE = (() => {
  const t = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const s = h & 0x8000 ? -1 : 1;
    const e = (h >> 10) & 0x1f;
    const m = h & 0x3ff;
    if (e === 0) t[h] = s * m * 2 ** -24;
    else if (e === 31) t[h] = m ? NaN : s * Infinity;
    else t[h] = s * (1 + m / 1024) * 2 ** (e - 15);
  }
  return t;
})();

/** Convert raw IEEE half words to a Float32Array. */
export function halfToFloat(words) {
  const out = new Float32Array(words.length);
  for (let i = 0; i < words.length; i++) out[i] = HALF_TABLE[words[i]];
  return out;
}

/** Channel data of a part as Float32Array, whatever its stored type. */
export function channelAsFloat(part, name) {
  const ch = part.channels[name];
  if (!ch) throw new ExrFormatError(`part ${part.name} has no channel ${name}`);
  if (ch.type === 'half') return halfToFloat(ch.data);
  if (ch.type === 'float') return ch.data;
  return Float32Array.from(ch.data);
}
