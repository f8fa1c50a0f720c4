"""Fit and render a frame range on Dask: a local cluster by default, or an existing one by address.

:func:`run_sequence` plans the run (:mod:`.plan`), submits two tasks per frame
(:mod:`.frame_task`: the fit, chained to the previous frame's fit within its
chunk, and the render, which needs only its frame's fit), writes each frame's
files as its render comes back, and keeps ``sequence.json`` up to date.

* **Where it runs.**  ``client`` (a ``distributed.Client``), else ``scheduler``
  (an address such as ``tcp://host:8786``), else the ``DASK_SCHEDULER_ADDRESS``
  environment variable, else a ``LocalCluster`` of one single-threaded worker
  process per core, started here and closed at the end.  ``serial=True`` runs
  the same tasks in this process, in order: the reference a cluster run equals.
* **Data.**  Workers read the cache at the domain's path (one they can all see),
  or, with ``send_data``, the frame's files are sent to them as bytes.
* **Results** come back to the client, which writes each frame's model, τ EXRs
  and error maps, and its marker ``frames/frame_####.json`` last, all or none
  (:class:`~qnet_addon.io.outputs.Outputs`).  A task that dies half way leaves
  nothing: Dask reruns it (a dead worker's tasks are rescheduled by the
  scheduler; an exception is retried ``retries`` times).
* **Faults.**  A frame that fails for a reason in its data is reported (its row
  in ``sequence.json``, a line on stderr) and the rest of its chunk goes on from
  the last model fitted.  A task that fails for another reason, after its
  retries, fails its frame and the frames of its chunk after it, each with the
  sentence.
* **Resume.**  A frame whose marker matches its inputs (:func:`.plan.frame_key`)
  and whose files match the marker's digests is skipped; a chunk resumes from
  the last finished frame's model.
"""
from __future__ import annotations

import io
import json
import os
import sys
import time
from contextlib import ExitStack

from ..errors import QNetError
from .frame_task import IMAGES, _carry_of, fit_frame, read_frame_files, render_frame
from .plan import (RUN_FORMAT, RUN_VERSION, blob_digest, chunks, default_chunk, finished, frame_key,
                   output_paths)

RETRIES = 2
#: How long a run waits for a scheduler with no workers to get one.
WAIT_FOR_WORKERS_S = 60.0


class SequenceError(QNetError):
    """A sequence run that cannot start (no Dask, an unreachable scheduler, a bad setting)."""


def _dask():
    try:
        import distributed
    except ImportError as exc:
        raise SequenceError(f"Dask is not importable here ({exc}); install the pinned `dask[distributed]` "
                            "(pip install -r requirements.txt) or run with --serial.") from None
    return distributed


