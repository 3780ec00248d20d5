"""pydicom's shipped test files as a corpus (issue 13): every file reads, or is refused in one
line that says what it is. No traceback and no misleading reason for any of them."""

import re
from pathlib import Path

import pytest
from pydicom.data import get_testdata_file

from pvrt.addon.readers import VolumeError, read_volume

CORPUS = Path(get_testdata_file("MR_small.dcm")).parent

#: (file name pattern, what the outcome says): None reads as a volume; the first match counts.
EXPECTED = [
    (r"\.(txt|json|dump|icc|gz)$", "unsupported file type"),
    (r"^rtdose(_expb|_rle)?\.dcm$", None),                          # multi-frame dose grids
    (r"^(SC_|examples_(rgb|ybr|palette|jpeg2k)|GDCMJ2K|ExplVR_BigEnd\.dcm$)", "colour image"),
    (r"^(rtplan|ExplVR_(Lit|Big)EndNoMeta)", "RT plan"),
    (r"^rtstruct\.dcm$", "RT structure set"),
    (r"^(test-SR|reportsi)", "structured report"),
    (r"^waveform", "waveform"),
    (r"^MR_truncated", "truncated: its pixel data holds 8130 of the 8192 bytes"),
    (r"^badVR", "NumberOfFrames cannot be read"),
    (r"^(meta_missing_tsyntax|nested_priv_SQ)", "image header lacks Rows"),
    (r"^(UN_sequence|empty_charset_LEI|no_meta_group_length|priv_SQ)", "no image (no pixel data"),
    (r"^no_meta\.dcm$", "not a DICOM file"),
    (r"^dicomdirtests$", "holds a DICOMDIR"),
    (r"\.dcm$", "holds a single 2-D DICOM image: pass the folder of its series"),
]


def _expected(name):
    return next(what for pattern, what in EXPECTED if re.search(pattern, name))


@pytest.mark.parametrize("name", sorted(p.name for p in CORPUS.iterdir()))
def test_corpus_file_reads_or_is_refused_for_what_it_is(name):
    want = _expected(name)
    if want is None:
        vol = read_volume(CORPUS / name)
        assert vol.data.ndim == 3 and min(vol.shape) > 1
        return
    with pytest.raises(VolumeError) as info:
        read_volume(CORPUS / name)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{name}: ")
    assert want in message, message


def test_corpus_covers_every_kind():
    names = [p.name for p in CORPUS.iterdir()]
    kinds = {_expected(n) for n in names}
    assert len(names) > 80 and len(kinds) == len(EXPECTED)
