"""Volume readers: real files from ../shared/data, generated files in tmp_path, bad input."""

import gzip
import json
import struct
import zlib

import nibabel as nib
import nrrd
import numpy as np
import pytest
import tifffile
from pydicom.dataset import Dataset, FileDataset, FileMetaDataset
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

from pvrt.addon.readers import VolumeError, read_volume, volume_info

DICOM_FOLDER = "cptac_sar_forearm_mr_scout_dicom"


def _refuses(path, *fragments, **kwargs):
    """read_volume(path) raises a one-line VolumeError naming the file and every fragment,
    and leaves the folder as it was."""
    folder = path.parent
    before = sorted(folder.rglob("*"))
    with pytest.raises(VolumeError) as info:
        read_volume(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path.name}: ")
    for fragment in fragments:
        assert fragment in message
    assert sorted(folder.rglob("*")) == before
    return message


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def _random(rng, shape, dtype=np.int16, high=1000):
    return rng.integers(0, high, size=shape).astype(dtype)


def _item(**attributes):
    item = Dataset()
    for keyword, value in attributes.items():
        setattr(item, keyword, value)
    return item


def _dicom(path, pixels, series, modality="CT", **attributes):
    """Write one DICOM file (Explicit VR Little Endian); ``pixels`` is (rows, cols) or
    (frames, rows, cols)."""
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.SeriesInstanceUID = series
    ds.Modality = modality
    for keyword, value in attributes.items():
        setattr(ds, keyword, value)
    ds.set_pixel_data(pixels, "MONOCHROME2", 8 * pixels.itemsize, generate_instance_uid=False)
    ds.save_as(path, enforce_file_format=True)


def _ct_series(rng, folder, zs, series="1.2.3.4"):
    """CT slices at z positions ``zs`` (rescale 2 x - 1024), written in reverse order;
    returns {z: stored pixels}."""
    folder.mkdir(exist_ok=True)
    slices = {}
    for n, z in enumerate(reversed(zs)):
        slices[z] = _random(rng, (5, 4))
        _dicom(folder / f"s{n}.dcm", slices[z], series, ImagePositionPatient=[-3.0, 4.0, z],
               ImageOrientationPatient=[1, 0, 0, 0, 1, 0], PixelSpacing=[0.5, 0.7],
               RescaleSlope=2.0, RescaleIntercept=-1024.0)
    return slices


def _nifti_bytes(data, affine=np.eye(4)):
    return nib.Nifti1Image(data, affine).to_bytes()


# --- real files --------------------------------------------------------------------------------


def test_neghip_raw_shape_and_dtype_from_name(shared_data):
    vol = read_volume(shared_data / "neghip_64x64x64_uint8.raw")
    assert vol.shape == (64, 64, 64)
    assert vol.metadata["dtype"] == "uint8" and vol.metadata["format"] == "raw"
    assert vol.value_range == (0.0, 255.0)
    raw = np.fromfile(shared_data / "neghip_64x64x64_uint8.raw", np.uint8).reshape(64, 64, 64)
    assert np.array_equal(vol.data, raw.transpose(2, 1, 0))
    assert np.allclose(vol.affine, np.eye(4))


def test_headsq_raw_with_explicit_spacing_is_anisotropic(shared_data):
    vol = read_volume(shared_data / "headsq_64x64x93_uint16.raw", spacing=(3.2, 3.2, 1.5))
    assert vol.shape == (64, 64, 93)
    assert np.allclose(vol.spacing, (3.2, 3.2, 1.5))
    extent = np.ptp(vol.corners_mm(), axis=0)
    assert np.allclose(extent, (63 * 3.2, 63 * 3.2, 92 * 1.5))
    assert vol.value_range == (0.0, 3926.0)


def test_head_mr_metaimage(shared_data):
    vol = read_volume(shared_data / "HeadMRVolume.mhd")
    assert vol.shape == (48, 62, 42)
    assert np.allclose(vol.spacing, 4.0)
    assert vol.metadata["dtype"] == "uint8" and vol.metadata["format"] == "metaimage"
    raw = np.fromfile(shared_data / "HeadMRVolume.raw", np.uint8).reshape(42, 62, 48)
    assert np.array_equal(vol.data, raw.transpose(2, 1, 0))


