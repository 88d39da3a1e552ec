// NumPy .npy reader (format versions 1-3, little-endian float32/float64/int/uint arrays).

export class NpyFormatError extends Error {
  constructor(message) {
    super(message);
    this.name = 'NpyFormatError';
  }
}

const DTYPES = {
  '<f4': Float32Array, '<f8': Float64Array, '|u1': Uint8Array, '<u2': Uint16Array,
  '<i2': Int16Array, '<i4': Int32Array, '<u4': Uint32Array, '|i1': Int8Array,
};

/**
 * Parse a .npy file.
 *
 * @param {ArrayBuffer} buffer
 * @returns {{data: TypedArray, shape: number[], dtype: string}} data in C order
 * @throws {NpyFormatError} for Fortran order, big-endian or unknown dtypes, or a short file
 */
export function parseNpy(buffer) {
  const bytes = new Uint8Array(buffer);
  if (bytes[0] !== 0x93 || String.fromCharCode(...bytes.subarray(1, 6)) !== 'NUMPY') {
    throw new NpyFormatError('not a .npy file (bad magic)');
  }
  const major = bytes[6];
  const view = new DataView(buffer);
  const headerLen = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder().decode(bytes.subarray(start, start + headerLen));
  const descr = /'descr':\s*'([^']+)'/.exec(header)?.[1];
  const fortran = /'fortran_order':\s*True/.test(header);
  const shapeText = /'shape':\s*\(([^)]*)\)/.exec(header)?.[1] ?? '';
  const shape = shapeText.split(',').map((s) => s.trim()).filter(Boolean).map(Number);
  if (fortran) throw new NpyFormatError('Fortran-order .npy is not supported');
  const Typed = DTYPES[descr];
  if (!Typed) throw new NpyFormatError(`dtype ${descr} is not supported`);
  const count = shape.reduce((a, b) => a * b, 1);
  const offset = start + headerLen;
  if (offset + count * Typed.BYTES_PER_ELEMENT > buffer.byteLength) {
    throw new NpyFormatError(`file holds fewer than the ${count} values its header declares`);
  }
  // Copy so the array is aligned whatever the header length.
  const data = new Typed(buffer.slice(offset, offset + count * Typed.BYTES_PER_ELEMENT));
  return { data, shape, dtype: descr };
}
