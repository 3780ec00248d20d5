"""Compressed DICOM (issue 13): every transfer syntax in clinical use reads as a series.

Each series is built here from pydicom's shipped MR_small.dcm (64 x 64, signed 16-bit) or a
shipped compressed twin of it, three slices 1.5 mm apart, and read with ``read_volume``:
lossless syntaxes give exactly the uncompressed series' voxels, lossy ones stay within the
syntax's tolerance. Syntaxes with no shipped file are encoded here: JPEG Lossless (our own
encoder, ``jpeg_lossless.py``), JPEG-LS near-lossless (pydicom with pyjpegls), JPEG 2000 lossy
(pydicom with openjpeg), JPEG baseline (Pillow), Deflate (pydicom).
"""

import copy
import io

import numpy as np
import pydicom
import pytest
from pydicom.data import get_testdata_file
from pydicom.encaps import encapsulate
from pydicom.uid import (DeflatedExplicitVRLittleEndian, ExplicitVRLittleEndian, JPEG2000,
                         JPEGBaseline8Bit, JPEGExtended12Bit, JPEGLosslessSV1, JPEGLossless,
                         JPEGLSNearLossless, generate_uid)

from jpeg_lossless import encode as encode_lossless
from pvrt.addon.readers import VolumeError, read_volume

SLICES = 3


def _source():
    return pydicom.dcmread(get_testdata_file("MR_small.dcm"))


def _series(folder, datasets, syntax=None):
    """Write ``datasets`` as one series in ``folder`` (positions along z); returns folder."""
    folder.mkdir()
    uid = generate_uid()
    for i, ds in enumerate(datasets):
        ds = copy.deepcopy(ds)
        ds.SeriesInstanceUID = uid
        ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
        ds.InstanceNumber = i + 1
        ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
        ds.ImagePositionPatient = [0.0, 0.0, 1.5 * i]
        if syntax is not None:
            ds.file_meta.TransferSyntaxUID = syntax
        ds.save_as(folder / f"im{i}.dcm", enforce_file_format=True)
    return folder