def test_avg152_nifti_gz_is_ras_flipped_to_lps(shared_data):
    path = shared_data / "avg152T1_RL_nifti.nii.gz"
    vol = read_volume(path)
    assert vol.shape == (91, 109, 91)
    assert np.allclose(vol.spacing, 2.0)
    assert np.allclose(vol.affine, np.diag([-1, -1, 1, 1]) @ nib.load(path).affine)
    assert vol.value_range == (0.0, 255.0)


def test_big_endian_nifti_values_match_nibabel(shared_data):
    path = shared_data / "nibabel_anatomical.nii"
    vol = read_volume(path)
    assert vol.shape == (33, 41, 25)
    assert vol.metadata["dtype"] == ">i2"
    assert np.array_equal(vol.data, nib.load(path).get_fdata())
    assert vol.value_range == (-610.0, 30393.0)


def test_dicom_folder_sorted_by_position(shared_data):
    import pydicom

    folder = shared_data / DICOM_FOLDER
    vol = read_volume(folder)
    assert vol.shape == (512, 512, 3)
    assert vol.modality == "MR" and vol.units == "intensity"
    assert np.allclose(vol.spacing, (0.9765625, 0.9765625, 12.0))
    assert np.allclose(vol.affine[:3, 3], (-250, -250, -12))  # lowest slice first
    assert np.allclose(vol.affine[:3, 2], (0, 0, 12))
    lowest = pydicom.dcmread(folder / "1-3.dcm").pixel_array
    assert np.array_equal(vol.data[:, :, 0], lowest.T)


# --- generated files ---------------------------------------------------------------------------


def test_nrrd_ras_space_is_flipped_to_lps(tmp_path, rng):
    data = _random(rng, (4, 5, 6), np.uint8, 255)
    path = tmp_path / "v.nrrd"
    nrrd.write(str(path), data, {"space": "right-anterior-superior",
                                 "space directions": np.diag([1.5, 2.0, 2.5]),
                                 "space origin": np.array([10.0, 20.0, 30.0])})
    vol = read_volume(path)
    assert np.array_equal(vol.data, data)
    assert np.allclose(vol.affine[:3, :3], np.diag([-1.5, -2.0, 2.5]))
    assert np.allclose(vol.affine[:3, 3], (-10, -20, 30))
    assert vol.metadata["warnings"] == []


def test_nrrd_without_space_is_axis_aligned(tmp_path, rng):
    data = _random(rng, (4, 5, 6), np.float32)
    path = tmp_path / "v.nrrd"
    nrrd.write(str(path), data, {"spacings": [0.5, 1.0, 3.0], "encoding": "gzip"})
    vol = read_volume(path)
    assert np.array_equal(vol.data, data)
    assert np.allclose(vol.affine, np.diag([0.5, 1.0, 3.0, 1.0]))


def _mha(path, fields, payload):
    path.write_bytes("".join(f"{k} = {v}\n" for k, v in fields.items()).encode() + payload)


def test_mha_local_big_endian_with_transform(tmp_path, rng):
    data = _random(rng, (4, 3, 5)) - 500
    path = tmp_path / "v.mha"
    _mha(path, {"ObjectType": "Image", "NDims": 3, "DimSize": "4 3 5",
                "ElementType": "MET_SHORT", "ElementSpacing": "0.5 1 2",
                "ElementByteOrderMSB": "True", "TransformMatrix": "0 1 0 1 0 0 0 0 1",
                "Offset": "1 2 3", "ElementDataFile": "LOCAL"},
         data.transpose(2, 1, 0).astype(">i2").tobytes())
    vol = read_volume(path)
    assert np.array_equal(vol.data, data)
    assert vol.metadata["dtype"] == ">i2"
    assert np.allclose(vol.affine[:3, :3], [[0, 1, 0], [0.5, 0, 0], [0, 0, 2]])
    assert np.allclose(vol.affine[:3, 3], (1, 2, 3))


def test_mha_zlib_compressed(tmp_path, rng):
    data = _random(rng, (4, 3, 5), np.float32)
    payload = zlib.compress(data.transpose(2, 1, 0).tobytes())
    path = tmp_path / "v.mha"
    _mha(path, {"NDims": 3, "DimSize": "4 3 5", "ElementType": "MET_FLOAT",
                "CompressedData": "True", "CompressedDataSize": len(payload),
                "ElementDataFile": "LOCAL"}, payload)
    assert np.array_equal(read_volume(path).data, data)


