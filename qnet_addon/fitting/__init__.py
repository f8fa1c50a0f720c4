"""Fitting a proxy to a volume (PyTorch): samples, bricks, optimisers and the automatic search.

``train``   :func:`fit` and its optimisers (variable projection with Levenberg-Marquardt or L-BFGS, Adam)
``worker``  ``python -m qnet_addon.fitting.worker``: a fit in a child process, for Blender's UI
"""
from ..errors import FitCancelled, FitError
from .train import fit

__all__ = ["fit", "FitCancelled", "FitError"]
