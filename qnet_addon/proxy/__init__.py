"""The proxy: sigmoid MLPs whose integrals the Q-Net formula gives in closed form.

``model``        :class:`Net` and :class:`Proxy` (one net, or a brick grid of nets) and the file format
``closed_form``  polylogarithms, the affine transform, slicing, sub-domain integrals and ray integrals (NumPy)
``torch_twin``   the same ray integrals in PyTorch (CPU or CUDA); it imports ``closed_form``, never ``model``
"""
from ..errors import ProxyError
from .model import FORMAT_VERSION, Net, Proxy, load_proxy

__all__ = ["Net", "Proxy", "load_proxy", "ProxyError", "FORMAT_VERSION"]