def test_multiframe_dicom_frames_sorted_by_per_frame_position(tmp_path, rng):
    frames = _random(rng, (3, 5, 4), np.uint16)
    zs = [10.0, 0.0, 5.0]
    path = tmp_path / "mf.dcm"
    _dicom(path, frames, "1.2.3.5", modality="MR",
           SharedFunctionalGroupsSequence=[_item(
               PlaneOrientationSequence=[_item(ImageOrientationPatient=[1, 0, 0, 0, 1, 0])],
               PixelMeasuresSequence=[_item(PixelSpacing=[0.8, 0.6])])],
           PerFrameFunctionalGroupsSequence=[
               _item(PlanePositionSequence=[_item(ImagePositionPatient=[0.0, 0.0, z])])
               for z in zs])
    vol = read_volume(path)
    assert vol.shape == (4, 5, 3)
    for k, frame in enumerate([1, 2, 0]):
        assert np.array_equal(vol.data[:, :, k], frames[frame].T)
    assert np.allclose(vol.spacing, (0.6, 0.8, 5.0))
    assert vol.modality == "MR"


def test_ct_series_rescaled_to_hounsfield(tmp_path, rng):
    zs = [0.0, 2.5, 5.0, 7.5]
    slices = _ct_series(rng, tmp_path / "ct", zs)
    vol = read_volume(tmp_path / "ct")
    assert vol.shape == (4, 5, 4)
    assert vol.modality == "CT" and vol.units == "HU"
    for k, z in enumerate(zs):
        assert np.array_equal(vol.data[:, :, k], slices[z].T * 2.0 - 1024.0)
    assert np.allclose(vol.spacing, (0.7, 0.5, 2.5))
    assert np.allclose(vol.affine[:3, 3], (-3, 4, 0))


def test_tiff_stack_pages_are_z(tmp_path, rng):
    stack = _random(rng, (5, 4, 6), np.uint16)  # (Z, Y, X)
    path = tmp_path / "v.tif"
    tifffile.imwrite(path, stack, photometric="minisblack")
    vol = read_volume(path, spacing=(1, 1, 2))
    assert np.array_equal(vol.data, stack.transpose(2, 1, 0))
    assert np.allclose(vol.affine, np.diag([1, 1, 2, 1]))


def test_npy_is_already_xyz(tmp_path, rng):
    data = rng.normal(size=(3, 4, 5))
    np.save(tmp_path / "v.npy", data)
    vol = read_volume(tmp_path / "v.npy", spacing=(0.5, 0.5, 2))
    assert np.allclose(vol.data, data.astype(np.float32))
    assert vol.metadata["dtype"] == "float64"
    assert np.allclose(vol.affine, np.diag([0.5, 0.5, 2, 1]))


def test_big_endian_raw_with_explicit_shape_overriding_the_name(tmp_path, rng):
    data = _random(rng, (3, 4, 5), np.uint16)
    path = tmp_path / "misleading_2x2x2_uint8.raw"
    path.write_bytes(data.transpose(2, 1, 0).astype(">u2").tobytes())
    vol = read_volume(path, shape=(3, 4, 5), dtype="uint16", endian="big", spacing=(1, 2, 3))
    assert np.array_equal(vol.data, data)
    assert vol.metadata["dtype"] == ">u2"
    assert np.allclose(vol.spacing, (1, 2, 3))


@pytest.mark.parametrize("flipped", [False, True], ids=["ras", "flipped-first-column"])
def test_nifti_patient_right_lands_at_negative_lps_x(tmp_path, flipped):
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = (-9, -7, -5)
    right = 8  # RAS x = -9 + 2 * 8 = +7: the patient's right
    if flipped:
        affine[0, 0], affine[0, 3], right = -2.0, 9.0, 1  # RAS x = 9 - 2 = +7
    data = np.zeros((10, 8, 6), np.int16)
    data[right, 4, 3] = 100
    path = tmp_path / "marker.nii"
    nib.save(nib.Nifti1Image(data, affine), path)
    vol = read_volume(path)
    marker = [*np.argwhere(vol.data == 100)[0], 1]
    assert (vol.affine @ marker)[0] == pytest.approx(-7)
    assert (vol.affine @ marker)[0] < vol.centre_mm[0]
    assert (vol.world_matrix() @ marker)[0] < 0


