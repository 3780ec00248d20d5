"""Volume readers: raw, .npy, NIfTI, NRRD, MetaImage, DICOM and TIFF to a `Volume` (numpy only).

Every reader checks what a header declares against what the file holds *before* allocating the
voxel array, and refuses bad input with a one-line `VolumeError` naming the file. The format
libraries are imported inside their readers so that enabling the extension stays fast.
"""

from __future__ import annotations

import bz2
import gzip
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .volume import Volume, axis_affine

#: NIfTI world space is RAS; LPS = this @ RAS.
RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])

_SUFFIXES = (
    (".nii.gz", "nifti"), (".nii", "nifti"), (".raw", "raw"), (".npy", "npy"),
    (".nrrd", "nrrd"), (".nhdr", "nrrd"), (".mha", "metaimage"), (".mhd", "metaimage"),
    (".tif", "tiff"), (".tiff", "tiff"), (".dcm", "dicom"),
)
_RAW_NAME = re.compile(r"_(\d+)x(\d+)x(\d+)_([a-z]+\d+)\.raw$", re.IGNORECASE)
_RAW_DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "float32", "float64")
_ENDIAN = {"little": "<", "big": ">"}
#: NRRD patient spaces as sign flips of their axes relative to LPS.
_NRRD_SPACES = {
    "left-posterior-superior": (1, 1, 1), "lps": (1, 1, 1),
    "right-anterior-superior": (-1, -1, 1), "ras": (-1, -1, 1),
    "left-anterior-superior": (1, -1, 1), "las": (1, -1, 1),
}
_MET_TYPES = {
    "MET_UCHAR": "u1", "MET_CHAR": "i1", "MET_USHORT": "u2", "MET_SHORT": "i2",
    "MET_UINT": "u4", "MET_INT": "i4", "MET_ULONG": "u4", "MET_LONG": "i4",
    "MET_ULONG_LONG": "u8", "MET_LONG_LONG": "i8", "MET_FLOAT": "f4", "MET_DOUBLE": "f8",
}
#: A MetaImage header longer than this is not a header.
_MET_MAX_HEADER = 1 << 16
_CHUNK = 1 << 20


class VolumeError(ValueError):
    """Bad input volume. The message is one line: ``<file name>: <problem>``."""


@dataclass
class _Decoded:
    """What a format reader hands to `_finish`: voxels [x, y, z] in the file's dtype."""

    data: np.ndarray
    affine: np.ndarray
    dtype: str
    modality: str | None = None
    units: str = "intensity"
    warnings: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)


def _error(path, problem) -> VolumeError:
    return VolumeError(f"{Path(path).name}: {' '.join(str(problem).split())}")


def _dims(shape) -> str:
    return "x".join(str(int(s)) for s in shape)


def read_volume(path, *, shape=None, dtype=None, spacing=None, endian=None,
                series=None) -> Volume:
    """Read a scalar volume from a file or a DICOM series folder.

    Parameters
    ----------
    path : str or Path
        ``.raw``, ``.npy``, ``.nii``/``.nii.gz``, ``.nrrd``/``.nhdr``, ``.mha``/``.mhd``,
        ``.tif``/``.tiff`` (pages are z), a multi-frame ``.dcm`` or a folder holding one DICOM
        series.
    shape, dtype, endian : optional, raw files only
        ``(X, Y, Z)`` with X fastest in the file, a numpy dtype name and ``'little'`` (default)
        or ``'big'``. They override what a ``name_XxYxZ_dtype.raw`` file name says.
    spacing : 3 floats, optional, raw, .npy and TIFF only
        Voxel size in mm along x, y, z (default 1). Other formats carry their own.
    series : str, optional, DICOM folders only
        The SeriesInstanceUID to read from a folder holding several series (default: the one
        with the most files; a warning lists the others).

    Returns
    -------
    Volume
        float32 data indexed [x, y, z]; ``affine`` maps voxel index to LPS mm; ``metadata`` has
        ``'dtype'`` (the file's), ``'format'`` and ``'warnings'``.

    Raises
    ------
    VolumeError
        On a missing, unsupported, truncated, corrupt, non-3-D, constant or all-NaN input.
        NaN/Inf voxels are not an error: they are set to the minimum finite value and
        counted in a warning.
    """
    path = Path(path)
    if not path.exists():
        raise _error(path, "file does not exist")
    kind = _kind(path)
    if kind != "raw" and (shape, dtype, endian) != (None, None, None):
        raise _error(path, "shape=, dtype= and endian= only apply to .raw files")
    if spacing is not None and kind not in ("raw", "npy", "tiff"):
        raise _error(path, f"spacing= only applies to raw, .npy and TIFF files; {kind} files "
                           "carry their own geometry")
    if series is not None and not path.is_dir():
        raise _error(path, "series= (--series) picks a series from a DICOM folder")
    if kind == "dicom":
        decoded = _read_dicom(path, series)
    elif kind == "raw":
        decoded = _read_raw(path, shape, dtype, _spacing(path, spacing), endian)
    elif kind in ("npy", "tiff"):
        decoded = _READERS[kind](path, _spacing(path, spacing))
    else:
        decoded = _READERS[kind](path)
    return _finish(path, kind, decoded)


def volume_info(vol: Volume) -> dict:
    """A JSON-serialisable summary of a volume (shape, dtype, geometry, provenance)."""
    meta = vol.metadata
    return {
        "shape": list(vol.shape),
        "dtype": meta.get("dtype", str(vol.data.dtype)),
        "spacing_mm": [float(s) for s in vol.spacing],
        "value_range": list(vol.value_range),
        "affine": vol.affine.tolist(),
        "modality": vol.modality,
        "units": vol.units,
        "format": meta.get("format"),
        "source": vol.source,
        "warnings": [str(w) for w in meta.get("warnings", [])],
    }