def local_workers():
    """Worker processes of the embedded local cluster: one per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


class _Bar:
    """A progress line on stderr: frames done, the ETA and the worst density error so far."""

    def __init__(self, stream, total, skipped, quiet=False):
        self.stream = stream
        self.total, self.done, self.skipped = total, skipped, skipped
        self.failed = 0
        self.missed = 0
        self.worst = None                  # (rmse_rel, frame)
        self.t0 = time.perf_counter()
        self.quiet = quiet
        self.tty = bool(getattr(stream, "isatty", lambda: False)())

    def say(self, text):
        if not self.quiet:
            if self.tty:
                self.stream.write("\r\033[K")
            print(text, file=self.stream, flush=True)

    def update(self, row):
        self.done += 1
        if row.get("status") != "fitted":
            self.failed += 1
        elif row.get("target_met") is False:
            self.missed += 1
        rel = row.get("rmse_rel")
        if isinstance(rel, (int, float)) and (self.worst is None or rel > self.worst[0]):
            self.worst = (float(rel), row["frame"])
        if self.quiet:
            return
        ran = self.done - self.skipped
        left = self.total - self.done
        eta = (time.perf_counter() - self.t0) / ran * left if ran else 0.0
        width = 24
        fill = int(round(width * self.done / max(self.total, 1)))
        worst = (f"worst RMSE {100 * self.worst[0]:.2f} % of peak (frame {self.worst[1]})"
                 if self.worst else "worst RMSE -")
        failed = f" · {self.failed} failed" if self.failed else ""
        failed += f" · {self.missed} missed the target" if self.missed else ""
        text = (f"[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} frames · ETA "
                f"{int(eta) // 60}:{int(eta) % 60:02d} · {worst}{failed}")
        if self.tty:
            self.stream.write("\r\033[K" + text)
            self.stream.flush()
        else:
            print(text, file=self.stream, flush=True)

    def close(self):
        if self.tty and not self.quiet:
            self.stream.write("\n")
            self.stream.flush()


def _row(result, marker_outputs=None):
    """The frame's row of sequence.json from a task's result."""
    row = {"frame": int(result["frame"]), "status": result["status"], "worker": result.get("worker")}
    if result["status"] != "fitted":
        row.update(error=result.get("error"), error_type=result.get("error_type"), stage=result.get("stage"))
        return row
    fit = dict(result["row"])
    fit.pop("frame", None)
    row.update(fit)
    row["fit_seconds"] = row.pop("seconds")
    row["fit_task_s"] = result.get("seconds")          # read + fit, on the worker
    row["bytes"] = {"model": len(result["model"])}
    r = result.get("render")
    if r:
        m = r["metrics"]
        row["render"] = {"qnet_ms": 1e3 * r["qnet_s"], "dda_ms": 1e3 * r["dda_s"],
                         "speedup_qnet_vs_dda": r["speedup_qnet_vs_dda"], "size": r["size"],
                         "tau_mre_0.1": m.get("mre_0.1"), "T_err_p99": m.get("T_err_p99"),
                         "T_err_max": m.get("T_err_max"), "kernel_load_s": r.get("kernel_load_s"),
                         "task_s": r.get("seconds"),
                         "worker": r.get("worker")}
        row["bytes"]["images"] = sum(len(b) for b in result["images"].values())
    if marker_outputs is not None:
        row["outputs"] = sorted(marker_outputs)
    return row


def _write_frame(out_dir, result, key, render):
    """Write a fitted frame's files and, last, its marker: all or none.  Returns its row."""
    from ..io.outputs import Outputs

    frame = result["frame"]
    paths = output_paths(out_dir, frame, render)
    blobs = {"model": result["model"]}
    if render:
        blobs.update({name: result["images"][name] for name in IMAGES})
    outputs = {os.path.relpath(paths[name], out_dir): blob_digest(blob) for name, blob in blobs.items()}
    row = _row(result, outputs)
    marker = {"format": RUN_FORMAT, "version": RUN_VERSION, "frame": frame, "key": key, "outputs": outputs,
              "row": row}
    out = Outputs()
    with out:
        for name, blob in blobs.items():
            out.stage(out.plan(paths[name], name), blob)
        out.stage(out.plan(paths["frame"], "frame marker"),
                  json.dumps(marker, indent=1, sort_keys=True).encode())
        out.commit()
    return row


def _write_json(path, doc):
    from ..io.outputs import Outputs

    out = Outputs()
    with out:
        out.stage(path, json.dumps(doc, indent=1, sort_keys=True, default=str).encode())
        out.commit()


def _read_model(out_dir, frame):
    with open(output_paths(out_dir, frame)["model"], "rb") as f:
        return f.read()


class _Serial:
    """The run's tasks in this process, in chunk order: what a cluster run equals."""

    name = "serial (this process)"
    dashboard = None
    workers = 1

    def run(self, job, todo_chunks, data_for, on_result):
        for chunk in todo_chunks:
            previous = chunk["start"]
            for f in chunk["frames"]:
                data = data_for(f)
                try:
                    fitted = fit_frame(job, f, previous, data)
                    result = render_frame(job, f, fitted, data) if job.get("render") is not None else fitted
                except Exception as exc:           # what Dask would retry; here, the frame fails
                    fitted = {"frame": f, "status": "failed", "stage": "worker",
                              "error": f"{type(exc).__name__}: {exc}", "error_type": type(exc).__name__,
                              "carry": _carry_of(previous)}
                    result = fitted
                previous = fitted
                on_result(result)


