"""Q-Net Optical Depth core library (never imports bpy).

Public API (stable):

- :class:`Volume` -- a float32 density array plus its exact index->world matrix.
- :func:`march` -- exact optical depth by Amanatides-Woo DDA (nearest) or exact
  integration of the trilinear field.
- :class:`CameraSpec` -- a bpy-free pinhole / orthographic camera.
- :mod:`metrics` -- the dissertation's error measures and transmittance errors.

Index coordinates put voxel (i, j, k)'s centre at (i, j, k); outside the stored
array the density is 0.  Optical depth is tau = integral of density ds with s in
world units along ``origin + t * direction`` for t >= 0.
"""

from ._version import __version__  # noqa: F401
from .errors import QNetError, VolumeError  # noqa: E402
from .io.volume import Volume  # noqa: E402


def __getattr__(name):
    # Lazy so that ``import qnet_addon`` stays cheap (numba, torch) and so that
    # modules being developed do not break the import of the others.
    if name == "march":
        from .integrators.dda import march
        return march
    if name == "CameraSpec":
        from .io.camera import CameraSpec
        return CameraSpec
    if name == "fit":
        from .fitting.train import fit
        return fit
    if name in ("Proxy", "load_proxy"):
        from . import proxy
        return getattr(proxy, name)
    raise AttributeError(f"module 'qnet_addon' has no attribute {name!r}")


__all__ = ["Volume", "march", "CameraSpec", "fit", "Proxy", "load_proxy",
           "QNetError", "VolumeError", "__version__"]