def _kind(path: Path) -> str:
    if path.is_dir():
        return "dicom"
    name = path.name.lower()
    for suffix, kind in _SUFFIXES:
        if name.endswith(suffix):
            return kind
    expected = ", ".join(s for s, _ in _SUFFIXES)
    raise _error(path, f"unsupported file type (expected {expected} or a DICOM folder)")


def _spacing(path, spacing) -> np.ndarray:
    if spacing is None:
        return np.ones(3)
    s = np.asarray(spacing, dtype=np.float64).ravel()
    if s.size != 3 or not np.all(np.isfinite(s) & (s > 0)):
        raise _error(path, f"spacing must be 3 positive numbers, got {spacing!r}")
    return s


def _check_holds(path, declared: str, needed: int, available: int, holder="the file"):
    """Refuse when the file holds fewer bytes than a header declares (before allocating)."""
    if available < needed:
        raise _error(path, f"header declares {declared} = {needed} bytes but {holder} holds "
                           f"only {available}")


def _inflated_size(path, stream, cap: int) -> int:
    """Bytes a decompressing stream yields, counting up to just past ``cap`` (nothing kept).

    Reading on to the end when the stream is no longer than ``cap`` also verifies its CRC.
    """
    total = 0
    try:
        while total <= cap and (chunk := stream.read(_CHUNK)):
            total += len(chunk)
    except (OSError, EOFError, zlib.error) as exc:
        raise _error(path, f"corrupt compressed data ({exc})") from None
    return total


# --- raw and .npy ------------------------------------------------------------------------------


def _raw_dtype(path, dtype, endian) -> np.dtype:
    try:
        dt = np.dtype(dtype)
    except TypeError:
        dt = None
    if dt is None or dt.name not in _RAW_DTYPES:
        raise _error(path, f"unsupported raw dtype {dtype!r} (expected one of "
                           f"{', '.join(_RAW_DTYPES)})")
    if endian not in (None, *_ENDIAN):
        raise _error(path, f"endian must be 'little' or 'big', got {endian!r}")
    return dt.newbyteorder(_ENDIAN[endian or "little"])


def _read_raw(path, shape, dtype, spacing, endian) -> _Decoded:
    match = _RAW_NAME.search(path.name)
    if (shape is None or dtype is None) and match is None:
        raise _error(path, "name is not <name>_<X>x<Y>x<Z>_<dtype>.raw: pass shape=(X, Y, Z) "
                           "and dtype=")
    shape = tuple(int(s) for s in (shape if shape is not None else match.groups()[:3]))
    dt = _raw_dtype(path, dtype if dtype is not None else match.group(4).lower(), endian)
    if len(shape) != 3 or min(shape) < 1:
        raise _error(path, f"shape must be 3 positive sizes (X, Y, Z), got {shape}")
    needed = int(np.prod(shape, dtype=object)) * dt.itemsize
    size = path.stat().st_size
    if size != needed:
        order = "" if dt.itemsize == 1 or endian in (None, "little") else " big-endian"
        raise _error(path, f"file has {size} bytes but shape {_dims(shape)} {dt.name}{order} "
                           f"needs {needed}")
    data = np.fromfile(path, dtype=dt).reshape(shape[::-1]).transpose(2, 1, 0)
    return _Decoded(data, axis_affine(spacing), str(dt))


def _read_npy(path, spacing) -> _Decoded:
    fmt = np.lib.format
    headers = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}
    with open(path, "rb") as fh:
        try:
            version = fmt.read_magic(fh)
            shape, _, dt = headers[version](fh)
        except KeyError:
            raise _error(path, f"unsupported .npy format version {version}") from None
        except ValueError as exc:
            raise _error(path, f"not a readable .npy file ({exc})") from None
        start = fh.tell()
    if dt.hasobject or dt.kind not in "biuf":
        raise _error(path, f"unsupported .npy dtype {dt} (expected a real numeric type)")
    needed = int(np.prod(shape, dtype=object)) * dt.itemsize
    _check_holds(path, f"{_dims(shape)} {dt}", needed, path.stat().st_size - start)
    return _Decoded(np.load(path, allow_pickle=False), axis_affine(spacing), str(dt))


# --- NIfTI -------------------------------------------------------------------------------------


def _read_nifti(path) -> _Decoded:
    import nibabel as nib

    try:
        img = nib.load(str(path))
        header = img.header
        dt = header.get_data_dtype()
        needed = int(header.get_data_offset()) + int(np.prod(img.shape, dtype=object)) * dt.itemsize
    except (gzip.BadGzipFile, EOFError, zlib.error) as exc:
        raise _error(path, f"corrupt compressed data ({exc})") from None
    except (nib.filebasedimages.ImageFileError, OSError) as exc:
        if path.name.lower().endswith(".gz"):  # nibabel hides a truncated stream: probe it
            with gzip.open(path, "rb") as stream:
                _inflated_size(path, stream, _CHUNK)
        raise _error(path, f"not a readable NIfTI file ({exc})") from None
    if path.name.lower().endswith(".gz"):
        with gzip.open(path, "rb") as stream:
            available = _inflated_size(path, stream, needed)
    else:
        available = path.stat().st_size
    _check_holds(path, f"{_dims(img.shape)} {dt}", needed, available)
    if dt.fields is not None or dt.kind == "V":
        raise _error(path, f"holds colour voxels ({dt}, RGB or RGBA): PVRT reads greyscale "
                           "scans (CT, MR, ...)")
    if dt.kind == "c":
        raise _error(path, f"complex voxels ({dt}) are not supported: save the magnitude")
    try:
        data = img.get_fdata(dtype=np.float32)  # applies scl_slope / scl_inter
    except (OSError, EOFError, zlib.error, ValueError) as exc:
        raise _error(path, f"cannot read the NIfTI voxels ({exc})") from None
    return _Decoded(data, RAS_TO_LPS @ _in_mm(img.affine, header.get_xyzt_units()[0]), str(dt))


