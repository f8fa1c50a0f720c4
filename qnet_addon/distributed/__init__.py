"""Frame sequences past one process: fit and render a frame range on Dask (see :mod:`.runner`).

``import qnet_addon.distributed`` loads neither Dask nor torch; Dask is imported when a run
starts.  The tasks (:mod:`.frame_task`) and the plan (:mod:`.plan`) are plain functions of
plain data, so that a worker needs only the bpy-free core and its pinned packages."""
from .runner import SequenceError, local_workers, make_job, run_sequence, write_proxy_sequence

__all__ = ["SequenceError", "local_workers", "make_job", "run_sequence", "write_proxy_sequence"]
