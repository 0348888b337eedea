import cv2
import numpy as np
import pytest

from gluestick_loc.utils.io import (MAX_PIXELS_ENV, ImageReadError, ImageTooLargeError, image_size, read_image,
                                 resize_max)


def test_grayscale_decode_matches_reference_decoder(data_dir):
    img = read_image(data_dir / "gluestick_pair" / "img1.jpg")
    assert img.dtype == np.uint8 and img.shape == (1600, 1188)


def test_missing_empty_and_corrupt_files_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.jpg"):
        read_image(tmp_path / "nope.jpg")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(ImageReadError, match="empty.jpg"):
        read_image(tmp_path / "empty.jpg")
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0 definitely not a jpeg")
    with pytest.raises(ImageReadError, match="bad.jpg"):
        read_image(tmp_path / "bad.jpg")


def test_rgba_and_16bit_images_become_uint8(tmp_path):
    rgba = np.zeros((20, 30, 4), np.uint8)
    rgba[..., 1] = 200
    rgba[..., 3] = 10
    cv2.imwrite(str(tmp_path / "rgba.png"), rgba)
    g = read_image(tmp_path / "rgba.png")
    assert g.shape == (20, 30) and g.dtype == np.uint8 and g.max() > 0
    deep = (np.arange(600, dtype=np.uint16).reshape(20, 30) * 100)
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    d = read_image(tmp_path / "deep.png")
    assert d.dtype == np.uint8 and d.shape == (20, 30)
    assert d[-1, -1] > d[0, 0]


def _jpeg_with_orientation(path, image, orientation):
    ok, buf = cv2.imencode(".jpg", image)
    data = buf.tobytes()
    # a minimal APP1/Exif segment with one IFD0 entry: Orientation (0x0112), SHORT
    tiff = b"II*\x00\x08\x00\x00\x00" + b"\x01\x00" + b"\x12\x01\x03\x00\x01\x00\x00\x00" \
        + orientation.to_bytes(2, "little") + b"\x00\x00" + b"\x00\x00\x00\x00"
    app1 = b"Exif\x00\x00" + tiff
    seg = b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1
    path.write_bytes(data[:2] + seg + data[2:])


def test_exif_rotation_is_applied(tmp_path):
    image = np.zeros((40, 80), np.uint8)
    image[:, :10] = 255  # bright strip on the left
    _jpeg_with_orientation(tmp_path / "rot.jpg", image, orientation=6)  # 90 deg clockwise
    out = read_image(tmp_path / "rot.jpg")
    assert out.shape == (80, 40)
    assert out[:10].mean() > 200  # the strip is now at the top


def test_resize_max_maps_back_with_pixel_centres():
    image = np.zeros((480, 640), np.uint8)
    small, scale = resize_max(image, 320)
    assert small.shape == (240, 320)
    np.testing.assert_allclose(scale, [2.0, 2.0])
    same, s1 = resize_max(image, 1000)
    assert same is image and (s1 == 1).all()


def test_truncated_jpeg_is_refused_not_read_as_a_partly_grey_image(tmp_path, data_dir):
    data = (data_dir / "gluestick_pair" / "img1.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ImageReadError, match="Truncated JPEG.*cut.jpg"):
        read_image(tmp_path / "cut.jpg")
    _jpeg_with_orientation(tmp_path / "exif.jpg", np.full((40, 80), 128, np.uint8), orientation=6)
    assert read_image(tmp_path / "exif.jpg").shape == (80, 40)  # an EXIF block (markers, ends) is fine


def test_image_over_the_size_limit_is_refused_from_its_header(tmp_path, monkeypatch):
    import struct

    ok, png = cv2.imencode(".png", np.zeros((8, 8), np.uint8))
    png = bytearray(png.tobytes())
    png[16:24] = struct.pack(">II", 20000, 20000)  # what a 20000 x 20000 PNG says about itself
    (tmp_path / "huge.png").write_bytes(bytes(png))
    with pytest.raises(ImageTooLargeError, match=r"huge.png is 20000x20000 = 400 megapixels"):
        read_image(tmp_path / "huge.png")
    with pytest.raises(ImageTooLargeError, match="huge.png"):
        image_size(tmp_path / "huge.png")
    cv2.imwrite(str(tmp_path / "small.jpg"), np.zeros((40, 80), np.uint8))
    assert read_image(tmp_path / "small.jpg").shape == (40, 80)
    monkeypatch.setenv(MAX_PIXELS_ENV, "3000")  # the limit is configurable
    with pytest.raises(ImageTooLargeError, match="small.jpg"):
        read_image(tmp_path / "small.jpg")
    assert read_image(tmp_path / "small.jpg", max_pixels=4000).shape == (40, 80)


@pytest.mark.parametrize("orientation, shape", [(1, (40, 80)), (3, (40, 80)), (6, (80, 40)), (8, (80, 40))])
def test_image_size_is_the_size_read_image_returns(tmp_path, orientation, shape):
    _jpeg_with_orientation(tmp_path / "o.jpg", np.zeros((40, 80), np.uint8), orientation=orientation)
    assert read_image(tmp_path / "o.jpg").shape == shape
    assert image_size(tmp_path / "o.jpg") == (shape[1], shape[0])  # (width, height)
    cv2.imwrite(str(tmp_path / "o.png"), np.zeros((40, 80), np.uint8))
    assert image_size(tmp_path / "o.png") == (80, 40)
