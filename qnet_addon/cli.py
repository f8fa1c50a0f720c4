"""``python -m qnet_addon``: headless access to the core.

Sub-commands::

    export-volume  INPUT -o volume.npz      (.blend + domain + frame, or .vdb + grid)
    export-camera  FILE.blend -o camera.json
    render         INPUT -o tau.exr|tau.npy  (camera from the .blend or --camera-json)
                   --method dda|qnet|both|... [--model model.npz] [--backend NAME|METHOD=NAME]
    fit            INPUT -o model.npz [--neurons N|auto] [--bricks B|auto] [--seconds S] [--frames A-B]
    demo           [FILE.blend] [--out out/]  (fit, render DDA and Q-Net, one side-by-side PNG, a table)
    sequence       FILE.blend|CACHE_DIR --frames A-B -o DIR [fit and render options] [--scheduler ADDR]
                   (fit and render a frame range on Dask: a local cluster unless given an address)

Errors are reported as one sentence on stderr with exit status 2; nothing is
written unless the command succeeds.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import threading
import time

import numpy as np

from . import integrators
from ._version import __version__
from .errors import QNetError, describe

#: Bytes the in-process render makes per pixel (rays, clip ranges, tau, steps, the image bytes)
#: for one method, and for --method both (two images, the error maps and the previews).
RENDER_BYTES_PER_PIXEL = {"one": 200, "both": 480}


class _UsageError(QNetError):
    """A command line argparse cannot read."""


class _Parser(argparse.ArgumentParser):
    """argparse, with its usage errors as one sentence (``error: ...``, exit status 2) like every other."""

    def error(self, message):
        raise _UsageError(f"{message} (see `{self.prog} --help`).")


def _resolution(text):
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--resolution must look like 320x240, got {text!r}") from None


def _number(option, positive=True, finite=True, whole=False):
    """An argparse type: a number, refused (with the option's name) when NaN, infinite or not positive."""
    def parse(text):
        try:
            v = int(text) if whole else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{option} takes {'a whole number' if whole else 'a number'}, "
                                             f"got {text!r}") from None
        if finite and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{option} must be a finite{' positive' if positive else ''} "
                                             f"number, got {text!r}")
        if positive and not v > 0:
            raise argparse.ArgumentTypeError(f"{option} must be a positive number, got {text!r}")
        return v
    parse.__name__ = option
    return parse


def load_input(path, frame=None, domain=None, grid="density", camera=None):
    """A Volume and (when the input carries one) a camera dict from a .npz, .vdb or .blend."""
    from .io.volume import Volume

    ext = os.path.splitext(path)[1].lower()
    if not os.path.exists(path):
        raise QNetError(f"The input {path!r} does not exist; check the path.")
    if ext == ".npz":
        return Volume.load(path), None, {}
    if ext == ".vdb":
        return Volume.from_vdb(path, grid), None, {}
    if ext == ".blend":
        from .io.blend import extract
        from .io.mantaflow import DomainSpec, load_domain_volume

        scene = extract(path, frame=frame, domain=domain, camera=camera)
        spec = DomainSpec.from_dict(scene["domain"])
        if grid not in ("density", None):
            raise QNetError(f"Only the density grid of a smoke domain is rendered by Blender; drop --grid {grid!r} for .blend inputs.")
        vol = load_domain_volume(spec, scene["frame"])
        return vol, scene["camera"], {"frame": scene["frame"], "domain": spec.name, "blender": scene["blender_version"]}
    raise QNetError(f"Unsupported input {path!r}; give a .blend, a .vdb or a volume .npz.")


def volume_summary(vol):
    d = vol.density
    corners = vol.world_corners()
    return {
        "shape": list(d.shape), "voxels": int(d.size), "active_voxels": int(np.count_nonzero(d)),
        "bytes": int(d.nbytes), "max": float(d.max()) if d.size else 0.0,
        "voxel_size": vol.voxel_size.tolist(),
        "bounds_world": [corners.min(axis=0).tolist(), corners.max(axis=0).tolist()],
    }


def _image_writer(path, tau):
    """What :meth:`Outputs.stage` writes for a tau image at ``path`` (.exr channel Y, or .npy float32)."""
    from .io.imageio import exr_bytes

    if os.path.splitext(path)[1].lower() == ".exr":
        return exr_bytes({"Y": tau.astype(np.float32)})
    return lambda f: np.save(f, tau.astype(np.float32))


def _outputs(args, *inputs):
    """The command's :class:`Outputs`, knowing every input path it reads (none may be overwritten)."""
    from .io.outputs import Outputs

    named = {"input": getattr(args, "input", None)}
    for opt in inputs:
        named[opt] = getattr(args, opt.lstrip("-").replace("-", "_"), None)
    return Outputs(named)


