"""`from_image`: base64 PNG / JPEG sensor frames, refused in every other form with the field named."""

from __future__ import annotations

import base64
import io
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from vadv2.contract.features import InputError
from vadv2.service.tensors import from_image


def check(excinfo, field: str, fragment: str) -> None:
    """The raised InputError names `field`, its message contains `fragment`, and it is a 422."""
    err = excinfo.value
    assert err.field == field, err
    assert fragment in err.message, err.message
    assert (err.status, err.type) == (422, "validation_error")


# ----------------------------------------------------------------------------------- image frames

H, W = 32, 64


def frame(h: int = H, w: int = W) -> np.ndarray:
    """A smooth grey gradient, so JPEG's loss stays small."""
    y, x = np.mgrid[0:h, 0:w]
    return ((x * 255 // max(w - 1, 1) + y) % 256).astype(np.uint8)


def encoded(img: Image.Image, fmt: str, **kw) -> str:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kw)
    return base64.b64encode(buf.getvalue()).decode()


def png_claiming(width: int, height: int) -> bytes:
    """A small real PNG whose IHDR chunk is patched to claim width x height (the CRC redone), as a
    decompression bomb's header would: no pixels of that size are ever made."""
    buf = io.BytesIO()
    Image.fromarray(frame(4, 4)).save(buf, format="PNG")
    raw = bytearray(buf.getvalue())
    assert raw[12:16] == b"IHDR"  # 8-byte signature, 4-byte length, then the chunk type
    raw[16:24] = struct.pack(">II", width, height)
    raw[29:33] = struct.pack(">I", zlib.crc32(bytes(raw[12:29])))
    return bytes(raw)


def test_png_frame_decodes_exactly():
    pixels = frame()
    out = from_image("images[0]", encoded(Image.fromarray(pixels), "PNG"), H, W)
    assert out.dtype == np.uint8 and out.shape == (H, W)
    np.testing.assert_array_equal(out, pixels)


def test_colour_png_is_converted_to_grey():
    rgb = np.stack([frame()] * 3, -1)  # equal channels: grey is the same values
    out = from_image("images[0]", encoded(Image.fromarray(rgb, "RGB"), "PNG"), H, W)
    assert out.shape == (H, W)
    np.testing.assert_array_equal(out, frame())


def test_sixteen_bit_png_is_refused_not_clipped_white():
    """Pillow's convert("L") clips a 16-bit frame at 255 (99.6 % white for this one), so it is
    refused naming the bit depth; an 8-bit frame with an alpha channel or a palette still decodes."""
    wide = Image.fromarray(frame().astype(np.uint16) * 257)
    assert wide.mode == "I;16"
    with pytest.raises(InputError) as excinfo:
        from_image("images.0", encoded(wide, "PNG"), H, W)
    check(excinfo, "images.0", "expected 8 bits per channel, got image mode I;16")
    grey = Image.fromarray(frame())
    np.testing.assert_array_equal(from_image("f", encoded(grey.convert("LA"), "PNG"), H, W), frame())
    np.testing.assert_array_equal(from_image("f", encoded(grey.convert("P"), "PNG"), H, W), frame())


def test_jpeg_frame_decodes_close_to_the_original():
    pixels = frame()
    out = from_image("images[1]", encoded(Image.fromarray(pixels), "JPEG", quality=95), H, W)
    assert out.dtype == np.uint8 and out.shape == (H, W)
    assert np.abs(out.astype(int) - pixels).mean() < 3  # lossy, but the same picture


def test_gif_is_refused_naming_the_formats():
    with pytest.raises(InputError) as e:
        from_image("images[0]", encoded(Image.fromarray(frame()), "GIF"), H, W)
    check(e, "images[0]", "expected a PNG or JPEG image, got GIF")


def test_wrong_size_names_width_and_height():
    with pytest.raises(InputError) as e:
        from_image("images[1]", encoded(Image.fromarray(frame(W, H)), "PNG"), H, W)  # transposed
    check(e, "images[1]", "expected a 64x32 (width x height) image, got 32x64")


def test_decompression_bomb_header_is_refused_without_decoding():
    b64 = base64.b64encode(png_claiming(20_000, 20_000)).decode()
    with pytest.raises(InputError) as e:
        from_image("images[0]", b64, H, W)
    check(e, "images[0]", "expected a 64x32 image; this one claims far more pixels")


def test_header_in_pillows_warning_band_is_refused_by_the_size_check():
    # 12000 x 12000 lies between Pillow's MAX_IMAGE_PIXELS and twice it: Image.open only warns, so
    # our own size check is what refuses it (still before any pixel is decoded).
    assert Image.MAX_IMAGE_PIXELS < 12_000**2 < 2 * Image.MAX_IMAGE_PIXELS
    b64 = base64.b64encode(png_claiming(12_000, 12_000)).decode()
    with pytest.warns(Image.DecompressionBombWarning), pytest.raises(InputError) as e:
        from_image("images[0]", b64, H, W)
    check(e, "images[0]", "got 12000x12000")


@pytest.mark.parametrize(
    "raw",
    [
        bytes(range(256)) * 4,  # not an image at all
        b"\x89PNG\r\n\x1a\n" + bytes(50),  # a PNG signature, then garbage
        b"",
    ],
    ids=["random-bytes", "png-signature-garbage", "empty"],
)
def test_corrupt_image_bytes_are_refused(raw):
    with pytest.raises(InputError) as e:
        from_image("images[0]", base64.b64encode(raw).decode(), H, W)
    check(e, "images[0]", "corrupt or unreadable image data")


def test_truncated_png_is_refused_when_its_pixels_are_read():
    # The header is intact, so Image.open and the size check pass; decoding the cut data fails.
    raw = base64.b64decode(
        encoded(Image.fromarray(np.random.default_rng(0).integers(0, 256, (H, W), np.uint8)), "PNG")
    )
    with pytest.raises(InputError) as e:
        from_image("images[0]", base64.b64encode(raw[: len(raw) // 2]).decode(), H, W)
    check(e, "images[0]", "corrupt or unreadable image data")


def test_text_chunk_bomb_is_a_corrupt_image_not_bad_base64():
    # A right-sized PNG carrying a zTXt chunk that inflates past Pillow's text limit: Pillow
    # raises ValueError, which once fell into the base64 branch's message.
    raw = base64.b64decode(encoded(Image.fromarray(frame()), "PNG"))
    text = b"k\0\0" + zlib.compress(b"\0" * (8 << 20))
    ztxt = struct.pack(">I", len(text)) + b"zTXt" + text + struct.pack(">I", zlib.crc32(b"zTXt" + text))
    bomb = raw[:33] + ztxt + raw[33:]  # after the signature and IHDR
    with pytest.raises(InputError) as e:
        from_image("images[0]", base64.b64encode(bomb).decode(), H, W)
    check(e, "images[0]", "corrupt or unreadable image data")


@pytest.mark.parametrize("b64", ["not base64 at all!", "iVBORw0KGgo=x", "QUJ"])
def test_non_base64_frames_are_refused(b64):
    with pytest.raises(InputError) as e:
        from_image("images[0]", b64, H, W)
    check(e, "images[0]", "not valid base64")


@pytest.mark.parametrize("value", [None, 12, b"iVBORw0KGgo=", ["a"]])
def test_non_string_frames_are_refused(value):
    with pytest.raises(InputError) as e:
        from_image("images[0]", value, H, W)
    check(e, "images[0]", "expected a base64 string")
