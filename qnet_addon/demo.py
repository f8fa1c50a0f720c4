"""``python -m qnet_addon demo``: the project's main job on one scene, shown in one picture.

On the bundled sample (``samples/plume/plume.blend``, frame 40) by default:

1. read the smoke domain and its camera from the .blend;
2. fit a Q-Net proxy in auto mode (at most ``--seconds``, 60 by default), or reuse the
   model of an earlier run when the input and the fit settings are unchanged
   (:func:`model_key`: the density fingerprint, the placement and the settings);
3. render the exact trilinear DDA and the proxy's closed form at the camera's aspect,
   scaled to at least 640x480, kernels loaded first, each method timed as the best
   of ``--repeats`` frames;
4. write the two tau EXRs (channel ``Y``) and one PNG: DDA | Q-Net | relative-error
   heat map, with colour bars, the frame times and the MRE / transmittance p99 on it;
5. print a table: fit seconds, frame ms per method, MRE, transmittance p99, model
   floats against voxels.

Everything is written all or none (:class:`.io.outputs.Outputs`); errors are one sentence.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time

import numpy as np

from .errors import QNetError, ProxyError

#: The sample the demo renders when no input is given (in a source checkout).
SAMPLE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "samples", "plume", "plume.blend")
SAMPLE_FRAME = 40
#: The smallest image the demo renders: the camera's own size, scaled up by a whole factor to reach it.
MIN_SIZE = (640, 480)
#: The lowest image the picture's colour bars fit beside (:func:`.plot.colorbar`).
MIN_PICTURE_HEIGHT = 40
#: The slack of the relative error (dissertation section 4.3), as everywhere in the reports.
SLACK = 0.1
#: Bumped when what the key covers changes, so older cached models are refitted.
KEY_VERSION = 1


def demo_size(camera_size, minimum=MIN_SIZE):
    """The camera's (W, H) times the smallest whole factor that makes it at least ``minimum``."""
    w, h = (int(v) for v in camera_size)
    k = max(1, math.ceil(minimum[0] / w), math.ceil(minimum[1] / h))
    return w * k, h * k


def fit_settings(args):
    """What the fit depends on besides the volume (the part of the cache key the user sets)."""
    return {"neurons": "auto", "bricks": "auto", "seconds": float(args.seconds), "target_rmse": args.target_rmse,
            "max_floats": args.max_floats, "seed": int(args.seed), "device": args.device}


def model_key(volume, settings):
    """A hash of what a fitted model depends on: the densities (their fingerprint), the grid's
    placement, the fit settings and the core's version."""
    from ._version import __version__
    from .proxy.model import density_fingerprint

    h = hashlib.sha1()
    h.update(json.dumps({"v": KEY_VERSION, "core": __version__, "density": density_fingerprint(volume.density),
                         "index_to_world": np.asarray(volume.index_to_world, dtype=np.float64).round(12).tolist(),
                         "settings": settings}, sort_keys=True).encode())
    return h.hexdigest()[:20]


def cached_model(path, key, volume, frame):
    """The model at ``path`` when it was fitted by the demo with ``key`` and matches ``volume``;
    else (None, why)."""
    from .proxy import load_proxy

    if not os.path.exists(path):
        return None, "no model from an earlier run"
    try:
        proxy = load_proxy(path)
    except QNetError as exc:
        return None, f"the earlier model could not be read ({exc})"
    if (proxy.meta.get("demo") or {}).get("key") != key:
        return None, "the input or the fit settings changed since the earlier model"
    try:
        proxy.check_matches(volume, frame)
    except ProxyError as exc:
        return None, str(exc)
    return proxy, "input and fit settings unchanged"


def _stem(path, frame):
    return f"{os.path.splitext(os.path.basename(path))[0]}_f{int(frame):04d}"


def _time_methods(volume, proxy, camera, size, repeats):
    """tau images and the best integrate time of each method (kernels loaded first), round robin."""
    from .render import render_method

    taus, best, first = {}, {}, {}
    jobs = {"dda": volume, "qnet": proxy}
    for i in range(max(1, int(repeats))):
        for m, source in jobs.items():
            tau, info = render_method(m, source, camera, None, 1.0, size, warm=(i == 0))
            if i == 0:
                taus[m], first[m] = tau, info
            best[m] = min(best.get(m, math.inf), info["integrate_s"])
    return taus, best, first


def _threads():
    try:
        import numba
        return int(numba.get_num_threads())
    except Exception:               # numba missing: the NumPy fallback runs on one thread
        return 1