class _OnDask:
    """The run's tasks on a Dask cluster: a fit chain per chunk, a render per frame."""

    def __init__(self, client, owned):
        self.client = client
        self.owned = owned
        self.name = client.scheduler.address if hasattr(client, "scheduler") and client.scheduler else "?"
        info = client.scheduler_info()
        self.workers = max(1, sum(client.nthreads().values()))
        services = info.get("services") or {}
        import importlib.util

        # a local cluster serves its dashboard only with bokeh installed; a remote one says so itself
        shown = "dashboard" in services and (not owned or importlib.util.find_spec("bokeh") is not None)
        self.dashboard = client.dashboard_link if shown else None

    def run(self, job, todo_chunks, data_for, on_result):
        distributed = _dask()
        client = self.client
        # one copy per worker, not one per task (a list: a scattered dict would become its items, each
        # under its own name as the key, shared with any other run on the cluster)
        job_f = client.scatter([job], broadcast=True, hash=False)[0]
        final = {}                           # future -> frame
        for chunk in todo_chunks:
            previous = chunk["start"]
            for f in chunk["frames"]:
                data = data_for(f)
                if data is not None:      # (a list: a scattered dict would be its items, keyed by name)
                    data = client.scatter([data], hash=False)[0]
                fitted = client.submit(fit_frame, job_f, f, previous, data, pure=False, retries=RETRIES,
                                       key=f"qnet-fit-{f}-{os.getpid()}-{time.monotonic_ns()}")
                if job.get("render") is not None:
                    fut = client.submit(render_frame, job_f, f, fitted, data, pure=False, retries=RETRIES,
                                        key=f"qnet-render-{f}-{os.getpid()}-{time.monotonic_ns()}")
                else:
                    fut = fitted
                final[fut] = f
                previous = fitted
        try:
            for fut in distributed.as_completed(list(final)):
                f = final.pop(fut)
                try:
                    result = fut.result()
                except Exception as exc:
                    cause = " ".join(str(exc).split()) or type(exc).__name__
                    # a graph the scheduler cannot unpickle comes back as that error, or as every task
                    # cancelled ("already forgotten"): this run never cancels a task before its end
                    if (isinstance(exc, ImportError) or "deserializ" in cause.lower()
                            or type(exc).__name__ == "FutureCancelledError"):
                        # no frame can run there: say so once, not once per frame
                        raise SequenceError(
                            f"The Dask cluster at {self.name} cannot load the sequence's tasks ({cause[:160]}); "
                            "its scheduler and workers need this core importable (`pip install -e .` of this "
                            "checkout, or PYTHONPATH) and the packages of requirements.txt.") from None
                    result = {"frame": f, "status": "failed", "stage": "worker", "error_type": type(exc).__name__,
                              "error": f"the task failed on a worker after {RETRIES} retries ({type(exc).__name__}: "
                                       f"{cause})"}
                fut.release()            # written: the cluster may forget its images now
                on_result(result)
        finally:
            client.cancel(list(final))


def _connect(client, scheduler, workers, stack):
    """The executor: the given client, the scheduler address, $DASK_SCHEDULER_ADDRESS or a new local cluster."""
    if client is not None:
        return _OnDask(client, owned=False)
    distributed = _dask()
    address = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS") or None
    if address:
        try:
            c = stack.enter_context(distributed.Client(address, timeout="20s"))
        except (OSError, TimeoutError) as exc:
            raise SequenceError(f"No Dask scheduler answers at {address!r} ({type(exc).__name__}: {exc}); start "
                                "one (`dask scheduler`) or drop --scheduler to run on this machine.") from None
        if not c.nthreads():
            try:
                c.wait_for_workers(1, timeout=WAIT_FOR_WORKERS_S)
            except (TimeoutError, OSError):
                raise SequenceError(f"The Dask scheduler at {address!r} has no workers; start some "
                                    f"(`dask worker {address}`) and run again.") from None
        return _OnDask(c, owned=False)
    import logging

    from ..pool import start_guard

    n = int(workers or local_workers())
    # ":0": any free port, for the HTTP server and (when bokeh is installed) the dashboard.  The
    # workers are spawned by nannies that live in this process, at the start and again whenever a
    # worker died: as for the render pool, for the cluster's whole life __main__ is hidden (in
    # Blender, or after Mantaflow ran, it is no script a child can run) and children get a Python
    # interpreter, not the Blender binary, with the core's parent on their path.
    stack.enter_context(start_guard("spawn"))
    cluster = stack.enter_context(distributed.LocalCluster(
        n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0", scheduler_port=0,
        silence_logs=logging.ERROR))
    c = stack.enter_context(distributed.Client(cluster))
    return _OnDask(c, owned=True)