def cmd_export_volume(args):
    t0 = time.perf_counter()
    out = _outputs(args)
    out.plan(args.output, "output", (".npz",))
    vol, _, info = load_input(args.input, args.frame, args.domain, args.grid)
    with out:
        out.stage(args.output, vol.write_to)
        out.commit()
    return {"output": args.output, "volume": volume_summary(vol), **info, "seconds": time.perf_counter() - t0}


def cmd_export_camera(args):
    from .io.blend import extract
    from .io.camera import CameraSpec

    out = _outputs(args)
    out.plan(args.output, "output", (".json",))
    if os.path.splitext(args.input)[1].lower() != ".blend":
        raise QNetError(f"export-camera reads a .blend's camera, not {args.input!r}; give a .blend file.")
    scene = extract(args.input, frame=args.frame, camera=args.camera)
    cam = CameraSpec.from_dict(scene["camera"])
    # the source lets `render x.vdb --camera-json` warn that a .vdb lacks the .blend's domain placement
    data = {**cam.to_dict(), "source": {"blend": os.path.abspath(args.input), "frame": scene.get("frame")}}
    with out:
        out.stage(args.output, (json.dumps(data, indent=1) + "\n").encode("utf-8"))
        out.commit()
    return {"output": args.output, "camera": cam.to_dict()}


def _bricks(text):
    if text is None or text == "auto":
        return text
    try:
        parts = [int(v) for v in text.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) in (1, 3) and min(parts) >= 1:
        return parts[0] if len(parts) == 1 else tuple(parts)
    raise argparse.ArgumentTypeError(f"--bricks must be N, NxNxN (whole numbers of 1 or more) or auto, got {text!r}")


def _neurons(text):
    if text == "auto":
        return text
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"--neurons must be a whole number of 1 or more, or auto, got {text!r}")
    return n