#: Millimetres per NIfTI distance unit (xyzt_units); "unknown" is taken as mm, as NIfTI says.
_NIFTI_MM = {"meter": 1000.0, "mm": 1.0, "micron": 1e-3, "unknown": 1.0}


def _in_mm(affine: np.ndarray, unit: str) -> np.ndarray:
    """``affine`` (4, 4) with its voxel axes and origin in mm, from NIfTI distance ``unit``."""
    scaled = np.array(affine, dtype=np.float64)
    scaled[:3] *= _NIFTI_MM.get(unit, 1.0)
    return scaled


# --- NRRD --------------------------------------------------------------------------------------


def _read_nrrd(path) -> _Decoded:
    import nrrd

    with open(path, "rb") as fh:
        try:
            header = nrrd.read_header(fh)
            _volume_shape(path, header["sizes"])
            _check_nrrd_size(path, header, fh.tell())
            data = nrrd.read_data(header, fh, str(path), index_order="F")
        except (nrrd.NRRDError, KeyError, OSError, EOFError, zlib.error) as exc:
            raise _error(path, f"not a readable NRRD file ({exc})") from None
    affine, warnings = _nrrd_affine(header)
    return _Decoded(data, affine, str(data.dtype), warnings=warnings)


def _check_nrrd_size(path, header, start: int):
    """Compare the voxel bytes the header declares with what the (data) file holds.

    ``start`` is where attached data begin; a detached ``data file`` is read from its start.
    """
    from nrrd.reader import _determine_datatype  # the NRRD type-name table of pinned pynrrd

    dt = _determine_datatype(header)
    count = int(np.prod(header["sizes"], dtype=object))
    encoding = header["encoding"].lower()
    data_file = header.get("data file", header.get("datafile"))
    source = path.parent / data_file if data_file is not None else path
    openers = {"gzip": gzip.open, "gz": gzip.open, "bzip2": bz2.open, "bz2": bz2.open}
    with open(source, "rb") as fh:
        fh.seek(0 if data_file is not None else start)
        if encoding in openers:
            with openers[encoding](fh) as stream:
                available = _inflated_size(path, stream, count * dt.itemsize)
        else:
            available = source.stat().st_size - fh.tell()
    # a text value takes at least one byte
    needed = count if encoding in ("ascii", "text", "txt") else count * dt.itemsize
    _check_holds(path, f"{_dims(header['sizes'])} {dt}", needed, available)


def _nrrd_affine(header) -> tuple[np.ndarray, list]:
    """LPS affine from ``space``, ``space directions`` and ``space origin``.

    An absent or non-patient space (``scanner-xyz``, ``3D-right-handed`` ...) gives an
    axis-aligned affine with the axis spacings (a warning for a space that is present).
    """
    space = str(header.get("space", "")).lower()
    directions = header.get("space directions")
    flips = _NRRD_SPACES.get(space)
    if flips is not None and directions is not None:
        flip = np.asarray(flips, dtype=np.float64)
        affine = np.eye(4)
        affine[:3, :3] = flip[:, None] * np.asarray(directions, dtype=np.float64).T
        affine[:3, 3] = flip * np.asarray(header.get("space origin", np.zeros(3)), dtype=float)
        return affine, []
    if directions is not None:
        spacing = np.linalg.norm(np.asarray(directions, dtype=np.float64), axis=1)
    else:
        spacing = np.asarray(header.get("spacings", np.ones(3)), dtype=np.float64)
    spacing = np.where(np.isfinite(spacing) & (spacing > 0), spacing, 1.0)
    text = " x ".join(f"{s:g}" for s in spacing)
    warnings = [f"NRRD space '{space}' is not a patient space: read axis-aligned with "
                f"spacing {text} mm"] if space else []
    return axis_affine(spacing), warnings


# --- MetaImage ---------------------------------------------------------------------------------


def _metaimage_header(path) -> tuple[dict, int]:
    """``key = value`` fields (keys lower-cased) up to ElementDataFile, and the header length."""
    with open(path, "rb") as fh:
        head = fh.read(_MET_MAX_HEADER)
    fields, offset = {}, 0
    for line in head.splitlines(keepends=True):
        offset += len(line)
        key, sep, value = line.decode("latin-1").partition("=")
        if not sep:
            if line.strip():
                raise _error(path, f"not a MetaImage header line: {line[:40]!r}")
            continue
        fields[key.strip().lower()] = value.strip()
        if key.strip().lower() == "elementdatafile":
            return fields, offset
    raise _error(path, "no ElementDataFile line in the MetaImage header")


def _floats(path, fields, keys, default, count) -> np.ndarray:
    """The first of ``keys`` present in ``fields`` as ``count`` floats, else ``default``."""
    text = next((fields[k] for k in keys if k in fields), None)
    if text is None:
        return np.asarray(default, dtype=np.float64)
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        values = np.array([])
    if values.size != count:
        raise _error(path, f"{keys[0]} = {text!r}: expected {count} numbers")
    return values