def test_volume_info_is_json(tmp_path, rng):
    np.save(tmp_path / "v.npy", _random(rng, (3, 4, 5), np.uint8, 200))
    info = volume_info(read_volume(tmp_path / "v.npy"))
    assert json.loads(json.dumps(info)) == info
    assert info["shape"] == [3, 4, 5] and info["dtype"] == "uint8"
    assert info["format"] == "npy" and info["modality"] is None and info["warnings"] == []
    assert np.allclose(info["affine"], np.eye(4))


# --- bad input ---------------------------------------------------------------------------------


def test_refuses_missing_file(tmp_path):
    _refuses(tmp_path / "absent.nii", "does not exist")


def test_refuses_unknown_extension(tmp_path):
    (tmp_path / "v.xyz").write_bytes(b"\0" * 8)
    _refuses(tmp_path / "v.xyz", "unsupported file type")


def test_refuses_raw_with_wrong_size(tmp_path):
    path = tmp_path / "neghip_64x64x64_uint8.raw"
    path.write_bytes(b"\1" * 262143)
    _refuses(path, "file has 262143 bytes but shape 64x64x64 uint8 needs 262144")


def test_refuses_forged_raw_without_allocating(tmp_path):
    path = tmp_path / "forged_60000x60000x60000_float32.raw"
    path.write_bytes(b"\0" * 16)
    _refuses(path, "file has 16 bytes", "needs 864000000000000")


def _forged_nifti(rng):
    """A small NIfTI whose header dims are patched to 30000^3 float32 (108 TB)."""
    raw = bytearray(_nifti_bytes(_random(rng, (4, 4, 4), np.float32)))
    raw[42:48] = struct.pack("<3h", 30000, 30000, 30000)
    return bytes(raw)


def test_refuses_forged_nifti_without_allocating(tmp_path, rng):
    path = tmp_path / "forged.nii"
    path.write_bytes(_forged_nifti(rng))
    _refuses(path, "header declares 30000x30000x30000 float32", "holds only")


def test_refuses_forged_nifti_gz_without_allocating(tmp_path, rng):
    path = tmp_path / "forged.nii.gz"
    path.write_bytes(gzip.compress(_forged_nifti(rng)))
    _refuses(path, "header declares 30000x30000x30000 float32", "holds only")


def test_refuses_forged_nrrd_without_allocating(tmp_path):
    path = tmp_path / "forged.nrrd"
    path.write_bytes(b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 60000 60000 60000\n"
                     b"encoding: raw\n\n" + b"\0" * 10)
    _refuses(path, "header declares 60000x60000x60000 uint8 = 216000000000000 bytes",
             "holds only 10")


def test_refuses_forged_metaimage_without_allocating(tmp_path):
    path = tmp_path / "forged.mha"
    _mha(path, {"NDims": 3, "DimSize": "60000 60000 60000", "ElementType": "MET_UCHAR",
                "ElementDataFile": "LOCAL"}, b"\0" * 10)
    _refuses(path, "DimSize 60000x60000x60000 MET_UCHAR = 216000000000000 bytes",
             "holds only 10")


def test_nan_and_inf_voxels_are_masked_with_a_warning(tmp_path, rng):
    data = rng.normal(size=(4, 4, 4)).astype(np.float32)
    data[0, 0, :3] = np.nan
    data[1, 2, 3] = np.inf
    np.save(tmp_path / "v.npy", data)
    vol = read_volume(tmp_path / "v.npy")
    finite_min = np.nanmin(np.where(np.isinf(data), np.nan, data))
    assert np.all(np.isfinite(vol.data))
    assert np.all(vol.data[0, 0, :3] == finite_min) and vol.data[1, 2, 3] == finite_min
    [warning] = vol.metadata["warnings"]
    assert "masked 4 NaN/Inf voxels of 64" in warning


def test_refuses_all_nan_volume(tmp_path):
    np.save(tmp_path / "v.npy", np.full((3, 3, 3), np.nan, np.float32))
    _refuses(tmp_path / "v.npy", "all 27 voxels are NaN or Inf")


