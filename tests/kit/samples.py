"""A `Volume` written as scanners and microscopes write it, each format by its own library: a CT
series of DICOM slices (pydicom), an OME-TIFF (tifffile) and an OME-Zarr pyramid (zarr).

The tests and benchmarks make their samples here, so that what the readers in `volumes/` are
checked against is the formats' own placement rules, written down once:

- DICOM: a standard axial series, LPS+ mm. Column index c steps along the row direction
  (1, 0, 0) (toward the patient's left) by PixelSpacing[1], row index r along the column direction
  (0, 1, 0) (toward posterior) by PixelSpacing[0], and slice k's ImagePositionPatient is the
  world position of its pixel (r, c) = (0, 0) (PS3.3 C.7.6.2.1.1). The volume's RAS+ world x and
  y are LPS's negated, so the stored pixel [r, c] of slice k is the volume's sample
  [k, H-1-r, W-1-c].
- OME-TIFF and OME-Zarr: the array as stored, (z, y, x); spacing as PhysicalSize or `scale`, the
  OME-Zarr's origin as `translation` (an OME-TIFF has none).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from illumgrid.worker.volume import Volume

__all__ = ["ct_slice", "write_dicom_series", "write_ome_tiff", "write_ome_zarr"]

CT_RESCALE = (1.0, -1024.0)  # slope, intercept: stored 0 is -1024 HU, as most CT scanners store


def write_dicom_series(volume: Volume, folder: str | Path, *, rescale: tuple[float, float] = CT_RESCALE,
                       head_first: bool = True) -> Path:
    """Write `volume` (RAS+ mm, values in Hounsfield units) as a standard axial CT series.

    Parameters
    ----------
    volume : Volume
        Values whose ``(value - intercept) / slope`` are whole numbers within int16.
    folder : path-like
        Created if missing; gets one file per slice, ``CT000001.dcm`` ...
    rescale : (float, float)
        RescaleSlope and RescaleIntercept: HU = stored * slope + intercept.
    head_first : bool
        Number the slices from the head down (InstanceNumber 1 at the top, as a scanner running
        toward the feet does); else from the feet up.

    Returns
    -------
    Path
        The folder.
    """
    from pydicom.uid import generate_uid

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    slope, intercept = rescale
    stored = (volume.values - intercept) / slope
    if not np.array_equal(stored, np.rint(stored)) or stored.min() < -32768 or stored.max() > 32767:
        raise ValueError("the volume's values are not whole int16 numbers after the rescale")
    d, h, w = volume.values.shape
    sx, sy, sz = volume.spacing
    x0, y0, z0 = volume.origin
    corner_lps = (-(x0 + (w - 1) * sx), -(y0 + (h - 1) * sy))  # pixel (0, 0): the RAS x and y maxima
    series = {"study": generate_uid(), "series": generate_uid(), "frame": generate_uid()}
    order = range(d - 1, -1, -1) if head_first else range(d)
    for number, k in enumerate(order, start=1):
        ds = ct_slice(stored[k, ::-1, ::-1], position_lps=(*corner_lps, z0 + k * sz), pixel_spacing=(sy, sx),
                      slice_thickness=sz, number=number, rescale=rescale, **series)
        ds.save_as(folder / f"CT{number:06d}.dcm", enforce_file_format=True)
    return folder


def ct_slice(stored: np.ndarray, *, position_lps, orientation=(1, 0, 0, 0, 1, 0), pixel_spacing,
             slice_thickness: float, number: int, study: str, series: str, frame: str | None = None,
             rescale: tuple[float, float] = CT_RESCALE):
    """One CT slice as a pydicom Dataset with its file meta (save it with ``enforce_file_format``).

    Parameters
    ----------
    stored : ndarray, shape (rows, columns)
        Stored values, cast to little-endian int16.
    position_lps : 3 floats
        ImagePositionPatient: LPS+ mm of pixel (0, 0).
    orientation : 6 floats
        ImageOrientationPatient: the row direction (the way column indices run), then the column
        direction (the way row indices run), LPS+.
    pixel_spacing : (float, float)
        mm between rows, between columns (PixelSpacing's order).
    slice_thickness : float
        SliceThickness, mm (readers must not take it for the slice spacing).
    number : int
        InstanceNumber.
    study, series, frame : str
        StudyInstanceUID, SeriesInstanceUID, FrameOfReferenceUID (default: a new one).
    rescale : (float, float)
        RescaleSlope, RescaleIntercept.
    """
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID = CTImageStorage, meta.MediaStorageSOPInstanceUID
    ds.Modality, ds.PatientName, ds.PatientID = "CT", "Phantom^Head", "PHANTOM"
    ds.StudyInstanceUID, ds.SeriesInstanceUID = study, series
    ds.FrameOfReferenceUID = frame or generate_uid()
    ds.SeriesNumber, ds.InstanceNumber, ds.ImageType = 1, number, ["ORIGINAL", "PRIMARY", "AXIAL"]
    ds.PatientPosition, ds.KVP = "HFS", "120"
    ds.ImagePositionPatient = [f"{v:.4f}" for v in position_lps]
    ds.ImageOrientationPatient = [f"{v:g}" for v in orientation]
    ds.PixelSpacing = [f"{v:.6g}" for v in pixel_spacing]
    ds.SliceThickness = f"{slice_thickness:.6g}"
    ds.SliceLocation = f"{position_lps[2]:.4f}"
    ds.Rows, ds.Columns = stored.shape
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
    ds.RescaleSlope, ds.RescaleIntercept, ds.RescaleType = f"{rescale[0]:g}", f"{rescale[1]:g}", "HU"
    ds.WindowCenter, ds.WindowWidth = "40", "400"
    ds.PixelData = np.ascontiguousarray(stored).astype("<i2").tobytes()
    return ds


def write_ome_tiff(volume: Volume, path: str | Path, *, dtype: str | np.dtype = np.uint16,
                   unit: str = "µm") -> Path:
    """Write `volume`'s samples, cast to `dtype`, as a multi-page OME-TIFF (one page per z) with
    its spacing as PhysicalSizeX/Y/Z in `unit`. The origin is not written: OME-TIFF has none."""
    import tifffile

    sx, sy, sz = volume.spacing
    values = volume.values.astype(dtype)
    tifffile.imwrite(path, values, ome=True, photometric="minisblack", metadata={
        "axes": "ZYX", "PhysicalSizeX": sx, "PhysicalSizeXUnit": unit, "PhysicalSizeY": sy,
        "PhysicalSizeYUnit": unit, "PhysicalSizeZ": sz, "PhysicalSizeZUnit": unit})
    return Path(path)


def write_ome_zarr(volume: Volume, path: str | Path, *, levels: int = 3, dtype: str | np.dtype = np.uint16,
                   chunks: tuple[int, int, int] = (64, 64, 64), unit: str = "micrometer") -> Path:
    """Write `volume` as an NGFF 0.4 OME-Zarr (Zarr v2, blosc-zstd chunks) with `levels` levels,
    each the 2 x 2 x 2 mean of the one before (odd ends dropped), placed by scale and translation.

    Level l's spacing is ``spacing * 2**l``; its first sample is the mean of the first 2**l
    samples along each axis, so its translation is ``origin + (2**l - 1) / 2 * spacing``.
    """
    import numcodecs
    import zarr

    group = zarr.open_group(path, mode="w", zarr_format=2)
    data = volume.values
    spacing_zyx, origin_zyx = np.asarray(volume.spacing[::-1]), np.asarray(volume.origin[::-1])
    datasets = []
    for level in range(levels):
        if level:
            d, h, w = (n // 2 * 2 for n in data.shape)
            data = data[:d, :h, :w].reshape(d // 2, 2, h // 2, 2, w // 2, 2).mean(axis=(1, 3, 5))
        step = 2 ** level
        stored = np.rint(data).astype(dtype) if np.dtype(dtype).kind in "iu" else data.astype(dtype)
        group.create_array(str(level), shape=stored.shape, dtype=stored.dtype,
                           chunks=tuple(min(c, n) for c, n in zip(chunks, stored.shape)),
                           compressors=numcodecs.Blosc("zstd", 3, numcodecs.Blosc.BITSHUFFLE))[...] = stored
        datasets.append({"path": str(level), "coordinateTransformations": [
            {"type": "scale", "scale": (spacing_zyx * step).tolist()},
            {"type": "translation", "translation": (origin_zyx + (step - 1) / 2 * spacing_zyx).tolist()}]})
    group.attrs["multiscales"] = [{
        "version": "0.4", "name": Path(path).stem, "datasets": datasets,
        "axes": [{"name": n, "type": "space", "unit": unit} for n in "zyx"]}]
    return Path(path)