def _read_metaimage(path) -> _Decoded:
    fields, header_end = _metaimage_header(path)
    if "dimsize" not in fields:
        raise _error(path, "no DimSize in the MetaImage header")
    ndims = int(_floats(path, fields, ("ndims",), [3], 1)[0])
    dims = _volume_shape(path, _floats(path, fields, ("dimsize",), [], ndims).astype(np.int64))
    if _floats(path, fields, ("elementnumberofchannels",), [1], 1)[0] != 1:
        raise _error(path, "ElementNumberOfChannels > 1: only scalar images are supported")
    etype = fields.get("elementtype", "")
    if etype not in _MET_TYPES:
        raise _error(path, f"unsupported ElementType {etype!r}")
    msb = fields.get("elementbyteordermsb", fields.get("binarydatabyteordermsb", "False"))
    dt = np.dtype(_MET_TYPES[etype]).newbyteorder(">" if msb.lower() == "true" else "<")
    spacing = _floats(path, fields, ("elementspacing", "elementsize"), np.ones(3), 3)
    matrix = _floats(path, fields, ("transformmatrix", "rotation", "orientation"),
                     np.eye(3).ravel(), 9).reshape(3, 3)
    affine = np.eye(4)
    affine[:3, :3] = matrix.T * spacing  # row i of TransformMatrix is the direction of axis i
    affine[:3, 3] = _floats(path, fields, ("offset", "position", "origin"), np.zeros(3), 3)
    data = _metaimage_voxels(path, fields, header_end, dims, dt)
    return _Decoded(data.reshape(dims[::-1]).transpose(2, 1, 0), affine, str(dt))


def _metaimage_voxels(path, fields, header_end, dims, dt) -> np.ndarray:
    """The flat voxel array, from LOCAL data or the ElementDataFile, raw or zlib-compressed."""
    name = fields["elementdatafile"]
    if name.upper() == "LOCAL":
        source, start = path, header_end
    elif name.upper().startswith("LIST") or "%" in name:
        raise _error(path, f"ElementDataFile = {name}: multi-file data is not supported")
    else:
        source = path.parent / name
        start = int(_floats(path, fields, ("headersize",), [0], 1)[0])
        if not source.is_file():
            raise _error(path, f"ElementDataFile {name} not found next to the header")
    count = int(np.prod(dims, dtype=object))
    needed = count * dt.itemsize
    size = source.stat().st_size
    declared = f"DimSize {_dims(dims)} {fields['elementtype']}"
    if fields.get("compresseddata", "false").lower() == "true":
        with open(source, "rb") as fh:
            fh.seek(start)
            try:
                raw = zlib.decompressobj(zlib.MAX_WBITS | 32).decompress(fh.read(), needed)
            except zlib.error as exc:
                raise _error(path, f"corrupt compressed data ({exc})") from None
        _check_holds(path, declared, needed, len(raw), "the decompressed stream")
        return np.frombuffer(raw, dtype=dt)
    if start == -1:  # HeaderSize = -1: the data are the last bytes of the file
        start = max(size - needed, 0)
    _check_holds(path, declared, needed, size - start)
    return np.fromfile(source, dtype=dt, count=count, offset=start)


# --- TIFF --------------------------------------------------------------------------------------


def _read_tiff(path, spacing) -> _Decoded:
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            if not tif.series:
                raise _error(path, "no image pages in the TIFF file")
            series = tif.series[0]
            if len(series.shape) == 4 and series.shape[-1] in (3, 4):
                raise _error(path, f"pages have {series.shape[-1]} samples per pixel "
                                   "(colour?): only scalar stacks are supported")
            _volume_shape(path, series.shape)
            if series.dataoffset is not None:  # uncompressed, contiguous
                _check_holds(path, f"{_dims(series.shape)} {series.dtype}",
                             series.dataoffset + series.nbytes, path.stat().st_size)
            data = series.asarray()
    except (tifffile.TiffFileError, OSError) as exc:
        raise _error(path, f"not a readable TIFF file ({exc})") from None
    return _Decoded(data.transpose(2, 1, 0), axis_affine(spacing), str(data.dtype))


# --- DICOM -------------------------------------------------------------------------------------


def _read_dicom(path, series=None) -> _Decoded:
    if path.is_dir():
        headers, warnings = _dicom_headers(path, series)
        if len(headers) > 1:
            return _dicom_series(path, headers, warnings)
        file = headers[0][0]
    else:
        file, warnings = path, []
    ds = _dcmread(path, file)
    _check_image(path, ds)
    _check_pixel_length(path, ds)
    if _frames(path, ds) < 2:
        raise _error(path, "only one 2-D DICOM image in the folder" if path.is_dir() else
                     "holds a single 2-D DICOM image: pass the folder of its series")
    decoded = _dicom_multiframe(path, ds)
    decoded.warnings[:0] = warnings
    return decoded


