"""How long Blender's main thread is blocked while the extension fits or renders.

Runs the operators' own background jobs (``qnet_addon.jobs.BackgroundJob``
around ``qnet_addon.tasks.fit_task`` / ``render_task``) on the plume sample in
the PyPI ``bpy`` module and, on the main thread, polls them every
``--interval`` seconds as the modal operator's timer does, recording the gap
between successive polls.  For contrast it times the same fit run
synchronously (what batch mode does: the main thread is busy throughout).

    .venv/bin/python bench/bench_ui_block.py [--seconds 5] [--interval 0.01] [--json out.json]
"""
import argparse
import importlib.util
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
PKG = "qnet_optical_depth"


def load_extension():
    spec = importlib.util.spec_from_file_location(PKG, os.path.join(ROOT, "__init__.py"),
                                                  submodule_search_locations=[ROOT])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[PKG] = mod
    spec.loader.exec_module(mod)
    return mod


def poll_gaps(job, jobs, interval):
    gaps, last = [], time.perf_counter()
    while job.poll() == jobs.RUNNING:
        now = time.perf_counter()
        gaps.append(now - last)
        last = now
        time.sleep(interval)
    g = np.array(gaps) if gaps else np.zeros(1)
    return {"state": job.state, "polls": len(gaps), "max_gap_s": float(g.max()),
            "p99_gap_s": float(np.percentile(g, 99)), "mean_gap_s": float(g.mean()),
            "wall_s": float(job.finished - job.started) if job.finished else None}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0, help="fit time budget")
    ap.add_argument("--interval", type=float, default=0.01, help="timer interval of the polling loop")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)

    import bpy
    mod = load_extension()
    mod.register()
    jobs = sys.modules[f"{PKG}.qnet_addon.jobs"]
    work = sys.modules[f"{PKG}.qnet_addon.tasks"]
    state = sys.modules[f"{PKG}.operators.state"]
    tmp = tempfile.mkdtemp()
    shutil.copytree(os.path.join(ROOT, "samples", "plume"), os.path.join(tmp, "plume"),
                    ignore=shutil.ignore_patterns("*.npy", "*.npz", "*.json", "*.exr"))
    bpy.ops.wm.open_mainfile(filepath=os.path.join(tmp, "plume", "plume.blend"))
    bpy.context.scene.frame_set(38)
    dom = bpy.data.objects["Domain"]
    spec = state.domain_spec(dom)
    work.load_volume(spec, 38)
    kw = {"seconds": args.seconds, "neurons": 64}
    out = {"cpu_count": os.cpu_count(), "interval_s": args.interval, "fit_seconds": args.seconds}

    job = jobs.BackgroundJob("fit", lambda p, c: work.fit_task(spec, 38, kw, p, c)).start()
    out["fit_background"] = poll_gaps(job, jobs, args.interval)
    model = job.result["model"]

    t0 = time.perf_counter()
    jobs.run_sync("fit", lambda p, c: work.fit_task(spec, 38, kw, p, c))
    out["fit_synchronous_block_s"] = time.perf_counter() - t0

    cam = state.camera_spec(bpy.context)
    settings = state.render_settings(bpy.context, ("qnet", "dda"), 160, 120)
    job = jobs.BackgroundJob("render", lambda p, c: work.render_task(spec, 38, cam, model, settings, p, c)).start()
    out["render_background_160x120"] = poll_gaps(job, jobs, args.interval)
    mod.unregister()
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text)
    sys.stdout.flush()
    os._exit(0)  # a bpy process that evaluated a fluid modifier aborts at exit otherwise


if __name__ == "__main__":
    main()