def _encapsulated(frame: bytes, syntax, **attributes):
    """MR_small with ``frame`` as its encapsulated pixel data in transfer syntax ``syntax``."""
    ds = _source()
    ds.file_meta.TransferSyntaxUID = syntax
    ds.PixelData = encapsulate([frame])
    ds["PixelData"].VR = "OB"
    ds["PixelData"].is_undefined_length = True
    for key, value in attributes.items():
        setattr(ds, key, value)
    return ds


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uncompressed series and its volume."""
    folder = _series(tmp_path_factory.mktemp("ref") / "ref", [_source()] * SLICES)
    return read_volume(folder)


def _check(vol, reference, max_error=0.0, min_psnr=None):
    assert vol.shape == reference.shape == (64, 64, SLICES)
    np.testing.assert_allclose(vol.affine, reference.affine)
    err = np.abs(vol.data.astype(np.float64) - reference.data)
    assert err.max() <= max_error, err.max()
    if min_psnr is not None:
        span = float(np.ptp(reference.data))
        psnr = 20 * np.log10(span / max(float(np.sqrt((err ** 2).mean())), 1e-12))
        assert psnr >= min_psnr, psnr
    return err


@pytest.mark.parametrize("name", ["MR_small_RLE.dcm", "MR_small_jpeg_ls_lossless.dcm",
                                  "MR_small_jp2klossless.dcm"])
def test_shipped_lossless_twins_read_to_the_uncompressed_voxels(tmp_path, reference, name):
    ds = pydicom.dcmread(get_testdata_file(name))
    assert ds.file_meta.TransferSyntaxUID.is_compressed
    _check(read_volume(_series(tmp_path / "s", [ds] * SLICES)), reference)


@pytest.mark.parametrize("syntax, predictor", [(JPEGLosslessSV1, 1), (JPEGLossless, 1),
                                               (JPEGLossless, 4), (JPEGLossless, 7)],
                         ids=["SV1", "process14-p1", "process14-p4", "process14-p7"])
def test_jpeg_lossless_reads_to_the_uncompressed_voxels(tmp_path, reference, syntax, predictor):
    stored = _source().pixel_array.view(np.uint16)   # two's complement bits, as stored
    ds = _encapsulated(encode_lossless(stored, predictor), syntax)
    _check(read_volume(_series(tmp_path / "s", [ds] * SLICES)), reference)


def test_deflated_reads_to_the_uncompressed_voxels(tmp_path, reference):
    folder = _series(tmp_path / "s", [_source()] * SLICES, syntax=DeflatedExplicitVRLittleEndian)
    with open(folder / "im0.dcm", "rb") as f:
        assert pydicom.dcmread(f).file_meta.TransferSyntaxUID == DeflatedExplicitVRLittleEndian
    _check(read_volume(folder), reference)


def test_jpeg_ls_near_lossless_stays_within_its_bound(tmp_path, reference):
    ds = _source()
    ds.compress(JPEGLSNearLossless, jls_error=3)
    err = _check(read_volume(_series(tmp_path / "s", [ds] * SLICES)), reference, max_error=3)
    assert err.max() > 0                                # really lossy


def test_jpeg_2000_lossy_stays_within_its_target(tmp_path, reference):
    ds = _source()
    ds.compress(JPEG2000, j2k_psnr=[90])     # dB of the 16-bit range
    err = _check(read_volume(_series(tmp_path / "s", [ds] * SLICES)), reference,
                 max_error=np.inf, min_psnr=40)
    assert err.max() > 0


def test_jpeg_baseline_8_bit_stays_within_its_quality(tmp_path):
    from PIL import Image

    grey = _source().pixel_array.astype(np.float64)
    grey = np.round(255 * (grey - grey.min()) / np.ptp(grey)).astype(np.uint8)
    plain = _source()
    plain.BitsAllocated = plain.BitsStored = 8
    plain.HighBit = 7
    plain.PixelRepresentation = 0
    plain.PixelData = grey.tobytes()
    reference = read_volume(_series(tmp_path / "ref", [plain] * SLICES))
    buf = io.BytesIO()
    Image.fromarray(grey).save(buf, format="JPEG", quality=95)
    ds = _encapsulated(buf.getvalue(), JPEGBaseline8Bit, BitsAllocated=8, BitsStored=8,
                       HighBit=7, PixelRepresentation=0)
    err = _check(read_volume(_series(tmp_path / "s", [ds] * SLICES)), reference,
                 max_error=24, min_psnr=38)
    assert err.max() > 0


def test_jpeg_extended_12_bit_reads():
    """pydicom ships a 12-bit JPEG Extended file (no uncompressed twin): it decodes to 12-bit
    values with the smooth structure of an image (a wrong bit depth or byte order would not)."""
    ds = pydicom.dcmread(get_testdata_file("JPGExtended.dcm"))
    assert ds.file_meta.TransferSyntaxUID == JPEGExtended12Bit and ds.BitsStored == 12
    from pvrt.addon.readers import _pixels

    pixels = _pixels(get_testdata_file("JPGExtended.dcm"), ds).astype(np.float64)
    assert pixels.shape == (1024, 256) and 0 <= pixels.min() and pixels.max() < 4096
    assert np.ptp(pixels) > 100
    shuffled = np.random.default_rng(0).permutation(pixels.ravel()).reshape(pixels.shape)
    step = np.abs(np.diff(pixels, axis=1)).mean()        # measured 1.2 (shuffled: 19.6)
    assert step < 0.2 * np.abs(np.diff(shuffled, axis=1)).mean()


def test_damaged_jpeg_is_refused_in_one_line(tmp_path):
    """pydicom's JPEG-lossy.dcm has a misplaced marker in its JPEG stream (GDCM reads past it,
    libjpeg does not): one line that says so, no traceback."""
    src = pydicom.dcmread(get_testdata_file("JPEG-lossy.dcm"))
    src.ImagePositionPatient = [0.0, 0.0, 0.0]
    src.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
    src.PixelSpacing = src.get("PixelSpacing", [1.0, 1.0])
    folder = _series(tmp_path / "s", [src] * 2)
    with pytest.raises(VolumeError) as info:
        read_volume(folder)
    message = str(info.value)
    assert "\n" not in message and "JPEG Extended" in message and "misplaced marker" in message
