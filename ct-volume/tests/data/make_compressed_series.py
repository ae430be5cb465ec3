"""Writes the compressed-series fixtures of ct-volume's tests (tests/data/compressed/).

Four consecutive slices of the VTK headsq CT (../shared/data/ct/headsq-dicom,
IM0040-IM0043, 64 x 64, unsigned 16 bit, rescale intercept -1024) are written once as
they are (explicit VR little endian, the reference) and once per transfer syntax by
encoders nobody here wrote: pydicom 3.0.2 (RLE Lossless, deflate; JPEG 2000 through
pylibjpeg-openjpeg 2.5) and GDCM 3.2 (python-gdcm; JPEG Lossless, JPEG-LS). A signed
copy (stored value = HU, intercept 0, pixel representation 1) is written uncompressed
and as JPEG 2000 and JPEG Lossless, whose signed paths differ from the unsigned ones.

    python3 -m venv v && v/bin/pip install pydicom==3.0.2 pylibjpeg pylibjpeg-openjpeg python-gdcm numpy
    v/bin/python ct-volume/tests/data/make_compressed_series.py ../shared/data/ct/headsq-dicom [KIND...]

Named kinds are (re)written alone, the others left as they are; without, all are.
JPEG-LS near-lossless is written with GDCM's CharLS at NEAR = 2: every sample within 2
stored values (2 HU) of the original.
"""
import os
import shutil
import sys

import gdcm
import numpy as np
import pydicom
from pydicom.uid import (
    DeflatedExplicitVRLittleEndian,
    ExplicitVRLittleEndian,
    JPEG2000,
    JPEG2000Lossless,
    RLELossless,
)

SOURCE = sys.argv[1]
OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "compressed")
SLICES = [f"IM{n:04d}.dcm" for n in range(40, 44)]
JPEG_LOSSLESS_SV1 = "1.2.840.10008.1.2.4.70"
JPEG_LOSSLESS_P14 = "1.2.840.10008.1.2.4.57"
JPEG_LS_LOSSLESS = "1.2.840.10008.1.2.4.80"
JPEG_LS_NEAR_LOSSLESS = "1.2.840.10008.1.2.4.81"
JPEG_LS_NEAR = 2


def signed(ds):
    """The same HU with signed stored values and no intercept."""
    hu = ds.pixel_array.astype(np.int32) * int(ds.RescaleSlope) + int(ds.RescaleIntercept)
    ds.PixelRepresentation = 1
    ds.RescaleIntercept = 0
    ds.PixelData = hu.astype("<i2").tobytes()
    # Another series (the last component changed: a UID is at most 64 characters).
    ds.SeriesInstanceUID = ds.SeriesInstanceUID.rsplit(".", 1)[0] + ".2"
    return ds


def gdcm_transcode(src, dst, syntax, near=None):
    reader = gdcm.ImageReader()
    reader.SetFileName(src)
    assert reader.Read(), src
    change = gdcm.ImageChangeTransferSyntax()
    change.SetTransferSyntax(gdcm.TransferSyntax(gdcm.TransferSyntax.GetTSType(syntax)))
    change.SetInput(reader.GetImage())
    if near is not None:
        codec = gdcm.JPEGLSCodec()
        codec.SetLossless(False)
        codec.SetLossyError(near)
        change.SetUserCodec(codec)
    assert change.Change(), f"{src} -> {syntax}"
    writer = gdcm.ImageWriter()
    writer.SetFileName(dst)
    writer.SetFile(reader.GetFile())
    writer.SetImage(change.GetOutput())
    assert writer.Write(), dst


def main(only):
    if not only:
        shutil.rmtree(OUT, ignore_errors=True)
    for kind in ["reference", "signed-reference"]:
        if only and kind not in only:
            continue
        os.makedirs(os.path.join(OUT, kind))
        for name in SLICES:
            ds = pydicom.dcmread(os.path.join(SOURCE, name))
            if kind.startswith("signed"):
                ds = signed(ds)
            ds.save_as(os.path.join(OUT, kind, name), enforce_file_format=True)
    variants = [
        ("rle-lossless", "reference", RLELossless, "pydicom"),
        ("deflated", "reference", DeflatedExplicitVRLittleEndian, "pydicom"),
        ("j2k-lossless", "reference", JPEG2000Lossless, "pydicom"),
        ("j2k-lossy", "reference", JPEG2000, "pydicom"),
        ("jpeg-lossless-sv1", "reference", JPEG_LOSSLESS_SV1, "gdcm"),
        ("jpeg-lossless-p14", "reference", JPEG_LOSSLESS_P14, "gdcm"),
        ("jpeg-ls-lossless", "reference", JPEG_LS_LOSSLESS, "gdcm"),
        ("signed-j2k-lossless", "signed-reference", JPEG2000Lossless, "pydicom"),
        ("signed-jpeg-lossless-sv1", "signed-reference", JPEG_LOSSLESS_SV1, "gdcm"),
        ("signed-jpeg-ls-lossless", "signed-reference", JPEG_LS_LOSSLESS, "gdcm"),
        ("jpeg-ls-near-lossless", "reference", JPEG_LS_NEAR_LOSSLESS, "gdcm"),
    ]
    for kind, source, syntax, tool in variants:
        if only and kind not in only:
            continue
        shutil.rmtree(os.path.join(OUT, kind), ignore_errors=True)
        os.makedirs(os.path.join(OUT, kind))
        for name in SLICES:
            src = os.path.join(OUT, source, name)
            dst = os.path.join(OUT, kind, name)
            if tool == "gdcm":
                near = JPEG_LS_NEAR if syntax == JPEG_LS_NEAR_LOSSLESS else None
                gdcm_transcode(src, dst, syntax, near)
                continue
            ds = pydicom.dcmread(src)
            if syntax == DeflatedExplicitVRLittleEndian:
                ds.file_meta.TransferSyntaxUID = syntax
                ds.save_as(dst, enforce_file_format=True)
            elif syntax == JPEG2000:
                # Lossy: a 10:1 compression ratio, as a PACS's lossy archive might use.
                ds.compress(syntax, j2k_cr=[10])
                # What a conformant writer records with lossy pixel data (PS3.3 C.7.6.1.1.5).
                ds.LossyImageCompression = "01"
                ds.LossyImageCompressionRatio = 10
                ds.LossyImageCompressionMethod = "ISO_15444_1"
                ds.save_as(dst, enforce_file_format=True)
            else:
                ds.compress(syntax)
                ds.save_as(dst, enforce_file_format=True)
        if syntax == JPEG2000:
            # The lossy slices as OpenJPEG (C, through pylibjpeg) decodes them, stored
            # uncompressed: what the reader's own decoder is compared with.
            decoded = os.path.join(OUT, kind + "-decoded-by-openjpeg")
            os.makedirs(decoded)
            for name in SLICES:
                ds = pydicom.dcmread(os.path.join(OUT, kind, name))
                ds.decompress()
                ds.save_as(os.path.join(decoded, name), enforce_file_format=True)
        check = pydicom.dcmread(os.path.join(OUT, kind, SLICES[0]))
        print(kind, check.file_meta.TransferSyntaxUID, os.path.getsize(os.path.join(OUT, kind, SLICES[0])), "bytes")


if __name__ == "__main__":
    main(set(sys.argv[2:]))