def test_refuses_constant_volume(tmp_path):
    np.save(tmp_path / "v.npy", np.full((3, 3, 3), 7, np.uint8))
    _refuses(tmp_path / "v.npy", "constant volume: every voxel is 7")


def test_refuses_one_voxel_volume(tmp_path):
    (tmp_path / "v.nii").write_bytes(_nifti_bytes(np.ones((1, 1, 1), np.float32)))
    _refuses(tmp_path / "v.nii", "shape 1x1x1 is not a 3-D volume")


def test_refuses_two_dimensional_image(tmp_path, rng):
    np.save(tmp_path / "v.npy", _random(rng, (8, 8)))
    _refuses(tmp_path / "v.npy", "shape 8x8 is not a 3-D volume")


def test_dicom_folder_with_two_series_reads_the_larger_and_names_the_other(tmp_path, rng):
    slices = _ct_series(rng, tmp_path / "ct", [0.0, 2.5], series="1.2.3.4")
    _dicom(tmp_path / "ct" / "other.dcm", _random(rng, (5, 4)), "1.2.3.99",
           ImagePositionPatient=[0, 0, 5.0], ImageOrientationPatient=[1, 0, 0, 0, 1, 0],
           PixelSpacing=[0.5, 0.7], SeriesDescription="scout")
    vol = read_volume(tmp_path / "ct")
    assert np.array_equal(vol.data[:, :, 1], slices[2.5].T * 2.0 - 1024.0)
    (warning,) = vol.metadata["warnings"]
    assert "holds 2 series: read 1.2.3.4 (2 files)" in warning
    assert "1.2.3.99 (1 files, CT scout)" in warning and "--series UID" in warning
    _refuses(tmp_path / "ct", "only one 2-D DICOM image", series="1.2.3.99")
    _refuses(tmp_path / "ct", "no series 9.9", "1.2.3.4 (2 files", series="9.9")


def test_dicom_series_with_a_missing_slice_is_resampled_with_a_warning(tmp_path, rng):
    slices = _ct_series(rng, tmp_path / "ct", [0.0, 2.5, 7.5, 10.0])
    vol = read_volume(tmp_path / "ct")
    assert vol.shape == (4, 5, 5) and np.allclose(vol.spacing, (0.7, 0.5, 2.5))
    hu = {z: a.T * 2.0 - 1024.0 for z, a in slices.items()}
    np.testing.assert_allclose(vol.data[:, :, 1], hu[2.5])
    np.testing.assert_allclose(vol.data[:, :, 2], 0.5 * (hu[2.5] + hu[7.5]), rtol=1e-6)
    np.testing.assert_allclose(vol.data[:, :, 4], hu[10.0])
    (warning,) = vol.metadata["warnings"]
    assert "irregular slice spacing (2.5 to 5 mm" in warning and "resampled to 5 slices" in warning


def test_dicom_series_with_an_unreadable_dcm_file_names_it_in_a_warning(tmp_path, rng):
    _ct_series(rng, tmp_path / "ct", [0.0, 2.5])
    (tmp_path / "ct" / "slice-5.0.dcm").write_bytes(b"not a DICOM file at all")
    (tmp_path / "ct" / "LICENSE.txt").write_text("not DICOM, and not named so")
    vol = read_volume(tmp_path / "ct")
    assert vol.shape == (4, 5, 2)
    (warning,) = vol.metadata["warnings"]
    assert "skipped 1 unreadable DICOM file(s) of the folder (slice-5.0.dcm)" in warning


def test_dicom_without_geometry_loads_with_each_assumption_named(tmp_path, rng):
    frames = _random(rng, (3, 5, 4), np.uint16)
    _dicom(tmp_path / "mf.dcm", frames, "1.2.3.6", modality="MR", SliceThickness=2.0)
    vol = read_volume(tmp_path / "mf.dcm")
    assert np.allclose(vol.affine, np.diag([1.0, 1.0, 2.0, 1.0]))
    assert np.array_equal(vol.data[:, :, 2], frames[2].T)
    text = " | ".join(vol.metadata["warnings"])
    assert "identity orientation assumed" in text and "1 mm pixels assumed" in text
    assert "2 mm apart (SliceThickness)" in text
    folder = tmp_path / "series"
    folder.mkdir()
    for n in (2, 0, 1):       # no positions: InstanceNumber orders the slices
        _dicom(folder / f"s{n}.dcm", frames[n], "1.2.3.7", InstanceNumber=n + 1,
               PixelSpacing=[0.5, 0.5])
    vol = read_volume(folder)
    assert [np.array_equal(vol.data[:, :, k], frames[k].T) for k in range(3)] == [True] * 3
    assert any("stacked by InstanceNumber, 1 mm apart (1 mm assumed)" in w
               for w in vol.metadata["warnings"])