def _frame_range(text):
    """'30-40' or '30' -> [30, ..., 40]."""
    try:
        parts = [int(v) for v in str(text).split("-")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or parts[0] > parts[1] or parts[0] < 0:
        raise QNetError(f"--frames takes FIRST-LAST (e.g. 30-40), got {text!r}.")
    return list(range(parts[0], parts[1] + 1))


def _fit_progress(args):
    last = [0.0]

    def progress(p):
        now = time.perf_counter()
        if not args.quiet and now - last[0] > 1.0:
            last[0] = now
            rmse = p.get("rmse")
            shown = f"{rmse:.4g}" if isinstance(rmse, (int, float)) else "-"
            tag = f" frame {p['frame']} ({p['frame_index']} of {p['frames']})" if "frames" in p else ""
            print(f"fit{tag}: {p.get('stage', '')} it {p.get('iteration', 0)} rmse {shown} "
                  f"elapsed {p.get('elapsed', 0):.1f}s eta {p.get('eta', 0) or 0:.1f}s", file=sys.stderr, flush=True)
    return progress


def _fit_kwargs(args):
    """``fitting.train.fit`` keyword arguments from the CLI's settings (auto unless --neurons/--bricks say otherwise)."""
    neurons, bricks = args.neurons, args.bricks
    if neurons is None and bricks is None:
        neurons = bricks = "auto"
    return dict(neurons=neurons if neurons is not None else "auto", bricks=bricks, seconds=args.seconds,
                target_rmse=args.target_rmse, device=args.device, seed=args.seed, max_floats=args.max_floats,
                whole_budget=bool(getattr(args, "whole_budget", False)))


def _fit_volume(vol, args, progress):
    """One fit with the CLI's settings; (proxy, fit seconds)."""
    from .fitting.train import fit

    t_fit = time.perf_counter()
    proxy = fit(vol, progress=progress, **_fit_kwargs(args))
    return proxy, time.perf_counter() - t_fit


def _model_figures(proxy, vol, fit_seconds):
    return {"floats": int(proxy.n_floats()), "voxels": int(vol.density.size), "nets": len(proxy.nets),
            "training": proxy.meta.get("training"), "neurons": proxy.meta.get("neurons"),
            "bricks": proxy.meta.get("bricks"), "method": proxy.meta.get("method"),
            "render_cost": proxy.meta.get("render_cost"), "fit_seconds": fit_seconds,
            "target_rmse": proxy.meta.get("target_rmse"), "target_met": proxy.meta.get("target_met")}


def _save_model(model, path, out):
    """Write the fitted ``model`` to ``path`` (planned in ``out``); if that fails at the end, the fit is
    not lost: it is written beside the target (or in the temp folder) and the sentence says where."""
    from .io.outputs import save_elsewhere

    data = model.to_bytes()
    try:
        with out:
            out.stage(path, data)
            out.commit()
    except QNetError as exc:
        saved = save_elsewhere(data, path)
        if saved is None:
            raise QNetError(f"{str(exc).rstrip('.')}, and no other folder could take the fitted model either; "
                            "free some disk space and fit again.") from None
        raise QNetError(f"{str(exc).rstrip('.')}; the fitted model was saved to {saved!r} instead — move it "
                        f"to {path!r} (or render with --model {saved}).") from None


def _plan_fit(args):
    """The fit's output, checked before any work; an input may not be overwritten."""
    out = _outputs(args)
    out.plan(args.output, "output", (".npz",))
    return out


def cmd_fit(args):
    t0 = time.perf_counter()
    out = _plan_fit(args)
    if args.frames:
        return _fit_frames(args, t0, out)
    vol, _, info = load_input(args.input, args.frame, args.domain, args.grid)
    from .render import check_renderable
    check_renderable(vol)
    vol.meta.setdefault("source", os.path.abspath(args.input))
    proxy, fit_seconds = _fit_volume(vol, args, _fit_progress(args))
    proxy.meta.update({"source": os.path.abspath(args.input), "frame": info.get("frame", vol.meta.get("frame")),
                       "grid": vol.meta.get("grid", args.grid)})
    _save_model(proxy, args.output, out)
    closing = _fit_closing(proxy, vol)
    if not args.quiet or proxy.meta.get("target_met") is False:
        print(f"fit: {closing}", file=sys.stderr, flush=True)
    return {"output": args.output, "volume": volume_summary(vol), **info,
            "model": _model_figures(proxy, vol, fit_seconds), "closing": closing,
            "seconds": time.perf_counter() - t0}


def _fit_frames(args, t0, out):
    """``fit --frames A-B``: every frame of a baked .blend, each warm-started from
    the previous frame's proxy (:func:`fitting.sequence.fit_frames`), saved as one
    proxy sequence.  A frame that cannot be read is said on stderr and in the JSON."""
    from .fitting.sequence import FITTED_COLD, fit_frames
    from .io.blend import extract
    from .io.mantaflow import DomainSpec

    frames = _frame_range(args.frames)
    if os.path.splitext(args.input)[1].lower() != ".blend":
        raise QNetError("--frames needs a .blend input (a baked smoke domain); a .npz or .vdb holds one frame.")
    if args.frame is not None:
        raise QNetError("Give either --frame or --frames, not both.")
    if not os.path.exists(args.input):
        raise QNetError(f"The input {args.input!r} does not exist; check the path.")
    scene = extract(args.input, frame=frames[0], domain=args.domain)
    spec = DomainSpec.from_dict(scene["domain"])
    rows = []

    def on_frame(row, proxy, vol):
        if proxy is None:
            print(f"fit frame {row['frame']}: NOT FITTED: {row['error']}", file=sys.stderr, flush=True)
            rows.append(row)
            return
        closing = _fit_closing(proxy, vol)
        if row.get("warm_start_kept") is False:
            closing += f" ({FITTED_COLD[0].upper()}{FITTED_COLD[1:]}.)"
        if not args.quiet or proxy.meta.get("target_met") is False:
            print(f"fit frame {row['frame']}: {closing}", file=sys.stderr, flush=True)
        rows.append({"frame": row["frame"], **_model_figures(proxy, vol, row["seconds"]),
                     "warm_started": row["warm_started"], "warm_start_kept": row.get("warm_start_kept"),
                     "closing": closing})

    source = os.path.abspath(args.input)
    result = fit_frames(spec, frames, _fit_kwargs(args), progress=_fit_progress(args), meta={"source": source},
                        on_frame=on_frame)
    _save_model(result.sequence, args.output, out)
    missed = [r["frame"] for r in rows if r.get("target_met") is False]
    return {"output": args.output, "frames": rows, "frames_missed_target": missed,
            "frames_failed": [{"frame": r["frame"], "error": r["error"]} for r in result.failed],
            "seconds": time.perf_counter() - t0}


def _fit_closing(proxy, vol):
    """One sentence on what the fit reached, the target and a shortfall (never silent)."""
    m = proxy.meta
    t = m.get("training") or {}
    peak = max(float(t.get("max_density") or 0.0), 1e-30)
    rmse = float(t.get("rmse", float("nan")))
    size = (f"{proxy.n_floats()} floats ({vol.density.size / max(proxy.n_floats(), 1):.1f}x fewer than the "
            f"{vol.density.size} voxels), {m.get('render_cost', 0):.1f} units per ray, {m.get('seconds', 0):.1f} s")
    a = m.get("auto_search") or {}
    if a.get("brick_edge"):
        trial = a.get("coarse_trial") or {}
        size += f", bricks of {a['brick_edge']} voxels" + (
            f" (a coarser lattice than {trial['first_brick_edge']}, fewer cells per ray)" if trial.get("kept") else "")
    target = m.get("target_rmse")
    if target is None:
        return f"density RMSE {rmse:.4g} ({100 * rmse / peak:.2f} % of peak), {size}."
    head = (f"density RMSE {rmse:.4g} ({100 * rmse / peak:.2f} % of peak) against the target {target:.4g} "
            f"({100 * target / peak:.2f} %)")
    if m.get("target_met"):
        return f"{head}: met; {size}."
    from .fitting.train import shortfall
    cause, remedy = shortfall(m)          # (target_met is False here: shortfall always has a reason)
    flags = {"more time": "more time (--seconds)", "more floats": "more floats (--max-floats)",
             "a larger target error": "a larger target error (--target-rmse)"}
    for k, v in flags.items():
        remedy = remedy.replace(k, v)
    return f"{head}: TARGET MISSED: {cause}; {size}. To meet it, {remedy}."


def _suffixed(path, tag):
    stem, ext = os.path.splitext(path)
    return f"{stem}_{tag}{ext}"


def _backend(values):
    """``--backend numba`` (every method) or ``--backend dda=numba --backend qnet=torch``."""
    if not values:
        return None
    plain = [v for v in values if "=" not in v]
    if plain and len(values) > 1:
        raise QNetError("Give --backend once as a name, or once per method as METHOD=NAME (e.g. dda=numba).")
    if plain:
        return plain[0]
    return dict(v.split("=", 1) for v in values)


def _render_outputs(args, both):
    """Every file the render writes, checked before the work: {tau path: key}, preview paths, Outputs."""
    out = _outputs(args, "--camera-json", "--model")
    exts = (".exr", ".npy")
    if both:
        taus = {_suffixed(args.output, tag): tag for tag in ("qnet", "dda", "relerr", "Terr")}
        if os.path.splitext(args.output)[1].lower() not in exts:
            out.plan(args.output, "output", exts)        # the sentence about the extension
    else:
        taus = {args.output: "tau"}
    for path in taus:
        out.plan(path, "output" if path == args.output else "--method both output", exts)
    previews = []
    if args.preview:
        previews.append(out.plan(args.preview, "--preview", (".png",)))
        if both:
            previews.append(out.plan(_suffixed(args.preview, "error"), "--preview's error map", (".png",)))
    return taus, previews, out


def _render_size(args, camera, both):
    """The image size (W, H) to render (None: the camera's own), checked against the memory it needs."""
    from .limits import check_image_size

    resolution = args.resolution
    if resolution is None and args.percentage is not None:
        w, h = camera.image_size()
        resolution = (round(w * args.percentage / 100), round(h * args.percentage / 100))
        if min(resolution) < 1:
            raise QNetError(f"--percentage {args.percentage:g} of the camera's {w}x{h} pixels gives a "
                            f"{resolution[0]}x{resolution[1]} image; use a larger percentage.")
    w, h = resolution if resolution is not None else camera.image_size()
    check_image_size(w, h, RENDER_BYTES_PER_PIXEL["both" if both else "one"],
                     "render at a lower --resolution or --percentage")
    return resolution


def _blend_of_camera(path):
    """The .blend a camera JSON was exported from (its ``source``), or None."""
    try:
        with open(path, encoding="utf-8") as fh:
            src = json.load(fh).get("source")
    except (OSError, ValueError, AttributeError):
        return None
    return src.get("blend") if isinstance(src, dict) else None


def vdb_placement_warning(input_path, camera_json):
    """The warning for a .vdb rendered through a camera exported from a .blend, or None.

    A .vdb holds a grid in its own index space (a Mantaflow cache file: the domain's
    local space), not the domain object's world matrix, which only the .blend knows;
    through that .blend's camera the smoke is drawn off its place (the sample's plume:
    about 200 px off and smaller) with nothing else to show it."""
    if os.path.splitext(input_path)[1].lower() != ".vdb" or not camera_json:
        return None
    blend = _blend_of_camera(camera_json)
    if blend is None:
        return None
    return (f"{input_path} has no smoke domain's placement, but the camera comes from {blend}: the smoke is "
            "likely drawn away from where Blender shows it; render the .blend itself (or `export-volume` the "
            ".blend) to place the smoke as Blender does.")


@contextlib.contextmanager
def _compile_note(chosen, after_s=2.0):
    """While the render runs: if its compiled kernels are not in the cache and it is still running
    after ``after_s``, say on stderr that the first render compiles them.  Only on a terminal: a
    log or a caller reading stderr gets the one-sentence errors alone."""
    from .jit import COMPILING
    timer = None
    tty = getattr(sys.stderr, "isatty", lambda: False)()
    if tty and integrators.pending_compiles(chosen.values()):
        timer = threading.Timer(after_s, lambda: print(f"{COMPILING}...", file=sys.stderr, flush=True))
        timer.daemon = True
        timer.start()
    try:
        yield
    finally:
        if timer is not None:
            timer.cancel()


def cmd_render(args):
    from .io.camera import CameraSpec
    from .io.imageio import png_bytes, transmittance_preview
    from .limits import check_image_size
    from .render import check_renderable, render_both, render_method

    t0 = time.perf_counter()
    both = args.method in integrators.ALIASES
    taus_out, previews, out = _render_outputs(args, both)
    integrators.density_multiplier_value(args.density_multiplier)
    if args.resolution is not None:
        check_image_size(*args.resolution, RENDER_BYTES_PER_PIXEL["both" if both else "one"],
                         "render at a lower --resolution")
    chosen = integrators.resolve(integrators.expand_methods(args.method), _backend(args.backend))
    needs_model = any(e.source == "proxy" for e in chosen.values())
    if needs_model and not args.model:
        raise QNetError(f"--method {args.method} needs --model MODEL.npz; fit one with `python -m qnet_addon fit`.")
    if args.model and not needs_model:
        raise QNetError(f"--model is only used with a method that renders a fitted model, not --method {args.method}.")
    camera = CameraSpec.from_json(args.camera_json) if args.camera_json else None
    vol, cam_dict, info = load_input(args.input, args.frame, args.domain, args.grid, args.camera)
    warning = vdb_placement_warning(args.input, args.camera_json)
    if warning:
        print(f"warning: {warning}", file=sys.stderr, flush=True)
    if camera is None:
        if cam_dict is None:
            raise QNetError("No camera: give --camera-json CAMERA.json (see `export-camera`) or render a .blend "
                            "that has an active camera.")
        camera = CameraSpec.from_dict(cam_dict)
    resolution = _render_size(args, camera, both)
    proxy = None
    frame = info.get("frame", args.frame)
    if needs_model:
        from .proxy import ProxySequence, load_model
        proxy = load_model(args.model)
        if isinstance(proxy, ProxySequence):
            if frame is None:
                raise QNetError(f"{args.model!r} is a proxy sequence of frames {proxy.frame_range_text()}; "
                                "give --frame to pick one.")
            proxy = proxy.proxy_for(frame)
        proxy.check_matches(vol, frame)
    t1 = time.perf_counter()
    with _compile_note(chosen):
        images = {}
        if not both:
            (entry,) = chosen.values()
            if entry.source == "proxy":
                check_renderable(vol, args.allow_inside, camera, entry.field())
            tau, rinfo = render_method(entry.method, vol if entry.source == "volume" else proxy, camera,
                                       args.interpolation, args.density_multiplier, resolution,
                                       allow_inside=args.allow_inside, backend=entry.backend)
            images[args.output] = tau
            shown = tau
        else:
            taus, maps, rinfo = render_both(vol, proxy, camera, args.interpolation, args.density_multiplier,
                                            resolution, allow_inside=args.allow_inside, slack=args.slack,
                                            backend={m: e.backend for m, e in chosen.items()})
            pick = {"qnet": taus["qnet"], "dda": taus["dda"], "relerr": maps["relative_error"],
                    "Terr": maps["T_error"]}
            for path, tag in taus_out.items():
                images[path] = pick[tag]
            shown = taus["qnet"]
    t2 = time.perf_counter()
    with out:
        for path, img in images.items():
            out.stage(path, _image_writer(path, img))
        if previews:
            out.stage(previews[0], png_bytes(transmittance_preview(shown)))
        if len(previews) > 1:
            from .metrics import colormap, overlay
            rel = maps["relative_error"]
            heat = overlay(transmittance_preview(taus["dda"]), colormap(rel, 0.0, max(float(rel.max()), 1e-6), "magma"),
                           alpha=np.clip(rel / max(float(rel.max()), 1e-6), 0.0, 1.0) * 0.8)
            out.stage(previews[1], png_bytes(heat))
        out.commit()
    outputs = [*images, *previews]
    t3 = time.perf_counter()
    return {"input": args.input, **info, "volume": volume_summary(vol), "render": rinfo, "outputs": outputs,
            **({"warnings": [warning]} if warning else {}),
            "timings": {"load_s": t1 - t0, "render_s": t2 - t1, "write_s": t3 - t2, "total_s": t3 - t0}}


def build_parser():
    p = _Parser(prog="python -m qnet_addon", description="Q-Net Optical Depth core: exact and neural optical depth through smoke.")
    p.add_argument("--version", action="version", version=f"qnet_addon {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp):
        sp.add_argument("input", help=".blend (smoke domain), .vdb or volume .npz")
        sp.add_argument("--frame", type=int, help="frame to read (.blend inputs; default: the file's current frame)")
        sp.add_argument("--domain", help="smoke domain object name (.blend; default: the active or first domain)")
        sp.add_argument("--grid", default="density", help="grid name for .vdb inputs (default: density)")
        sp.add_argument("--json", action="store_true", help="print a JSON summary with timings on stdout")

    sp = sub.add_parser("export-volume", help="write a volume .npz (keys density, index_to_world)")
    common(sp)
    sp.add_argument("-o", "--output", required=True)
    sp.set_defaults(func=cmd_export_volume)

    sp = sub.add_parser("export-camera", help="write a .blend's camera as a JSON spec")
    sp.add_argument("input")
    sp.add_argument("--frame", type=int)
    sp.add_argument("--camera", help="camera object name (default: the scene camera)")
    sp.add_argument("--json", action="store_true")
    sp.add_argument("-o", "--output", required=True)
    sp.set_defaults(func=cmd_export_camera)

    sp = sub.add_parser("render", help="render per-pixel optical depth to .exr or .npy")
    common(sp)
    sp.add_argument("-o", "--output", required=True, help="tau image: .exr (channel Y) or .npy (float32, row 0 = top)")
    sp.add_argument("--camera-json", help="camera spec JSON (default: the .blend's scene camera)")
    sp.add_argument("--camera", help="camera object name in the .blend")
    sp.add_argument("--method", default="dda", choices=[*integrators.methods(), *integrators.ALIASES],
                    help="integrator (default dda; both: dda and qnet side by side, with error maps)")
    sp.add_argument("--backend", action="append", metavar="NAME|METHOD=NAME",
                    help="backend of the method (default: the best available here), e.g. numpy, or "
                         "dda=numba with --method both; repeat for several methods")
    sp.add_argument("--interpolation", default=None, choices=integrators.fields_of("volume"),
                    help=f"voxel interpretation (default {integrators.DEFAULT_FIELD}: what Blender renders)")
    sp.add_argument("--resolution", type=_resolution, help="override the image size, e.g. 320x240")
    sp.add_argument("--percentage", type=_number("--percentage"),
                    help="scale the camera's own resolution by this percentage")
    sp.add_argument("--density-multiplier", type=_number("--density-multiplier", positive=False, finite=False),
                    default=1.0)
    sp.add_argument("--preview", help="also write a PNG preview of the transmittance exp(-tau)")
    sp.add_argument("--allow-inside", action="store_true", help="allow a camera inside the volume's bounds")
    sp.add_argument("--model", help="Q-Net proxy .npz (from `fit`) for --method qnet|both")
    sp.add_argument("--slack", type=_number("--slack"), default=0.1, help="slack of the relative-error map (default 0.1)")
    sp.set_defaults(func=cmd_render)

    sp = sub.add_parser("fit", help="fit a Q-Net density proxy to a volume and save it as .npz")
    common(sp)
    sp.add_argument("-o", "--output", required=True, help="model .npz")
    sp.add_argument("--neurons", type=_neurons, default=None,
                    help="hidden units per net, or auto (default auto; per brick in auto mode)")
    sp.add_argument("--bricks", type=_bricks, default=None,
                    help="N, NxNxN or auto (default auto; 1 = one net)")
    sp.add_argument("--seconds", type=_number("--seconds"), default=60.0, help="time budget, kept within 10 %% (default 60)")
    sp.add_argument("--target-rmse", type=_number("--target-rmse"), default=None,
                    help="density RMSE to reach (default in auto mode: 3 %% of the peak density)")
    sp.add_argument("--frames", help="FIRST-LAST: fit every frame of a .blend (each warm-started from the one "
                                     "before) into one proxy sequence file")
    sp.add_argument("--max-floats", type=_number("--max-floats", whole=True), default=None,
                    help="auto mode: most floats the model may store (default voxels / 10)")
    sp.add_argument("--whole-budget", action="store_true",
                    help="auto mode: at the float cap, train on to the end of --seconds even once the target is "
                         "out of reach (by default the fit stops there and says so)")
    sp.add_argument("--device", default="cpu", help="cpu or cuda")
    sp.add_argument("--seed", type=_number("--seed", positive=False, whole=True), default=0)
    sp.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    sp.set_defaults(func=cmd_fit)

    from . import demo
    demo.add_parser(sub, _number, _resolution, lambda a: demo.run(a, load_input, volume_summary, _fit_closing))
    _sequence_parser(sub)
    return p


def _one_line(exc):
    """The error's sentence on one line (a message never spans lines on stderr)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bench"]:
        print("error: the speed-against-error report is not part of the core (it needs the repository's "
              "samples/); run `python bench/report.py --help` from a source checkout.", file=sys.stderr)
        return 2
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        result = args.func(args)
    except QNetError as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted; nothing was written.", file=sys.stderr)
        return 130
    except MemoryError:
        print("error: this machine ran out of memory; nothing was written — use a smaller input, resolution "
              "or model.", file=sys.stderr)
        return 2
    except OSError as exc:
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"error: {exc.strerror or describe(exc)}{where}; nothing was written.", file=sys.stderr)
        return 2
    status = result.pop("exit_status", 0) if isinstance(result, dict) else 0
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        # a .blend's domain and frame are named: the one read when --domain was not given
        read = f" (frame {result['frame']} of {result['domain']!r})" if result.get("domain") and "frame" in result \
            else ""
        for out in result.get("outputs", [result.get("output")]):
            if out:
                print(f"wrote {out}{read}")
    return status


# --------------------------------------------------------------------------- sequence
def _sequence_parser(sub):
    sp = sub.add_parser("sequence", help="fit and render a frame range on Dask (a local cluster unless "
                                         "--scheduler names one): per-frame models, tau EXRs, error maps")
    sp.add_argument("input", help=".blend (smoke domain and camera), a baked cache folder (then give "
                                  "--camera-json to render), or a scene .json {domain, camera}")
    sp.add_argument("--frames", required=True, help="FIRST-LAST, e.g. 1-250")
    sp.add_argument("-o", "--output", required=True, help="output folder (made if missing)")
    sp.add_argument("--domain", help="smoke domain object name (.blend; default: the active or first domain)")
    sp.add_argument("--camera", help="camera object name in the .blend (default: the scene camera)")
    sp.add_argument("--camera-json", help="camera spec JSON (see export-camera)")
    g = sp.add_argument_group("fit (per frame; as `fit`)")
    g.add_argument("--neurons", type=_neurons, default=None, help="hidden units per net, or auto (default auto)")
    g.add_argument("--bricks", type=_bricks, default=None, help="N, NxNxN or auto (default auto)")
    g.add_argument("--seconds", type=_number("--seconds"), default=60.0,
                   help="time budget per frame (default 60)")
    g.add_argument("--target-rmse", type=_number("--target-rmse"), default=None,
                   help="density RMSE to reach, the same for every frame")
    g.add_argument("--target-fraction", type=_number("--target-fraction"), default=None,
                   help="or: each frame's target as this fraction of its own peak (auto mode's default 0.03)")
    g.add_argument("--max-floats", type=_number("--max-floats", whole=True), default=None)
    g.add_argument("--max-iter", type=_number("--max-iter", whole=True), default=None,
                   help="cap on optimiser iterations (with fixed --neurons/--bricks and no target: bit-for-bit "
                        "reproducible fits)")
    g.add_argument("--seed", type=_number("--seed", positive=False, whole=True), default=0)
    g = sp.add_argument_group("render (per frame: Q-Net and the exact DDA, with error maps)")
    g.add_argument("--no-render", action="store_true", help="fit only")
    g.add_argument("--resolution", type=_resolution, help="image size, e.g. 640x360 (default: the camera's)")
    g.add_argument("--percentage", type=_number("--percentage"), help="or: the camera's size scaled by this")
    g.add_argument("--interpolation", default=None, choices=integrators.fields_of("volume"))
    g.add_argument("--density-multiplier", type=_number("--density-multiplier"), default=1.0)
    g.add_argument("--backend", action="append", metavar="NAME|METHOD=NAME")
    g.add_argument("--slack", type=_number("--slack"), default=0.1)
    g = sp.add_argument_group("where it runs")
    g.add_argument("--scheduler", help="a Dask scheduler address, e.g. tcp://host:8786 (default: "
                                       "$DASK_SCHEDULER_ADDRESS, else a local cluster)")
    g.add_argument("--workers", type=_number("--workers", whole=True), default=None,
                   help="local cluster: worker processes (default: one per core)")
    g.add_argument("--chunk", type=_number("--chunk", whole=True), default=None,
                   help="frames per warm-started chain (default: the frames / the workers)")
    g.add_argument("--send-data", action="store_true",
                   help="send each frame's cache files to the workers (when they cannot see the cache's path)")
    g.add_argument("--serial", action="store_true", help="run in this process, without Dask")
    g.add_argument("--restart", action="store_true",
                   help="redo every frame (default: skip frames whose outputs match their inputs)")
    sp.add_argument("--quiet", action="store_true", help="no progress on stderr")
    sp.add_argument("--json", action="store_true", help="print sequence.json on stdout")
    sp.set_defaults(func=cmd_sequence)


def _sequence_inputs(args, first):
    """(DomainSpec dict, camera dict or None, source) of a .blend or a cache folder."""
    from .io.camera import CameraSpec
    from .io.mantaflow import domain_spec_from_cache

    if not os.path.exists(args.input):
        raise QNetError(f"The input {args.input!r} does not exist; check the path.")
    camera = CameraSpec.from_json(args.camera_json).to_dict() if args.camera_json else None
    if os.path.isdir(args.input):
        if args.domain or args.camera:
            raise QNetError("--domain and --camera name objects of a .blend; a cache folder has none.")
        return domain_spec_from_cache(args.input, first).to_dict(), camera, os.path.abspath(args.input)
    ext = os.path.splitext(args.input)[1].lower()
    if ext == ".json":                # a scene file: {"domain": DomainSpec dict, "camera": camera dict or null}
        from .io.mantaflow import DomainSpec

        try:
            with open(args.input, encoding="utf-8") as f:
                scene = json.load(f)
            domain = DomainSpec.from_dict(scene["domain"]).to_dict()
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise QNetError(f"{args.input!r} is not a scene file of a domain and a camera ({type(exc).__name__}: "
                            f"{exc}); give a .blend, a cache folder or such a .json.") from None
        cam = scene.get("camera")
        return domain, camera or (CameraSpec.from_dict(cam).to_dict() if cam else None), \
            scene.get("source") or os.path.abspath(args.input)
    if ext != ".blend":
        raise QNetError(f"sequence reads a .blend, a baked cache folder or a scene .json, not {args.input!r}.")
    from .io.blend import extract

    scene = extract(args.input, frame=first, domain=args.domain, camera=args.camera)
    return scene["domain"], camera or scene.get("camera"), os.path.abspath(args.input)


def cmd_sequence(args):
    from .distributed import make_job, run_sequence, write_proxy_sequence
    from .io.camera import CameraSpec

    frames = _frame_range(args.frames)
    if args.target_rmse is not None and args.target_fraction is not None:
        raise QNetError("Give --target-rmse or --target-fraction, not both.")
    if os.path.exists(args.output) and not os.path.isdir(args.output):
        raise QNetError(f"The output {args.output!r} is a file; give a folder for the sequence.")
    if args.scheduler is not None and not args.scheduler.strip():
        raise QNetError("--scheduler is empty; give the scheduler's address (e.g. tcp://host:8786), or drop "
                        "--scheduler to run on this machine.")
    domain, camera, source = _sequence_inputs(args, frames[0])
    fit_kwargs = _fit_kwargs(argparse.Namespace(**{**vars(args), "device": "cpu"}))
    fit_kwargs["max_iter"] = args.max_iter
    auto = "auto" in (fit_kwargs["neurons"], fit_kwargs["bricks"])
    if args.target_fraction is not None or (auto and args.target_rmse is None):
        fit_kwargs.pop("target_rmse")
        fit_kwargs["target_fraction"] = args.target_fraction or 0.03
    render = None
    if not args.no_render:
        if camera is None:
            raise QNetError("No camera: give --camera-json CAMERA.json, a .blend with an active camera, or "
                            "--no-render to fit only.")
        resolution = _render_size(args, CameraSpec.from_dict(camera), True)
        integrators.density_multiplier_value(args.density_multiplier)
        render = {"resolution": None if resolution is None else list(resolution),
                  "interpolation": args.interpolation, "density_multiplier": args.density_multiplier,
                  "backend": _backend(args.backend), "slack": args.slack}
    job = make_job(domain, camera, fit_kwargs, render, threads=1, meta={"source": source})
    try:
        doc = run_sequence(job, frames, args.output, chunk=args.chunk, scheduler=args.scheduler,
                           workers=args.workers, send_data=args.send_data, resume=not args.restart,
                           serial=args.serial, quiet=args.quiet, source=source)
    except KeyboardInterrupt:
        print(f"error: interrupted; the frames finished so far are in {args.output!r} — run the same command "
              "again to go on from there.", file=sys.stderr)
        return {"exit_status": 130, "outputs": []}
    seq = write_proxy_sequence(args.output, doc)
    failed = doc["failed"]
    if failed:
        print(f"error: {len(failed)} of {len(frames)} frames failed ("
              + "; ".join(f"frame {r['frame']}: {r['error']}" for r in failed[:3])
              + ("; ..." if len(failed) > 3 else "") + f"); see {os.path.join(args.output, 'sequence.json')}. "
              "Fix them and run again: finished frames are skipped.", file=sys.stderr)
    result = dict(doc)
    result["outputs"] = [os.path.join(args.output, "sequence.json")] + ([seq] if seq else [])
    result["exit_status"] = 1 if failed else 0
    return result
