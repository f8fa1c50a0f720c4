"""Worker process for ``qnet.fit``: runs ``qnet_addon.train.fit`` outside Blender's process.

A separate process keeps the fit (and the multi-second ``import torch``) from
holding Blender's GIL, so the UI never stalls.  Run as a plain script by
``qnet_addon.tasks.fit_task``; it never imports bpy::

    python worker.py EXTENSION_ROOT JOB_DIR

``JOB_DIR`` holds ``volume.npz`` (density, index_to_world), ``meta.json`` (the
volume's meta) and ``kwargs.json`` (keyword arguments of ``fit``).  The
worker writes one JSON object per line on stdout: ``{"progress": {...}}``
while fitting, then ``{"done": "proxy.npz"}`` (written into JOB_DIR) or
``{"error": "...", "type": "..."}``.  A line ``cancel`` on stdin, or stdin
closing (the parent went away), cancels the fit.
"""
import json
import os
import sys
import threading


def _emit(obj):
    sys.stdout.write(json.dumps(obj, default=float) + "\n")
    sys.stdout.flush()


def _watch_stdin(cancel):
    try:
        for line in sys.stdin:
            if line.strip() == "cancel":
                break
    except (OSError, ValueError):
        pass
    cancel.set()


def main(argv):
    root, job_dir = argv[1], argv[2]
    if root not in sys.path:
        sys.path.insert(0, root)
    for extra in filter(None, os.environ.get("QNET_EXTRA_PATH", "").split(os.pathsep)):
        if extra not in sys.path:
            sys.path.append(extra)
    cancel = threading.Event()
    threading.Thread(target=_watch_stdin, args=(cancel,), daemon=True).start()
    try:
        import numpy as np

        from qnet_addon.fitting.train import fit
        from qnet_addon.io.volume import Volume

        threads = int(os.environ.get("QNET_TORCH_THREADS", "0") or 0)
        if threads > 0:
            import torch
            torch.set_num_threads(threads)
        with np.load(os.path.join(job_dir, "volume.npz"), allow_pickle=False) as z:
            density, i2w = z["density"], z["index_to_world"]
        with open(os.path.join(job_dir, "meta.json")) as f:
            meta = json.load(f)
        with open(os.path.join(job_dir, "kwargs.json")) as f:
            kwargs = json.load(f)
        vol = Volume(density, i2w, meta)
        proxy = fit(vol, progress=lambda info: _emit({"progress": info}), cancel=cancel, **kwargs)
        out = os.path.join(job_dir, "proxy.npz")
        proxy.save(out)
        _emit({"done": out})
        return 0
    except BaseException as exc:  # noqa: BLE001 -- every failure goes back to the parent as one line
        _emit({"error": str(exc), "type": type(exc).__name__, "cancelled": cancel.is_set()})
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