def test_gantry_tilt_keeps_the_slices_where_they_are_with_a_warning(tmp_path, rng):
    folder = tmp_path / "tilt"
    folder.mkdir()
    shift = np.tan(np.radians(12.0)) * 2.0
    for k in range(4):
        _dicom(folder / f"s{k}.dcm", _random(rng, (5, 4)), "1.2.3.8",
               ImagePositionPatient=[0.0, k * shift, 2.0 * k],
               ImageOrientationPatient=[1, 0, 0, 0, 1, 0], PixelSpacing=[1.0, 1.0])
    vol = read_volume(folder)
    np.testing.assert_allclose(vol.affine[:3, 2], [0.0, shift, 2.0])
    assert any("gantry tilt of 12.0 degrees" in w for w in vol.metadata["warnings"])


def test_a_far_off_slice_is_refused_before_the_gap_is_filled(tmp_path, rng):
    _ct_series(rng, tmp_path / "ct", [0.0, 0.5, 1.0, 1.5, 2.0, 5000.0])
    message = _refuses(tmp_path / "ct", "a gap of 4998 mm between s1.dcm and s0.dcm",
                       "would make 10001 slices of 6", "another stack")
    assert "--series" in message


def test_a_duplicate_slice_is_skipped_with_a_warning_not_averaged_into_nan(tmp_path, rng):
    for last in (True, False):
        folder = tmp_path / f"dup{int(last)}"
        slices = _ct_series(rng, folder, [0.0, 2.0, 4.0, 6.0])
        twin = 6.0 if last else 2.0
        _dicom(folder / "twin.dcm", _random(rng, (5, 4)), "1.2.3.4",
               ImagePositionPatient=[-3.0, 4.0, twin], ImageOrientationPatient=[1, 0, 0, 0, 1, 0],
               PixelSpacing=[0.5, 0.7], RescaleSlope=2.0, RescaleIntercept=-1024.0)
        vol = read_volume(folder)
        assert vol.shape == (4, 5, 4) and np.allclose(vol.spacing, (0.7, 0.5, 2.0))
        for k, z in enumerate([0.0, 2.0, 4.0, 6.0]):
            np.testing.assert_array_equal(vol.data[:, :, k], slices[z].T * 2.0 - 1024.0)
        (warning,) = vol.metadata["warnings"]
        assert "skipped 1 slice(s) at the position of another" in warning and "twin.dcm" in \
            warning


def test_a_slice_without_a_position_is_skipped_and_the_others_place_the_volume(tmp_path, rng):
    folder = tmp_path / "ct"
    slices = _ct_series(rng, folder, [0.0, 2.0, 4.0, 6.0])
    _dicom(folder / "lost.dcm", _random(rng, (5, 4)), "1.2.3.4", InstanceNumber=9,
           ImageOrientationPatient=[1, 0, 0, 0, 1, 0], PixelSpacing=[0.5, 0.7])
    vol = read_volume(folder)
    assert vol.shape == (4, 5, 4) and np.allclose(vol.spacing, (0.7, 0.5, 2.0))
    np.testing.assert_allclose(vol.affine[:3, 3], [-3.0, 4.0, 0.0])
    np.testing.assert_array_equal(vol.data[:, :, 3], slices[6.0].T * 2.0 - 1024.0)
    (warning,) = vol.metadata["warnings"]
    assert "skipped 1 slice(s) without ImagePositionPatient (lost.dcm)" in warning
    # most slices without one: all stacked by InstanceNumber, none thrown away
    folder = tmp_path / "mostly_lost"
    folder.mkdir()
    for n in range(6):
        place = {"ImagePositionPatient": [0.0, 0.0, 2.0 * n]} if n < 2 else {}
        _dicom(folder / f"s{n}", _random(rng, (5, 4)), "1.2.3.10", InstanceNumber=n + 1,
               ImageOrientationPatient=[1, 0, 0, 0, 1, 0], PixelSpacing=[0.5, 0.7], **place)
    vol = read_volume(folder)
    assert vol.shape == (4, 5, 6)
    assert any("stacked by InstanceNumber" in w for w in vol.metadata["warnings"])


