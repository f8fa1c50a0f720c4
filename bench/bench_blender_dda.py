"""The DDA frame time of the sample view inside Blender (the bpy module, the extension installed
from its zip with the numba wheels) against the CLI's, side by side.

    python bench/bench_blender_dda.py [--frame 40] [--renders 12] [--out bench/results/blender_dda.json]

* CLI: the plume sample's .blend read as ``python -m qnet_addon render plume.blend`` reads it
  (:func:`qnet_addon.cli.load_input`), then the CLI's render call (``render.render_method("dda")``:
  rays + DDA, numba with its threads) timed warm in this process, before and after the Blender
  runs; plus one real ``python -m qnet_addon render ... --method dda`` command (cold: its
  ``integrate_s`` includes loading the kernels).
* Blender: sessions (tests/extension_session.py) in a Python without numba, as Blender's
  own: the first installs this platform's zip (tools/build_extension.py --here) and renders once
  (the kernels compile into the extension's user folder); each later one starts from the saved
  preferences and renders ``--renders`` times with the Render operator at the camera's size (the
  session's render pool is warm after the first).  Frame time: the operator's wall time.
  ``--rounds`` later sessions alternate with blocks of CLI frames (a shared machine's load).
* Before the wheels: the NumPy DDA (what Blender ran without numba) in the same Python, warm.

The ratio reported is the median Blender frame over the median CLI frame (target: <= 1.5).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from tests import extension_build  # noqa: E402  (the zip for this machine, a Python without numba)

SAMPLE = os.path.join(ROOT, "samples", "plume")
SESSION = os.path.join(ROOT, "tests", "extension_session.py")


def _stats(xs):
    return {"n": len(xs), "min_ms": 1e3 * min(xs), "median_ms": 1e3 * statistics.median(xs),
            "max_ms": 1e3 * max(xs)}


def cli_frames(vol, cam, repeats):
    """Wall seconds of the CLI's render call (rays + DDA), warm (one untimed call first)."""
    from qnet_addon.render import render_method

    render_method("dda", vol, cam)
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        render_method("dda", vol, cam)
        out.append(time.perf_counter() - t)
    return out


def cli_command(frame, tmp):
    r = subprocess.run([sys.executable, "-m", "qnet_addon", "render", os.path.join(SAMPLE, "plume.blend"),
                        "--frame", str(frame), "--method", "dda", "-o", os.path.join(tmp, "tau.exr"), "--json"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    if r.returncode:
        raise SystemExit(f"the CLI render failed: {r.stderr.strip()[-500:]}")
    out = json.loads(r.stdout)
    return {"integrate_s": out["render"]["integrate_s"], "render_s": out["timings"]["render_s"],
            "backend": out["render"]["backend"], "size": [out["render"]["width"], out["render"]["height"]]}


def session(python, request, tmp, name):
    req_path, res_path = os.path.join(tmp, f"{name}.json"), os.path.join(tmp, f"{name}_result.json")
    with open(req_path, "w") as f:
        json.dump(request, f)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "BLENDER_", "QNET_", "NUMBA_"))}
    env["BLENDER_USER_RESOURCES"] = os.path.join(tmp, "user")
    t = time.perf_counter()
    r = subprocess.run([python, SESSION, req_path, res_path], cwd=tmp, env=env, capture_output=True, text=True,
                       timeout=900)
    if r.returncode or not os.path.isfile(res_path):
        raise SystemExit(f"the Blender session {name} failed: {(r.stdout + r.stderr)[-2000:]}")
    with open(res_path) as f:
        res = json.load(f)
    res["session_s"] = time.perf_counter() - t
    return res