def figure(tau_dda, tau_q, rel, texts):
    """The demo's picture: (H, W, 3) in [0, 1]. DDA | Q-Net (one tau scale, its colour bar) |
    relative error (its colour bar), a caption above each panel and the figures below."""
    from .metrics import colormap
    from .plot import colorbar, image_row

    tmax = max(float(tau_dda.max()), float(tau_q.max()), 1e-6)
    emax = max(float(np.percentile(rel, 99.9)), 1e-4)
    h = tau_dda.shape[0]
    panels = [colormap(tau_dda, 0.0, tmax, "viridis"), colormap(tau_q, 0.0, tmax, "viridis"),
              colorbar(h, 0.0, tmax, "optical depth tau", "viridis"),
              colormap(rel, 0.0, emax, "magma"),
              colorbar(h, 0.0, emax, "relative error", "magma")]
    captions = [texts["dda"], texts["qnet"], "", texts["error"], ""]
    return image_row(panels, captions, title=texts["title"], footer=texts["footer"])


def _table(rows, head):
    widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    line = lambda r: "  ".join(str(v).rjust(w) if i else str(v).ljust(w) for i, (v, w) in enumerate(zip(r, widths)))
    return "\n".join([line(head), "  ".join("-" * w for w in widths), *map(line, rows)])


def run(args, load_input, volume_summary, fit_closing):
    """The ``demo`` sub-command (see the module docstring); returns the JSON summary.

    ``load_input``, ``volume_summary``, ``fit_closing``: the CLI's readers and sentences
    (:mod:`.cli`, passed in so that this module does not import the CLI that registers it)."""
    from .io.camera import CameraSpec
    from .io.imageio import exr_bytes, png_bytes
    from .io.outputs import Outputs
    from .metrics import error_maps, summary
    from .render import check_renderable

    t0 = time.perf_counter()
    source = args.input or SAMPLE
    if not os.path.exists(source):
        where = "" if args.input else " (the bundled sample, in a source checkout)"
        raise QNetError(f"The demo's input {source!r}{where} does not exist; give a baked .blend as INPUT.")
    if os.path.splitext(source)[1].lower() != ".blend":
        raise QNetError(f"The demo renders a .blend's smoke through its camera, not {source!r}; give a .blend.")
    frame = args.frame if args.frame is not None else (SAMPLE_FRAME if not args.input else None)
    vol, cam_dict, info = load_input(source, frame, args.domain)
    frame = info["frame"]
    if cam_dict is None:
        raise QNetError(f"{source!r} has no active camera; add one to the scene (the demo renders its view).")
    camera = CameraSpec.from_dict(cam_dict)
    check_renderable(vol, False, camera)
    size = args.resolution or demo_size(camera.image_size())
    if size[1] < MIN_PICTURE_HEIGHT:
        raise QNetError(f"The demo's picture needs an image at least {MIN_PICTURE_HEIGHT} pixels high (its colour "
                        f"bars), not {size[0]}x{size[1]}; give a larger --resolution.")

    stem = os.path.join(args.out, _stem(source, frame))
    paths = {"dda": stem + "_tau_dda.exr", "qnet": stem + "_tau_qnet.exr", "png": stem + "_demo.png"}
    model_path = stem + "_model.npz"
    out = Outputs({"input": source})
    for role, p in paths.items():
        out.plan(p, f"demo {role} output")
    out.plan(model_path, "demo model")

    settings = fit_settings(args)
    key = model_key(vol, settings)
    proxy, why = (None, "--refit") if args.refit else cached_model(model_path, key, vol, frame)
    reused = proxy is not None
    if reused:
        fit_s = float(proxy.meta["demo"]["fit_seconds"])
        print(f"demo: reusing {model_path} ({why}; fitted in {fit_s:.1f} s)", file=sys.stderr, flush=True)
    else:
        from .fitting.train import fit

        print(f"demo: fitting a proxy in auto mode, at most {args.seconds:g} s ({why})", file=sys.stderr, flush=True)
        vol.meta.setdefault("source", os.path.abspath(source))
        t_fit = time.perf_counter()
        proxy = fit(vol, neurons="auto", bricks="auto", seconds=args.seconds, target_rmse=args.target_rmse,
                    device=args.device, seed=args.seed, max_floats=args.max_floats)
        fit_s = time.perf_counter() - t_fit
        proxy.meta.update({"source": os.path.abspath(source), "frame": frame, "grid": "density",
                           "demo": {"key": key, "fit_seconds": fit_s, "settings": settings}})
        print(f"demo: {fit_closing(proxy, vol)}", file=sys.stderr, flush=True)

    print(f"demo: rendering {size[0]}x{size[1]} (DDA and Q-Net, best of {args.repeats})", file=sys.stderr, flush=True)
    taus, best, first = _time_methods(vol, proxy, camera, size, args.repeats)
    figs = summary(taus["qnet"], taus["dda"])
    rel = error_maps(taus["qnet"], taus["dda"], slack=SLACK)["relative_error"]
    floats, voxels = int(proxy.n_floats()), int(vol.density.size)
    ms = {m: 1000.0 * s for m, s in best.items()}
    mre, p99 = figs[f"mre_{SLACK:g}"], figs["T_err_p99"]
    name = os.path.splitext(os.path.basename(source))[0]
    texts = {
        "title": f"{name} frame {frame}: optical depth through the scene camera, {size[0]}x{size[1]}, "
                 f"{_threads()} threads",
        "dda": f"exact trilinear DDA  {ms['dda']:.1f} ms",
        "qnet": f"Q-Net proxy  {ms['qnet']:.1f} ms",
        "error": f"relative error |dtau|/(tau+{SLACK:g})",
        "footer": f"MRE({SLACK:g}) {mre:.4f}    transmittance error p99 {p99:.4f}    fit {fit_s:.1f} s"
                  f"{' (reused)' if reused else ''}    model {floats} floats vs {voxels} voxels "
                  f"({voxels / max(floats, 1):.0f}x fewer)",
    }
    image = figure(taus["dda"], taus["qnet"], rel, texts)
    with out:
        out.stage(paths["dda"], exr_bytes({"Y": taus["dda"].astype(np.float32)}))
        out.stage(paths["qnet"], exr_bytes({"Y": taus["qnet"].astype(np.float32)}))
        out.stage(paths["png"], png_bytes(image))
        if not reused:
            out.stage(model_path, proxy.to_bytes())
        out.commit()

    rows = [["exact trilinear DDA", "-", f"{ms['dda']:.1f}", "0", "0", f"{voxels}", "1x"],
            ["Q-Net (auto)", f"{fit_s:.1f}" + (" (reused)" if reused else ""), f"{ms['qnet']:.1f}", f"{mre:.4f}",
             f"{p99:.4f}", f"{floats}", f"{voxels / max(floats, 1):.1f}x fewer"]]
    table = _table(rows, ["method", "fit s", "render ms", f"MRE({SLACK:g})", "T err p99", "floats", "vs voxels"])
    result = {
        "input": source, **info, "volume": volume_summary(vol), "resolution": list(size), "threads": _threads(),
        "model": {"path": model_path, "reused": reused, "key": key, "fit_seconds": fit_s, "floats": floats,
                  "voxels": voxels, "nets": len(proxy.nets), "target_met": proxy.meta.get("target_met")},
        "render_ms": ms, "kernel_load_ms": {m: 1000.0 * first[m]["warmup_s"] for m in first},
        "repeats": int(args.repeats), "speedup_qnet_vs_dda": best["dda"] / max(best["qnet"], 1e-12),
        "metrics": figs, "table": table,
        "outputs": [paths["dda"], paths["qnet"], paths["png"], *([] if reused else [model_path])],
        "seconds": time.perf_counter() - t0,
    }
    if not args.json:
        print(f"\n{texts['title']}\n{table}\n\nkernel load (first call, not in the frame times): "
              + ", ".join(f"{m} {v:.0f} ms" for m, v in result["kernel_load_ms"].items())
              + f"\npicture: {paths['png']}\n")
    return result


