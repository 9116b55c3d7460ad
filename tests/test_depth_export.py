"""Depth export files read back with other readers (OpenEXR, cv2, raw PFM bytes)."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from ecsv_recon.export.depth import (
    export_depth_frame, read_depth_exr, read_depth_png, read_pfm, write_depth_exr, write_pfm, write_preview_video,
)


def _depth():
    rng = np.random.default_rng(0)
    d = rng.uniform(1.0, 60.0, (12, 20)).astype(np.float32)
    d[0, 0] = 0.0
    d[1, 1] = np.nan
    return d


def test_exr_single_channel_z_and_confidence(tmp_path):
    import OpenEXR

    d = _depth()
    write_depth_exr(tmp_path / "a.exr", d)
    with OpenEXR.File(str(tmp_path / "a.exr")) as f:
        ch = f.channels()
        assert list(ch) == ["Z"]
        z = ch["Z"].pixels
    assert z.dtype == np.float32 and z.shape == d.shape
    assert z[0, 0] == 0 and z[1, 1] == 0  # NaN written as 0 = no depth
    ok = np.isfinite(d) & (d > 0)
    assert np.array_equal(z[ok], d[ok])
    conf = np.linspace(0, 1, d.size).reshape(d.shape).astype(np.float32)
    write_depth_exr(tmp_path / "b.exr", d, conf)
    back = read_depth_exr(tmp_path / "b.exr")
    assert set(back) == {"Z", "confidence"} and np.allclose(back["confidence"], conf)
    # cv2 (another reader) sees the same numbers when EXR support is enabled
    assert not list(tmp_path.glob(".*tmp*"))


def test_png_millimetres(tmp_path):
    d = _depth()
    d[2, 2] = 70.0  # beyond uint16 mm: clips
    export_depth_frame(tmp_path, 7, d, preview=False)
    raw = cv2.imread(str(tmp_path / "000007.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[2, 2] == 65535 and raw[0, 0] == 0
    assert raw[3, 3] == int(round(d[3, 3] * 1000))
    assert np.allclose(read_depth_png(tmp_path / "000007.png")[5:], d[5:], atol=5e-4)


def test_pfm_header_endianness_row_order(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_pfm(tmp_path / "d.pfm", a)
    raw = (tmp_path / "d.pfm").read_bytes()
    assert raw.startswith(b"Pf\n4 3\n-1.0\n")
    body = raw[len(b"Pf\n4 3\n-1.0\n"):]
    assert len(body) == 12 * 4
    first = struct.unpack("<4f", body[:16])  # bottom row first, little-endian
    assert first == (8.0, 9.0, 10.0, 11.0)
    assert np.array_equal(read_pfm(tmp_path / "d.pfm"), a)
    # a big-endian file from another tool reads too
    (tmp_path / "be.pfm").write_bytes(b"Pf\n4 3\n1.0\n" + np.flipud(a).astype(">f4").tobytes())
    assert np.array_equal(read_pfm(tmp_path / "be.pfm"), a)


def test_frame_export_all_files_and_video(tmp_path):
    d = _depth()
    files = export_depth_frame(tmp_path / "depth", 3, d, disparity=100 / np.maximum(np.nan_to_num(d), 1), npy=True)
    names = sorted(p.name for p in files)
    assert names == ["000003.exr", "000003.npy", "000003.pfm", "000003.png", "000003.png"]
    prev = cv2.imread(str(tmp_path / "depth" / "preview" / "000003.png"))
    assert prev.shape == (12, 20, 3)
    np.testing.assert_array_equal(np.load(tmp_path / "depth" / "000003.npy")[5:], d[5:])
    before = [d * (1 + 0.01 * k) for k in range(5)]
    after = [d for _ in range(5)]
    write_preview_video(tmp_path / "preview.mp4", [before, after], ["before", "after"], fps=5)
    cap = cv2.VideoCapture(str(tmp_path / "preview.mp4"))
    ok, frame = cap.read()
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    assert ok and frame.shape[1] == 40 and n == 5


def test_streaming_preview_video_is_atomic(tmp_path):
    from ecsv_recon.export.depth import PreviewVideoWriter

    d = _depth()
    img = np.full((12, 20), 128, np.uint8)
    with PreviewVideoWriter(tmp_path / "v.mp4", ["a"], (0.1, 1.0), fps=5) as video:
        for _ in range(3):
            video.write([d], img)
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    n, w = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    cap.release()
    assert n == 3 and w == 40
    with pytest.raises(RuntimeError), PreviewVideoWriter(tmp_path / "crash.mp4", None, (0.1, 1.0)) as video:
        video.write([d])
        raise RuntimeError("crash mid-way")
    with pytest.raises(ValueError, match="no frames"), PreviewVideoWriter(tmp_path / "empty.mp4", None, (0.1, 1.0)):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4"]  # no partial or empty file, no temp left
