"""The fit in a child process: ``python -m qnet_addon.fitting.worker``, started by
:func:`qnet_addon.tasks.fit_in_process` through :func:`qnet_addon.procs.run`.

A separate process keeps the fit (and the multi-second ``import torch``) from
holding Blender's GIL, so the UI never stalls.  It never imports bpy.  The
request names a job folder (:func:`qnet_addon.procs.job_dir`) that holds
``volume.npz`` (density, index_to_world); the request also carries the
volume's ``meta``, the keyword arguments of :func:`qnet_addon.fitting.train.fit`
and the number of torch threads.  Progress goes back as the fit reports it;
the result is the path of ``proxy.npz``, written into the job folder.  A
cancel from the parent, or the parent going away, cancels the fit
(:class:`~qnet_addon.errors.FitCancelled`).

A request with ``frames`` fits a frame range instead
(:func:`qnet_addon.tasks.fit_frames_task`): ``spec`` (the domain's
``DomainSpec`` dict; the child reads the baked cache itself), ``frames``,
``kwargs`` and ``meta`` go to :func:`.sequence.fit_frames`, the whole range in
this one process, so torch is imported once and each frame's proxy warm-starts
the next in memory.  The result is ``{"path": sequence.npz, "rows": [...]}``.
"""
import os

from .. import procs

WHAT = "The fit worker"
ADVICE = "fit again, with a smaller model or time budget if memory ran out"


def fit_job(request, progress, cancel):
    import numpy as np

    from ..io.volume import Volume
    from .train import fit

    threads = int(request.get("threads") or 0)
    if threads > 0:
        import torch
        torch.set_num_threads(threads)
    job = request["job_dir"]
    if "frames" in request:
        return _fit_frames(request, progress, cancel, job)
    with np.load(os.path.join(job, "volume.npz"), allow_pickle=False) as z:
        vol = Volume(z["density"], z["index_to_world"], request["meta"])
    proxy = fit(vol, progress=progress, cancel=cancel, **request["kwargs"])
    out = os.path.join(job, "proxy.npz")
    proxy.save(out)
    return out


def _fit_frames(request, progress, cancel, job):
    from .sequence import fit_frames

    result = fit_frames(request["spec"], request["frames"], request["kwargs"], progress=progress, cancel=cancel,
                        meta=request.get("meta"))
    out = os.path.join(job, "sequence.npz")
    result.sequence.save(out)
    return {"path": out, "rows": result.rows}


if __name__ == "__main__":
    procs.serve(fit_job, WHAT, ADVICE)
