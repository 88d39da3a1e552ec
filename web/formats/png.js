// PNG metadata: tEXt chunks written into a PNG the canvas made (PNG spec, sections 5.3 and 11.3.4.3).

const SIGNATURE = [137, 80, 78, 71, 13, 10, 26, 10];

let crcTable = null;

/** CRC-32 (ISO 3309, the polynomial 0xEDB88320 reflected) of `bytes`, as PNG chunks carry it. */
export function crc32(bytes) {
  if (!crcTable) {
    crcTable = new Uint32Array(256);
    for (let n = 0; n < 256; n++) {
      let c = n;
      for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
      crcTable[n] = c >>> 0;
    }
  }
  let c = 0xffffffff;
  for (let i = 0; i < bytes.length; i++) c = crcTable[(c ^ bytes[i]) & 0xff] ^ (c >>> 8);
  return (c ^ 0xffffffff) >>> 0;
}

/** Latin-1 bytes of `text`; characters outside it become '?' (tEXt holds Latin-1 only). */
function latin1(text) {
  return Uint8Array.from(String(text), (ch) => (ch.charCodeAt(0) < 256 ? ch.charCodeAt(0) : 63));
}

/**
 * One tEXt chunk: length, type, `keyword` NUL `text`, CRC of type and data.
 * @param {string} keyword  1-79 Latin-1 characters
 */
export function textChunk(keyword, text) {
  const key = latin1(keyword);
  if (key.length < 1 || key.length > 79) throw new RangeError(`PNG keyword must be 1-79 characters: “${keyword}”`);
  const value = latin1(text);
  const chunk = new Uint8Array(12 + key.length + 1 + value.length);
  const view = new DataView(chunk.buffer);
  view.setUint32(0, key.length + 1 + value.length);
  chunk.set(latin1('tEXt'), 4);
  chunk.set(key, 8);
  chunk.set(value, 9 + key.length);
  view.setUint32(chunk.length - 4, crc32(chunk.subarray(4, chunk.length - 4)));
  return chunk;
}

/**
 * The PNG `png` with a tEXt chunk per entry of `fields` right after its IHDR chunk.
 * @param {Blob} png  a PNG file (canvas.toBlob(..., 'image/png'))
 * @param {Record<string, string|number>} fields  keyword -> text
 * @returns {Promise<Blob>}
 */
export async function withTextChunks(png, fields) {
  const bytes = new Uint8Array(await png.arrayBuffer());
  if (!SIGNATURE.every((b, i) => bytes[i] === b)) throw new TypeError('not a PNG file');
  const ihdrEnd = 8 + 12 + new DataView(bytes.buffer).getUint32(8);
  const chunks = Object.entries(fields).map(([k, v]) => textChunk(k, v));
  return new Blob([bytes.subarray(0, ihdrEnd), ...chunks, bytes.subarray(ihdrEnd)], { type: 'image/png' });
}