def add_parser(sub, number, resolution, func):
    """Register ``demo`` on the CLI's sub-parsers (``number``/``resolution``: the CLI's argument types;
    ``func(args)``: what runs it)."""
    sp = sub.add_parser("demo", help="fit, render DDA and Q-Net side by side, and print the figures (the bundled "
                                     "sample by default)")
    sp.add_argument("input", nargs="?", help="a baked .blend (default: samples/plume/plume.blend, frame 40)")
    sp.add_argument("--frame", type=int, help="frame to read (default 40 for the sample, else the file's current)")
    sp.add_argument("--domain", help="smoke domain object name (default: the active or first domain)")
    sp.add_argument("--out", default="out", help="folder for the EXRs, the PNG and the model (default out/)")
    sp.add_argument("--seconds", type=number("--seconds"), default=60.0, help="fit budget in seconds (default 60)")
    sp.add_argument("--target-rmse", type=number("--target-rmse"), default=None,
                    help="density RMSE to reach (default 3 %% of the peak density)")
    sp.add_argument("--max-floats", type=number("--max-floats", whole=True), default=None,
                    help="most floats the model may store (default voxels / 10)")
    sp.add_argument("--seed", type=number("--seed", positive=False, whole=True), default=0)
    sp.add_argument("--device", default="cpu", help="fit on cpu or cuda")
    sp.add_argument("--resolution", type=resolution,
                    help="image size (default: the camera's, scaled to at least 640x480)")
    sp.add_argument("--repeats", type=number("--repeats", whole=True), default=3,
                    help="frames timed per method, the best one reported (default 3)")
    sp.add_argument("--refit", action="store_true", help="fit again even when an earlier model matches")
    sp.add_argument("--json", action="store_true", help="print the JSON summary instead of the table")
    sp.set_defaults(func=func)
    return sp