def _dcmread(path, file, stop_before_pixels=False):
    """pydicom's dataset of ``file`` (files without the DICOM preamble and meta header too);
    a one-line VolumeError for anything that is not a readable DICOM file."""
    import pydicom

    try:
        try:
            ds = pydicom.dcmread(file, stop_before_pixels=stop_before_pixels)
        except pydicom.errors.InvalidDicomError:
            ds = pydicom.dcmread(file, stop_before_pixels=stop_before_pixels, force=True)
            if not any(k in ds for k in ("SOPClassUID", "Modality", "Rows")):
                raise _error(path, "not a DICOM file (no DICOM header)") from None
        ds.get("Rows")                     # parse the elements we need now, not later
    except VolumeError:
        raise
    except (EOFError, OSError, ValueError, TypeError, KeyError, AttributeError,
            NotImplementedError, pydicom.errors.InvalidDicomError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        what = "truncated" if isinstance(exc, EOFError) or "truncat" in reason.lower() \
            else "not a readable DICOM file"
        raise _error(path, f"{what} ({reason})") from None
    return ds


#: What a DICOM object without pixel data is, by SOP class name or modality.
_NOT_IMAGES = (("RT Plan", "an RT plan"), ("RT Structure Set", "an RT structure set"),
               ("Structured Report", "a structured report"), ("SR Document", "a structured "
               "report"), ("Waveform", "a waveform"), ("ECG", "a waveform (ECG)"),
               ("Presentation State", "a presentation state"), ("Directory", "a DICOMDIR"))
_NOT_IMAGE_MODALITIES = {"RTPLAN": "an RT plan", "RTSTRUCT": "an RT structure set",
                         "SR": "a structured report", "ECG": "a waveform (ECG)",
                         "PR": "a presentation state", "KO": "a key object selection"}


def _check_image(path, ds, pixels_read: bool = True) -> None:
    """Refuse, in one line that says what it is, a DICOM object that is no greyscale image
    (``pixels_read=False``: ``ds`` was read without its pixel data)."""
    try:
        sop = ds.get("SOPClassUID")
        name = sop.name if sop is not None else ""
        if pixels_read and not any(k in ds for k in ("PixelData", "FloatPixelData",
                                                     "DoubleFloatPixelData")):
            what = next((w for key, w in _NOT_IMAGES if key in name), None) or \
                _NOT_IMAGE_MODALITIES.get(str(ds.get("Modality", "")))
            what = what or (f"no image (no pixel data; SOP class {name or 'unknown'})")
            raise _error(path, f"holds {what}, not an image: PVRT reads CT, MR and other "
                               "greyscale image series")
        missing = [k for k in ("Rows", "Columns", "BitsAllocated") if ds.get(k) in (None, "")]
        if missing:
            raise _error(path, f"its image header lacks {', '.join(missing)}: the pixel data "
                               "cannot be laid out")
        samples = int(ds.get("SamplesPerPixel", 1) or 1)
        photometric = str(ds.get("PhotometricInterpretation", "MONOCHROME2"))
        if samples != 1 or not photometric.startswith("MONOCHROME"):
            raise _error(path, f"is a colour image ({photometric}, {samples} samples per "
                               "pixel): PVRT reads greyscale scans (CT, MR, ...)")
        _frames(path, ds)
    except VolumeError:
        raise
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        raise _error(path, f"a DICOM header value cannot be read ({' '.join(str(exc).split())})"
                     ) from None


def _check_pixel_length(path, ds) -> None:
    """Refuse uncompressed pixel data shorter than its header declares (a truncated file)."""
    syntax = getattr(ds.get("file_meta", {}), "TransferSyntaxUID", None)
    if "PixelData" not in ds or (syntax is not None and syntax.is_compressed):
        return
    expected = (int(ds.Rows) * int(ds.Columns) * _frames(path, ds)
                * int(ds.get("SamplesPerPixel", 1) or 1) * int(ds.BitsAllocated) // 8)
    have = len(ds.PixelData)
    if have < expected:
        raise _error(path, f"truncated: its pixel data holds {have} of the {expected} bytes "
                           "its header declares")


def _frames(path, ds) -> int:
    try:
        return int(ds.get("NumberOfFrames", 1) or 1)
    except (ValueError, TypeError) as exc:
        raise _error(path, f"NumberOfFrames cannot be read ({exc})") from None


#: The largest share of a series' slices that may lack ImagePositionPatient and be skipped;
#: with more, every slice is stacked by InstanceNumber instead.
MAX_UNPLACED_SHARE = 0.25
#: Suffixes of files that say they are DICOM: one that cannot be read is named in a warning
#: (other unreadable files in a series folder, a LICENSE.txt say, are passed over silently).
DICOM_SUFFIXES = (".dcm", ".dicom", ".ima")


def _dicom_headers(folder, series=None) -> tuple[list, list]:
    """(file, dataset without pixels) of one image series in ``folder``, in name order, and
    the warnings: several series in the folder read the one ``series`` names, else the one
    with the most files."""
    import pydicom

    groups, unreadable = {}, []
    for file in sorted(p for p in folder.iterdir() if p.is_file()):
        try:
            ds = pydicom.dcmread(file, stop_before_pixels=True)
            has_size = "Rows" in ds
        except Exception:   # noqa: BLE001 - pydicom parses lazily: any error, any tag
            if file.suffix.lower() in DICOM_SUFFIXES:
                unreadable.append(file.name)    # named as DICOM: a slice may be missing
            continue  # LICENSE.txt, metadata.csv ...
        if not has_size:
            if _is_image_file(file, ds):
                unreadable.append(file.name)    # a slice cut short before its size
            continue                            # a DICOMDIR, report or plan
        try:
            _geometry_tags(ds)
        except Exception:   # noqa: BLE001 - a damaged slice, whatever its name
            unreadable.append(file.name)
            continue
        groups.setdefault(str(ds.get("SeriesInstanceUID", "?")), []).append((file, ds))
    if not groups:
        if (folder / "DICOMDIR").is_file():
            raise _error(folder, "holds a DICOMDIR (an index of the series in its subfolders) "
                                 "and no images: pass the folder of one series")
        raise _error(folder, "no DICOM image files in the folder")
    if series is not None and str(series) not in groups:
        raise _error(folder, f"no series {series} in the folder; it holds "
                             f"{_series_list(groups)}")
    chosen = str(series) if series is not None else max(groups, key=lambda u: len(groups[u]))
    warnings = []
    if unreadable:
        shown = ", ".join(unreadable[:5]) + (", ..." if len(unreadable) > 5 else "")
        warnings.append(f"skipped {len(unreadable)} unreadable DICOM file(s) of the folder "
                        f"({shown}): if one was a slice of the series, the volume misses it")
    if len(groups) > 1 and series is None:
        others = {u: g for u, g in groups.items() if u != chosen}
        warnings.append(f"the folder holds {len(groups)} series: read {chosen} "
                        f"({len(groups[chosen])} files), not {_series_list(others)}; pick one "
                        "with --series UID")
    headers = groups[chosen]
    _check_image(headers[0][0], headers[0][1], pixels_read=False)
    return headers, warnings


def _is_image_file(file, ds) -> bool:
    """Whether a file without an image size was meant to be an image (named .dcm and not of
    a known non-image class or modality): then it is a damaged slice, not a DICOMDIR."""
    sop = ds.get("SOPClassUID")
    name = getattr(sop, "name", "") if sop is not None else ""
    known = any(key in name for key, _ in _NOT_IMAGES) or \
        str(ds.get("Modality", "")) in _NOT_IMAGE_MODALITIES or file.name.upper() == "DICOMDIR"
    return file.suffix.lower() in DICOM_SUFFIXES and not known


def _geometry_tags(ds) -> None:
    """Read (and so parse) every tag a series' geometry uses; raises on a damaged one."""
    int(ds.Rows), int(ds.Columns)
    for keyword, count in (("ImagePositionPatient", 3), ("ImageOrientationPatient", 6),
                           ("PixelSpacing", 2)):
        value = ds.get(keyword)
        if value is not None and not (len(value) == count and
                                      np.all(np.isfinite([float(v) for v in value]))):
            raise ValueError(f"{keyword} {value!r}")
    for keyword in ("InstanceNumber", "SliceThickness", "SpacingBetweenSlices",
                    "RescaleSlope", "RescaleIntercept"):
        if ds.get(keyword) not in (None, ""):
            float(ds.get(keyword))
    str(ds.get("SeriesInstanceUID", ""))


def _series_list(groups) -> str:
    def describe(uid, files):
        ds = files[0][1]
        what = " ".join(str(ds.get(k, "")) for k in ("Modality", "SeriesDescription")).strip()
        return f"{uid} ({len(files)} files{', ' + what if what else ''})"
    return ", ".join(describe(u, g) for u, g in groups.items())


def _required(path, value, what):
    if value is None:
        raise _error(path, f"no {what}")
    return [float(v) for v in value]


def _in_plane_geometry(ds, get) -> tuple[list, list, list]:
    """(ImageOrientationPatient, PixelSpacing, warnings) with the assumptions for missing
    tags: identity orientation; ImagerPixelSpacing, else 1 mm. ``get(keyword)`` reads a tag."""
    warnings = []
    iop = get("ImageOrientationPatient")
    if iop is None:
        iop = [1, 0, 0, 0, 1, 0]
        warnings.append("no ImageOrientationPatient: identity orientation assumed (rows along "
                        "+x, columns along +y)")
    spacing = get("PixelSpacing")
    if spacing is None:
        spacing = ds.get("ImagerPixelSpacing")
        warnings.append("no PixelSpacing: " + ("ImagerPixelSpacing used" if spacing is not None
                                               else "1 mm pixels assumed"))
        spacing = spacing if spacing is not None else [1.0, 1.0]
    return [float(v) for v in iop], [float(v) for v in spacing], warnings


def _slice_step(ds, get) -> tuple[float, str]:
    """The slice spacing a dataset gives (SpacingBetweenSlices, SliceThickness), else 1 mm."""
    for keyword in ("SpacingBetweenSlices", "SliceThickness"):
        value = get(keyword)
        if value not in (None, "") and float(value) > 0:
            return float(value), keyword
    return 1.0, "1 mm assumed"


def _dicom_series(path, headers, warnings) -> _Decoded:
    first_file, first = headers[0]
    iop, spacing, notes = _in_plane_geometry(first, first.get)
    warnings = warnings + notes
    for file, ds in headers:
        if not _same_grid(ds, first):
            raise _error(path, f"{file.name} differs from {first_file.name} in size, "
                               "orientation or pixel spacing")
    positions = [ds.get("ImagePositionPatient") for _, ds in headers]
    lacking = [i for i, p in enumerate(positions) if p is None]
    if lacking and len(lacking) <= MAX_UNPLACED_SHARE * len(headers) and \
            len(headers) - len(lacking) >= 2:
        names = ", ".join(headers[i][0].name for i in lacking[:5])
        warnings.append(f"skipped {len(lacking)} slice(s) without ImagePositionPatient "
                        f"({names}{', ...' if len(lacking) > 5 else ''}): the others' "
                        "positions place the volume")
        headers = [h for h, p in zip(headers, positions) if p is not None]
        positions = [p for p in positions if p is not None]
    elif lacking:
        step, source = _slice_step(first, first.get)
        order = sorted(range(len(headers)),
                       key=lambda i: (int(headers[i][1].get("InstanceNumber", 0) or 0), i))
        normal = np.cross(iop[:3], iop[3:])
        positions = [None] * len(headers)
        for k, i in enumerate(order):
            positions[i] = k * step * normal
        warnings.append(f"no ImagePositionPatient: slices stacked by InstanceNumber, {step:g} mm "
                        f"apart ({source})")
    positions = [[float(v) for v in p] for p in positions]
    order, affine, resample = _slice_geometry(path, iop, spacing, positions,
                                              [f.name for f, _ in headers], warnings)
    slices = []
    for index in order:
        ds = _dcmread(path, headers[index][0])
        pixels = _pixels(headers[index][0], ds)
        slope, intercept = float(ds.get("RescaleSlope", 1)), float(ds.get("RescaleIntercept", 0))
        slices.append(pixels.T.astype(np.float32) * slope + intercept)
    data = _resampled(np.stack(slices, axis=2), resample)
    return _dicom_decoded(first, data, affine, str(pixels.dtype), warnings)


def _same_grid(ds, first) -> bool:
    """Whether slice ``ds`` has the size, orientation and pixel spacing of slice ``first``."""
    def same(keyword, **tol):
        a, b = ds.get(keyword), first.get(keyword)
        return (a is None and b is None) or (a is not None and b is not None
                                             and np.allclose(a, b, **tol))
    return ((ds.Rows, ds.Columns) == (first.Rows, first.Columns)
            and same("ImageOrientationPatient", atol=1e-4) and same("PixelSpacing", rtol=1e-4))


def _dicom_multiframe(path, ds) -> _Decoded:
    frames = int(ds.NumberOfFrames)

    def shared(keyword, sequence):
        return _group_value(ds, 0, sequence, keyword)

    iop, spacing, warnings = _in_plane_geometry(ds, lambda k: shared(k, {
        "ImageOrientationPatient": "PlaneOrientationSequence"}.get(k, "PixelMeasuresSequence")))
    for sequence, keyword in (("PlaneOrientationSequence", "ImageOrientationPatient"),
                              ("PixelMeasuresSequence", "PixelSpacing")):
        reference = shared(keyword, sequence)
        for f in range(1, frames if reference is not None else 0):
            value = _group_value(ds, f, sequence, keyword, per_frame_only=True)
            if value is not None and not np.allclose(value, reference, atol=1e-4, rtol=1e-4):
                raise _error(path, f"frame {f + 1}'s {keyword} differs from frame 1's: the "
                                   "frames are no single stack (a localizer's planes?)")
    positions = [_group_value(ds, f, "PlanePositionSequence", "ImagePositionPatient",
                              per_frame_only=True) for f in range(frames)]
    if any(p is None for p in positions):
        offsets = ds.get("GridFrameOffsetVector")       # RT Dose: frame offsets along z
        if offsets is None or len(offsets) != frames:
            step, source = _slice_step(ds, lambda k: shared(k, "PixelMeasuresSequence"))
            offsets = [f * step for f in range(frames)]
            warnings.append(f"no per-frame positions: frames stacked in file order, {step:g} "
                            f"mm apart ({source})")
        origin = np.asarray(ds.get("ImagePositionPatient", [0.0, 0.0, 0.0]), np.float64)
        normal = np.cross(iop[:3], iop[3:])
        positions = [origin + float(o) * normal for o in offsets]
    order, affine, resample = _slice_geometry(path, iop, spacing, positions,
                                              [f"frame {f + 1}" for f in range(frames)],
                                              warnings)
    pixels = _pixels(path, ds)
    slices = []
    for f in order:
        slope = float(_group_value(ds, f, "PixelValueTransformationSequence", "RescaleSlope")
                      or 1.0)
        intercept = float(_group_value(ds, f, "PixelValueTransformationSequence",
                                       "RescaleIntercept") or 0.0)
        slices.append(pixels[f].T.astype(np.float32) * slope + intercept)
    data = _resampled(np.stack(slices, axis=2), resample)
    return _dicom_decoded(ds, data, affine, str(pixels.dtype), warnings)


def _group_value(ds, frame, sequence, keyword, per_frame_only=False):
    """``keyword`` from frame ``frame``'s functional group, else the shared one, else top level
    (unless ``per_frame_only``); None when absent."""
    places = [("PerFrameFunctionalGroupsSequence", frame)]
    if not per_frame_only:
        places.append(("SharedFunctionalGroupsSequence", 0))
    for groups, index in places:
        items = ds.get(groups)
        if items is not None and len(items) > index and sequence in items[index]:
            item = items[index][sequence][0]
            if keyword in item:
                return item[keyword].value
    return None if per_frame_only else ds.get(keyword)


#: Slice spacing deviating more than this fraction from the median is resampled; slice
#: offsets leaving the normal by more than this angle (degrees) are a gantry tilt.
SPACING_TOLERANCE = 0.05
TILT_DEGREES = 0.5
#: Slices nearer than this along the normal (mm) are at the same position: all but the first
#: are skipped.
SAME_POSITION_MM = 1e-3
#: The most slices (as a multiple of those read) resampling irregular spacing may make: more
#: means a gap no missing slice explains, a slice of another stack say.
MAX_RESAMPLE_GROWTH = 4


def _slice_geometry(path, iop, pixel_spacing, positions, names, warnings):
    """Slice order along the normal, the LPS affine, and the resampling irregular spacing needs.

    Parameters
    ----------
    iop : 6 floats
        ImageOrientationPatient: the direction of increasing column index (x), then of
        increasing row index (y).
    pixel_spacing : 2 floats
        PixelSpacing: row spacing (along y), then column spacing (along x).
    positions : list of 3-vectors
        ImagePositionPatient of each slice (centre of its first pixel).
    names : list of str
        How to name each slice in an error message.
    warnings : list, appended to (irregular spacing resampled, gantry tilt)

    Returns
    -------
    order : slice indices along the normal
    affine : (4, 4) voxel index -> LPS mm (a gantry tilt is kept as a sheared third column)
    resample : None, or (along (N,) slice offsets in order, uniform (M,) offsets) to
        interpolate the stacked slices onto
    """
    row, col = np.asarray(iop[:3]), np.asarray(iop[3:])
    points = np.asarray(positions, dtype=np.float64)
    normal = np.cross(row, col)
    along = points @ normal
    order = np.argsort(along, kind="stable")
    steps = np.diff(along[order])
    step = float(np.median(steps))
    if step < SAME_POSITION_MM:
        raise _error(path, f"slices share positions along the slice normal (median spacing "
                           f"{step:g} mm): duplicate slices or several stacks?")
    repeated = np.flatnonzero(steps < SAME_POSITION_MM) + 1
    if repeated.size:
        shown = ", ".join(f"{names[order[i]]} (as {names[order[i - 1]]})" for i in repeated[:3])
        warnings.append(f"skipped {repeated.size} slice(s) at the position of another: "
                        f"{shown}{', ...' if repeated.size > 3 else ''} (duplicate slices?)")
        order = np.delete(order, repeated)
        steps = np.diff(along[order])
        if order.size < 2:
            raise _error(path, "every slice is at the same position")
    resample = None
    off = np.flatnonzero(np.abs(steps - step) > SPACING_TOLERANCE * step)
    if off.size:
        i = int(off[0])
        span = float(along[order[-1]] - along[order[0]])
        count = int(round(span / step)) + 1
        if count > MAX_RESAMPLE_GROWTH * order.size:
            g = int(np.argmax(steps))
            raise _error(path, f"a gap of {steps[g]:g} mm between {names[order[g]]} and "
                               f"{names[order[g + 1]]}, against {step:g} mm between most "
                               f"slices: filling it would make {count} slices of "
                               f"{order.size}. A slice of another stack? Remove it, or pick "
                               "the series with --series")
        uniform = along[order[0]] + np.arange(count) * (span / (count - 1))
        resample = (along[order], uniform)
        warnings.append(
            f"irregular slice spacing ({steps.min():g} to {steps.max():g} mm; first at "
            f"{names[order[i]]} and {names[order[i + 1]]}, {steps[i]:g} mm apart): resampled "
            f"to {count} slices {span / (count - 1):g} mm apart by linear interpolation "
            "(missing or duplicate slices?)")
        step = span / (count - 1)
    affine = np.eye(4)
    affine[:3, 0] = row * pixel_spacing[1]
    affine[:3, 1] = col * pixel_spacing[0]
    affine[:3, 3] = points[order[0]]
    drift = (points[order[-1]] - points[order[0]]) / float(along[order[-1]] - along[order[0]])
    affine[:3, 2] = drift * step
    tilt = float(np.degrees(np.arccos(np.clip(drift @ normal / np.linalg.norm(drift), -1, 1))))
    if tilt > TILT_DEGREES:
        warnings.append(f"gantry tilt of {tilt:.1f} degrees: the slices stay where they are, "
                        "sheared along the slice offsets (no resampling)")
    return order, affine, resample


def _resampled(data: np.ndarray, resample) -> np.ndarray:
    """``data`` (X, Y, N) interpolated along z from offsets ``resample[0]`` to
    ``resample[1]`` (linear), or ``data`` itself."""
    if resample is None:
        return data
    along, uniform = resample
    k = np.clip(np.searchsorted(along, uniform, side="right") - 1, 0, len(along) - 2)
    w = ((uniform - along[k]) / (along[k + 1] - along[k])).astype(np.float32)
    return data[:, :, k] * (1 - w) + data[:, :, k + 1] * w


def _pixels(path, ds) -> np.ndarray:
    """The pixel data, decoded by pydicom (compressed syntaxes through the pylibjpeg plugins
    bundled with the extension); a one-line VolumeError that names the syntax and the
    decoders' reasons when it cannot be."""
    try:
        return ds.pixel_array
    except (NotImplementedError, RuntimeError, ValueError, AttributeError, TypeError,
            KeyError) as exc:
        uid = getattr(ds.get("file_meta", {}), "TransferSyntaxUID", None)
        syntax = f"{uid.name}, {uid}" if uid else "no transfer syntax"
        reasons = _decoder_reasons(exc)
        what = "the pixel data is truncated" if "expected" in reasons and "bytes" in reasons \
            else "cannot decode the DICOM pixel data"
        raise _error(path, f"{what} ({syntax}): {reasons}") from None


def _decoder_reasons(exc) -> str:
    """pydicom's "all plugins failed" message as one line: each plugin's reason."""
    lines = [" ".join(line.split()) for line in str(exc).splitlines() if line.strip()]
    if len(lines) > 1 and lines[0].rstrip().endswith(":"):
        lines = lines[1:]
    return "; ".join(lines) or type(exc).__name__


def _dicom_decoded(ds, data, affine, dtype, warnings) -> _Decoded:
    modality = str(ds.get("Modality", "")) or None
    return _Decoded(data, affine, dtype, modality=modality,
                    units="HU" if modality == "CT" else "intensity", warnings=warnings,
                    extra={"series_instance_uid": str(ds.get("SeriesInstanceUID", ""))})


# --- common ------------------------------------------------------------------------------------


def _volume_shape(path, shape) -> tuple[int, int, int]:
    """``shape`` without trailing singleton axes past the third; refuse anything not 3-D."""
    shape = tuple(int(s) for s in shape)
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    if len(shape) != 3 or min(shape) < 2:
        raise _error(path, f"shape {_dims(shape)} is not a 3-D volume (needs 3 axes of at "
                           "least 2 voxels)")
    return shape


def _mask_non_finite(path, data) -> list:
    """Set NaN/Inf voxels to the minimum finite value, in place; the warning that says so."""
    bad = ~np.isfinite(data)
    count = int(bad.sum())
    if count == 0:
        return []
    if count == data.size:
        raise _error(path, f"all {count} voxels are NaN or Inf")
    fill = float(data[~bad].min())
    data[bad] = fill
    return [f"masked {count} NaN/Inf voxels of {data.size} (set to the minimum finite value "
            f"{fill:g})"]


def _finish(path, kind, decoded: _Decoded) -> Volume:
    """Checks common to all formats, float32 conversion and the `Volume`."""
    if np.iscomplexobj(decoded.data):
        raise _error(path, "complex voxels are not supported")
    data = np.array(decoded.data.reshape(_volume_shape(path, decoded.data.shape)),
                    dtype=np.float32, order="C")
    warnings = list(decoded.warnings) + _mask_non_finite(path, data)
    low, high = float(data.min()), float(data.max())
    if low == high:
        raise _error(path, f"constant volume: every voxel is {low:g}")
    affine = np.asarray(decoded.affine, dtype=np.float64)
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    if (not np.all(np.isfinite(affine)) or np.any(spacing == 0)
            or abs(np.linalg.det(affine[:3, :3])) < 1e-6 * np.prod(spacing)):
        raise _error(path, f"degenerate voxel-to-world matrix {affine[:3, :3].tolist()}")
    metadata = {"dtype": decoded.dtype, "format": kind, "warnings": warnings, **decoded.extra}
    return Volume(data, spacing, affine, modality=decoded.modality, units=decoded.units,
                  source=str(path), metadata=metadata)


_READERS = {"npy": _read_npy, "nifti": _read_nifti, "nrrd": _read_nrrd,
            "metaimage": _read_metaimage, "tiff": _read_tiff}
