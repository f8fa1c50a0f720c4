"""The proxy: sigmoid MLPs whose integrals the Q-Net formula gives in closed form.

``model``        :class:`Net` and :class:`Proxy` (one net, or a brick grid of nets), :class:`ProxySequence`
                 (per-frame proxies) and the file formats
``closed_form``  polylogarithms, the affine transform, slicing, sub-domain integrals and ray integrals (NumPy)
``torch_twin``   the same ray integrals in PyTorch (CPU or CUDA); it imports ``closed_form``, never ``model``
"""
from ..errors import ProxyError
from .model import FORMAT_VERSION, SEQUENCE_VERSION, Net, Proxy, ProxySequence, load_model, load_proxy

__all__ = ["Net", "Proxy", "ProxySequence", "load_proxy", "load_model", "ProxyError", "FORMAT_VERSION",
           "SEQUENCE_VERSION"]
