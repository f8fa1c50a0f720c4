"""Read images back through an independent reader, OpenImageIO (bundled with the
``bpy`` wheel), so that tests check what a user's tools see (pixel values,
channel names, sizes) and not the bytes one writer happens to produce.

Arrays come back with row 0 at the top of the image, as the core writes them.
"""
import numpy as np


def _oiio():
    import bpy

    bpy.utils.expose_bundled_modules()
    import OpenImageIO

    return OpenImageIO


def _read(path, pixel_type):
    oiio = _oiio()
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)     # alpha as stored, not premultiplied into RGB
    inp = oiio.ImageInput.open(str(path), config)
    assert inp is not None, f"OpenImageIO cannot open {path}: {oiio.geterror()}"
    try:
        spec = inp.spec()
        pixels = inp.read_image(pixel_type)
        assert pixels is not None, f"OpenImageIO cannot read the pixels of {path}: {inp.geterror()}"
        return spec, np.asarray(pixels).reshape(spec.height, spec.width, spec.nchannels)
    finally:
        inp.close()


def read_exr(path):
    """``{channel name: (H, W) float32}`` of an OpenEXR file (float pixels kept exactly)."""
    spec, pixels = _read(path, "float")
    assert spec.format == _oiio().FLOAT, f"{path} holds {spec.format} pixels, not 32-bit float"
    return {name: pixels[:, :, k] for k, name in enumerate(spec.channelnames)}


def read_png(path):
    """``(channel names, (H, W, C) uint8)`` of an 8-bit image file such as a PNG."""
    spec, pixels = _read(path, "uint8")
    return tuple(spec.channelnames), pixels


def read_rgb(path):
    """``(width, height, (H, W, 3) uint8)`` of an 8-bit RGB image."""
    names, pixels = read_png(path)
    assert names == ("R", "G", "B"), names
    return pixels.shape[1], pixels.shape[0], pixels