def make_job(domain, camera, fit, render=None, threads=1, meta=None):
    """The settings every task gets (plain data): a DomainSpec dict, a camera dict (None without
    render), ``fitting.train.fit`` keyword arguments (``target_fraction`` allowed), the render
    settings (``resolution``, ``interpolation``, ``density_multiplier``, ``backend``, ``slack``)
    or None to fit only, torch/numba threads per task, and metadata for every model."""
    if render is not None and camera is None:
        raise SequenceError("Rendering a sequence needs a camera; give a .blend with an active camera, "
                            "--camera-json CAMERA.json, or --no-render to fit only.")
    return {"domain": dict(domain), "camera": camera, "fit": dict(fit),
            "render": None if render is None else dict(render), "threads": threads, "meta": dict(meta or {})}


def run_sequence(job, frames, out_dir, *, chunk=None, client=None, scheduler=None, workers=None,
                 send_data=False, resume=True, serial=False, stream=None, quiet=False, on_result=None,
                 source=None):
    """Fit (and render) every frame of ``frames`` into ``out_dir``; see the module docstring.

    Returns the sequence.json document: per-frame rows in frame order (``frames``), the failed
    frames, the skipped (already finished) frames, the chunks, the executor and the wall time.
    ``on_result(row)`` is called after each frame is written (the tests' hook)."""
    frames = [int(f) for f in frames]
    if not frames:
        raise SequenceError("No frames to run; give a frame range such as 1-250.")
    if len(set(frames)) != len(frames):
        raise SequenceError(f"The frame range repeats a frame ({frames}); give each frame once.")
    if chunk is not None and (isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1):
        raise SequenceError(f"--chunk must be a whole number of frames of 1 or more, got {chunk!r}.")
    stream = stream or sys.stderr
    render = job.get("render") is not None
    from ..io.outputs import check_writable

    json_path = os.path.join(out_dir, "sequence.json")
    check_writable(json_path, "sequence folder's sequence.json")
    t0 = time.perf_counter()
    keys = {f: frame_key(job, f) for f in frames}
    done = {}
    if resume:
        for f in frames:
            marker = finished(out_dir, f, keys[f], render)
            if marker is not None:
                done[f] = marker
    with ExitStack() as stack:
        executor = _Serial() if serial else _connect(client, scheduler, workers, stack)
        length = int(chunk) if chunk else default_chunk(len(frames), executor.workers)
        plan = chunks(frames, length)
        todo = []
        for c in plan:
            start, pending = None, []
            for f in c:
                if f in done:
                    if not pending:          # a finished frame before any pending one: the chunk's start
                        start = _read_model(out_dir, f)
                    else:                    # pending frames, then a finished one: its chain restarts there
                        todo.append({"frames": pending, "start": start})
                        start, pending = _read_model(out_dir, f), []
                else:
                    pending.append(f)
            if pending:
                todo.append({"frames": pending, "start": start})
        rows = {f: dict(done[f]["row"], skipped=True) for f in done}
        doc = {"format": RUN_FORMAT, "version": RUN_VERSION, "source": source, "frames_requested": frames,
               "chunk": length, "chunks": plan, "executor": executor.name, "workers": executor.workers,
               "send_data": bool(send_data), "settings": {k: job[k] for k in ("fit", "render", "threads")},
               "skipped": sorted(done)}
        bar = _Bar(stream, len(frames), len(done), quiet)
        if executor.dashboard:
            bar.say(f"sequence: Dask dashboard at {executor.dashboard}")
        bar.say(f"sequence: {len(frames)} frames in {len(plan)} chunk(s) of up to {length} on "
                f"{executor.workers} worker(s) ({executor.name})"
                + (f"; {len(done)} already finished, skipped" if done else ""))

        def finish(doc_rows, final=False):
            ordered = [doc_rows[f] for f in frames if f in doc_rows]
            failed = [r for r in ordered if r.get("status") != "fitted"]
            fitted = [r for r in ordered if r.get("status") == "fitted"]
            rels = [r["rmse_rel"] for r in fitted if isinstance(r.get("rmse_rel"), (int, float))]
            doc.update(frames=ordered, failed=[{k: r.get(k) for k in ("frame", "error", "error_type", "stage")}
                                               for r in failed],
                       complete=final and len(ordered) == len(frames),
                       wall_s=time.perf_counter() - t0, worst_rmse_rel=max(rels) if rels else None,
                       frames_missed_target=[r["frame"] for r in fitted if r.get("target_met") is False])
            _write_json(json_path, doc)

        def data_for(f):
            if not send_data:
                return None
            try:
                return read_frame_files(job["domain"], f)
            except (QNetError, OSError) as exc:
                # the worker raises this sentence when it reads the frame: one path for every failure
                return {"error": (type(exc).__name__, " ".join(str(exc).split()))}

        def on_task(result):
            f = int(result["frame"])
            if result.get("status") == "fitted":
                try:
                    row = _write_frame(out_dir, result, keys[f], render)
                except QNetError as exc:
                    row = {"frame": f, "status": "failed", "stage": "writing", "error": str(exc),
                           "error_type": type(exc).__name__}
            else:
                row = _row(result)
            if row["status"] != "fitted":
                bar.say(f"sequence: frame {f} FAILED ({row.get('stage')}): {row.get('error')}")
            rows[f] = row
            bar.update(row)
            finish(rows)
            if on_result is not None:
                on_result(row)

        try:
            executor.run(job, todo, data_for, on_task)
        finally:
            bar.close()
            finish(rows, final=True)
        fitted = [r for r in doc["frames"] if r.get("status") == "fitted"]
        missed = doc["frames_missed_target"]
        targets = [r["target_rmse"] / r["max_density"] for r in fitted
                   if r.get("target_rmse") and r.get("max_density")]
        worst = doc["worst_rmse_rel"]
        bar.say(f"sequence: {len(fitted)} of {len(frames)} frames done ({len(done)} skipped, {len(doc['failed'])} "
                f"failed) in {doc['wall_s']:.1f} s"
                + (f"; worst density RMSE {100 * worst:.2f} % of peak" if worst is not None else "")
                + (f"; {len(missed)} frame(s) MISSED the target of {100 * max(targets):.2f} % of peak "
                   f"({', '.join(map(str, missed[:8]))}{', ...' if len(missed) > 8 else ''}): give more --seconds "
                   "or a larger target" if missed and targets else ""))
    return doc


def write_proxy_sequence(out_dir, doc, path=None):
    """All fitted frames' models of a finished run as one proxy sequence file (``render --model``,
    Blender); returns its path, or None when no frame was fitted."""
    from ..io.outputs import Outputs
    from ..proxy import ProxySequence, load_model

    fitted = [r["frame"] for r in doc["frames"] if r.get("status") == "fitted"]
    if not fitted:
        return None
    proxies = {f: load_model(io.BytesIO(_read_model(out_dir, f))) for f in fitted}
    seq = ProxySequence(proxies, meta={"source": doc.get("source"), "frames": fitted,
                                       "warm_start": "previous frame's hidden units, per chunk",
                                       "chunks": doc.get("chunks")})
    path = path or os.path.join(out_dir, "proxies.npz")
    out = Outputs()
    with out:
        out.stage(path, seq.to_bytes())
        out.commit()
    return path