@pytest.mark.parametrize("damage, suffix", [("cut", ".dcm"), ("spacing", ".dcm"),
                                            ("position", ".dcm"), ("position", "")])
def test_a_damaged_slice_is_named_in_a_warning_not_a_traceback_nor_silently_lost(
        tmp_path, rng, damage, suffix):
    folder = tmp_path / "ct"
    _ct_series(rng, folder, [0.0, 2.0, 4.0, 6.0])
    bad = folder / "s0.dcm"                          # the slice at z = 6
    if not suffix:                                   # clinical exports often have none
        for file in sorted(folder.iterdir()):
            file.rename(file.with_suffix(""))
        bad = folder / "s0"
    data = bad.read_bytes()
    if damage == "cut":                              # cut short before its image size
        data = data[:300]
    else:                                            # one byte of a decimal string flipped
        text = rb"0.5\0.7" if damage == "spacing" else rb"4.0\6.0"
        assert data.count(text) == 1
        data = data.replace(text, text[:-2] + b"o" + text[-1:])
    bad.write_bytes(data)
    vol = read_volume(folder)
    assert vol.shape == (4, 5, 3)
    (warning,) = vol.metadata["warnings"]
    assert f"skipped 1 unreadable DICOM file(s) of the folder ({bad.name})" in warning


def test_multiframe_frames_of_other_planes_are_refused(tmp_path, rng):
    path = tmp_path / "localizer.dcm"
    planes = [[1, 0, 0, 0, 1, 0]] * 2 + [[0, 1, 0, 0, 0, -1]] * 2
    _dicom(path, _random(rng, (4, 5, 4), np.uint16), "1.2.3.9", modality="MR",
           SharedFunctionalGroupsSequence=[_item(
               PixelMeasuresSequence=[_item(PixelSpacing=[0.8, 0.6])])],
           PerFrameFunctionalGroupsSequence=[
               _item(PlanePositionSequence=[_item(ImagePositionPatient=[0.0, 0.0, 2.0 * f])],
                     PlaneOrientationSequence=[_item(ImageOrientationPatient=iop)])
               for f, iop in enumerate(planes)])
    _refuses(path, "frame 3's ImageOrientationPatient differs from frame 1's")


def test_nifti_colour_and_complex_voxels_are_refused_in_one_line(tmp_path, rng):
    rgb = np.zeros((4, 4, 4), dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    nib.save(nib.Nifti1Image(rgb, np.eye(4)), tmp_path / "rgb.nii")
    _refuses(tmp_path / "rgb.nii", "colour voxels")
    nib.save(nib.Nifti1Image(rng.random((4, 4, 4)).astype(np.complex64), np.eye(4)),
             tmp_path / "complex.nii")
    _refuses(tmp_path / "complex.nii", "complex voxels (complex64)")


@pytest.mark.parametrize("unit, scale", [("meter", 1000.0), ("micron", 1e-3), ("mm", 1.0),
                                         ("unknown", 1.0)])
def test_nifti_distance_units_are_converted_to_mm(tmp_path, rng, unit, scale):
    img = nib.Nifti1Image(_random(rng, (4, 5, 6), np.float32), np.diag([-0.5, -0.5, 2.0, 1.0]))
    img.header.set_xyzt_units(xyz=unit)
    nib.save(img, tmp_path / "v.nii")
    vol = read_volume(tmp_path / "v.nii")
    np.testing.assert_allclose(vol.spacing, np.array([0.5, 0.5, 2.0]) * scale)


def test_refuses_corrupt_gzip(tmp_path, rng):
    raw = bytearray(gzip.compress(_nifti_bytes(_random(rng, (16, 16, 16), np.float32))))
    middle = len(raw) // 2
    raw[middle:middle + 16] = bytes(b ^ 0xFF for b in raw[middle:middle + 16])
    path = tmp_path / "corrupt.nii.gz"
    path.write_bytes(bytes(raw))
    _refuses(path, "corrupt compressed data")