def numpy_fallback(python, vol, cam, tmp, repeats=3):
    """The NumPy DDA (Blender without numba) in the Python without numba: warm wall seconds."""
    np_path = os.path.join(tmp, "vol.npz")
    vol.save(np_path)
    with open(os.path.join(tmp, "cam.json"), "w") as f:
        json.dump(cam.to_dict(), f)
    code = ("import json, sys, time\n"
            "from qnet_addon.io.volume import Volume\n"
            "from qnet_addon.io.camera import CameraSpec\n"
            "from qnet_addon.render import render_method\n"
            "vol = Volume.load(sys.argv[1]); cam = CameraSpec.from_dict(json.load(open(sys.argv[2])))\n"
            "tau, info = render_method('dda', vol, cam); out = []\n"
            f"for _ in range({repeats}):\n"
            "    t = time.perf_counter(); render_method('dda', vol, cam); out.append(time.perf_counter() - t)\n"
            "print(json.dumps({'backend': info['backend'], 'frames_s': out}))\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "QNET_", "NUMBA_"))}
    env["PYTHONPATH"] = ROOT
    r = subprocess.run([python, "-c", code, np_path, os.path.join(tmp, "cam.json")], cwd=tmp, env=env,
                       capture_output=True, text=True, timeout=600)
    if r.returncode:
        raise SystemExit(f"the NumPy fallback run failed: {r.stderr.strip()[-500:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frame", type=int, default=40)
    p.add_argument("--renders", type=int, default=12, help="renders in each later Blender session")
    p.add_argument("--repeats", type=int, default=12, help="CLI frames timed per round (and once before)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of (Blender session, CLI frames)")
    p.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "blender_dda.json"))
    args = p.parse_args(argv)

    import numba
    from qnet_addon.cli import load_input
    from qnet_addon.io.camera import CameraSpec

    tmp = tempfile.mkdtemp(prefix="qnet_bench_blender_")
    try:
        vol, cam_dict, _ = load_input(os.path.join(SAMPLE, "plume.blend"), args.frame)
        cam = CameraSpec.from_dict(cam_dict)
        size = list(cam.image_size())
        cli_before = cli_frames(vol, cam, args.repeats)

        class _Factory:      # tests/extension_build.here_zip wants pytest's tmp_path_factory
            @staticmethod
            def mktemp(name):
                path = os.path.join(tmp, name)
                os.makedirs(path)
                return path
        zip_path = extension_build.here_zip(_Factory)
        python = extension_build.python_without_numba(tmp)
        shutil.copytree(SAMPLE, os.path.join(tmp, "plume"),
                        ignore=shutil.ignore_patterns("*.npy", "*.npz", "*.json", "*.exr"))
        os.makedirs(os.path.join(tmp, "repo"))
        request = {"zip": zip_path, "repo_dir": os.path.join(tmp, "repo"),
                   "blend": os.path.join(tmp, "plume", "plume.blend"), "frame": args.frame, "size": size,
                   "methods": ["DDA"], "fit_seconds": 0}
        first = session(python, dict(request, step="install", renders=1), tmp, "install")
        # Rounds of (Blender session, CLI frames), so both see the same load on a shared machine.
        rounds = []
        for i in range(args.rounds):
            second = session(python, dict(request, step="reuse", renders=args.renders), tmp, f"reuse{i}")
            rounds.append({"blender": [r["op_wall_s"] for r in second["renders"][1:]],
                           "pool": [r["pool_wall_s"] for r in second["renders"][1:]],
                           "first_s": second["renders"][0]["op_wall_s"],
                           "cache_unchanged": second["cache_files"] == first["cache_files"],
                           "cli": cli_frames(vol, cam, args.repeats)})
        cli_after = rounds[-1]["cli"]
        command = cli_command(args.frame, tmp)
        fallback = numpy_fallback(python, vol, cam, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    cli = cli_before + [x for r in rounds for x in r["cli"]]
    warm = [x for r in rounds for x in r["blender"]]
    pool_warm = [x for r in rounds for x in r["pool"]]
    cli_med = statistics.median(cli)
    result = {
        "what": "DDA frame of the plume sample's camera view (trilinear): Blender (bpy module, extension "
                "installed from its zip with the numba wheels, Render operator, session pool warm) vs the "
                "CLI's render call (warm, in-process)",
        "command": "python bench/bench_blender_dda.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "frame": args.frame, "size": size,
        "cli_warm": _stats(cli), "cli_warm_before": _stats(cli_before), "cli_warm_after": _stats(cli_after),
        "cli_command_cold": command,
        "blender_warm_operator": _stats(warm), "blender_warm_pool_wall": _stats(pool_warm),
        "blender_backends": second["renders"][-1]["backends"], "blender_fallback": second["renders"][-1]["fallback"],
        "blender_panel_lines": second["panel_lines"],
        "rounds": [{"blender_median_ms": 1e3 * statistics.median(r["blender"]),
                    "cli_median_ms": 1e3 * statistics.median(r["cli"]),
                    "ratio": statistics.median(r["blender"]) / statistics.median(r["cli"])} for r in rounds],
        "blender_first_render_s": {"session_1_compile": first["renders"][0]["op_wall_s"],
                                   "later_sessions_cache_load": [r["first_s"] for r in rounds]},
        "kernel_cache_unchanged_by_later_sessions": all(r["cache_unchanged"] for r in rounds),
        "kernel_cache_files": len(first["cache_files"]),
        "numpy_fallback_in_blender_python": {"backend": fallback["backend"], **_stats(fallback["frames_s"])},
        "ratio_blender_vs_cli_median": statistics.median(warm) / cli_med,
        "ratio_blender_vs_cli_min": min(warm) / min(cli),
        "ratio_numpy_fallback_vs_cli_median": statistics.median(fallback["frames_s"]) / cli_med,
        "target_ratio": 1.5,
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpu_count": os.cpu_count(), "numba": numba.__version__,
                    "numba_threads": numba.get_num_threads(), "load_average_1min_after": os.getloadavg()[0]},
    }
    result["meets_target"] = result["ratio_blender_vs_cli_median"] <= 1.5
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".tmp", "w") as f:
        json.dump(result, f, indent=1)
    os.replace(args.out + ".tmp", args.out)
    print(f"DDA {size[0]}x{size[1]} frame {args.frame}: CLI {1e3 * cli_med:.1f} ms, Blender "
          f"{1e3 * statistics.median(warm):.1f} ms (x{result['ratio_blender_vs_cli_median']:.2f}; NumPy fallback "
          f"{1e3 * statistics.median(fallback['frames_s']):.0f} ms, x{result['ratio_numpy_fallback_vs_cli_median']:.1f}); "
          f"first render {first['renders'][0]['op_wall_s']:.1f} s compiling, "
          f"{rounds[0]['first_s']:.2f} s from the cache")
    return 0


if __name__ == "__main__":
    sys.exit(main())
