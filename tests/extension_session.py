"""One Blender session (the bpy module) with the extension installed from its zip, in a Python
without numba (tests/extension_build.py), its user folders under ``BLENDER_USER_RESOURCES``.

    python tests/extension_session.py REQUEST.json RESULT.json

REQUEST: ``{"step": "install" | "reuse", "zip", "repo_dir", "blend", "frame", "renders", "size"
(0, 0: the scene's), "methods", "fit_seconds" (0: no fit)}``.

``install``: numba does not import; the zip is installed (Blender installs its wheels, offline),
the repository and the enabled extension are saved in the user preferences, the domain is fitted
and the .blend saved with its model, then ``renders`` renders.  ``reuse``: a second session of
the same user folder: the extension is enabled at start-up; the saved .blend is rendered again.
Both record where numba came from (this process and the render workers), the backends that ran,
the timings, the kernel cache folder's files, and that the workers stop on a file change and
on unregister.  Nothing here asserts: the test reads RESULT.
"""
import glob
import importlib.util
import json
import os
import sys
import time

PKG_ID = "qnet_optical_depth"
REPO = "qnet_wheels"


def _files(folder):
    """{relative path: [size, mtime_ns]} of every file under ``folder``."""
    out = {}
    for path in glob.glob(os.path.join(folder, "**", "*"), recursive=True):
        if os.path.isfile(path):
            st = os.stat(path)
            out[os.path.relpath(path, folder)] = [st.st_size, st.st_mtime_ns]
    return out


def _mapped(pid, name):
    """Paths of the files named ``name`` that process ``pid`` has mapped (Linux)."""
    try:
        with open(f"/proc/{pid}/maps") as f:
            return sorted({line.split(None, 5)[-1].strip() for line in f if name in line})
    except OSError:
        return []


def _alive(pid):
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def main(request_path, result_path):
    with open(request_path) as f:
        req = json.load(f)
    res = {"step": req["step"], "numba_before": importlib.util.find_spec("numba") is not None}
    t0 = time.perf_counter()
    import bpy
    res["bpy_import_s"] = time.perf_counter() - t0
    res["online_access"] = bool(bpy.app.online_access)
    repos = bpy.context.preferences.extensions.repos
    if req["step"] == "install":
        assert bpy.ops.preferences.extension_repo_add(
            name=REPO, type='LOCAL', custom_directory=req["repo_dir"], use_custom_directory=True) == {'FINISHED'}
        module = next(r.module for r in repos if r.name == REPO)
        t = time.perf_counter()
        res["install"] = sorted(bpy.ops.extensions.package_install_files(
            filepath=req["zip"], repo=module, enable_on_install=True))
        res["install_s"] = time.perf_counter() - t
        bpy.ops.wm.save_userpref()
    else:
        # What Blender does at start-up (the bpy module starts from factory settings): the saved
        # preferences, with the repository and the enabled extension (whose wheels are installed).
        t = time.perf_counter()
        bpy.ops.wm.read_userpref()
        res["read_userpref_s"] = time.perf_counter() - t
        repos = bpy.context.preferences.extensions.repos
        module = next((r.module for r in repos if r.name == REPO), None)
    addon = f"bl_ext.{module}.{PKG_ID}"
    res["enabled"] = addon in bpy.context.preferences.addons.keys()
    res["numba_file"] = importlib.util.find_spec("numba").origin if importlib.util.find_spec("numba") else None
    res["user_extensions"] = bpy.utils.user_resource('EXTENSIONS')
    res["cache_dir"] = bpy.utils.extension_path_user(addon, path="numba_cache")
    if not res["enabled"]:
        return _write(result_path, res)

    pool = sys.modules[f"{addon}.qnet_addon.pool"]
    if req["step"] == "install":
        bpy.ops.wm.open_mainfile(filepath=req["blend"])
        sc = bpy.context.scene
        sc.frame_set(req["frame"])
        if req["fit_seconds"]:
            sc.qnet.neurons = 16
            t = time.perf_counter()
            res["fit"] = sorted(bpy.ops.qnet.fit(seconds=req["fit_seconds"]))
            res["fit_s"] = time.perf_counter() - t
        bpy.ops.wm.save_mainfile(filepath=req["blend"])
    else:
        bpy.ops.wm.open_mainfile(filepath=req["blend"])
        bpy.context.scene.frame_set(req["frame"])

    w, h = req["size"]
    renders = []
    for i in range(req["renders"]):
        for method in req["methods"]:
            t = time.perf_counter()
            status = bpy.ops.qnet.render(method=method, width=w, height=h)
            wall = time.perf_counter() - t
            last = json.loads(bpy.context.scene.qnet.last_render)
            renders.append({"method": method, "status": sorted(status), "op_wall_s": wall,
                            "pool_wall_s": last.get("wall_s"), "timings": last.get("timings"),
                            "backends": last.get("backends"), "fallback": last.get("fallback"),
                            "renderer": last.get("renderer"), "threads": last.get("threads"),
                            "pids": pool.SESSION.pids()})
            if i == 0 and method == req["methods"][0]:
                res["cache_after_first"] = _files(res["cache_dir"])
    res["renders"] = renders
    from importlib import import_module
    tasks = import_module(f"{addon}.qnet_addon.tasks")
    res["panel_lines"] = tasks.backend_lines(json.loads(bpy.context.scene.qnet.last_render))
    pids = pool.SESSION.pids()
    res["worker_llvmlite"] = sorted({p for pid in pids for p in _mapped(pid, "libllvmlite")})
    res["cache_files"] = _files(res["cache_dir"])
    installed = os.path.join(req["repo_dir"], PKG_ID)
    res["cache_files_in_extension"] = [p for p in _files(installed) if p.endswith((".nbi", ".nbc"))]

    # A new file stops the session's workers; the next render starts them again.
    bpy.ops.wm.read_homefile(use_empty=True)
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    res["workers_alive_after_new_file"] = [p for p in pids if _alive(p)]
    if req["step"] == "install":
        # Unregister stops a running session pool, and leaves no process behind.
        bpy.ops.wm.open_mainfile(filepath=req["blend"])
        bpy.context.scene.frame_set(req["frame"])
        bpy.ops.qnet.render(method='DDA', width=w, height=h)
        pids = pool.SESSION.pids()
        res["pids_before_disable"] = pids
        bpy.ops.preferences.addon_disable(module=addon)
        res["workers_alive_after_disable"] = [p for p in pids if _alive(p)]
    import multiprocessing
    res["children_at_end"] = [p.pid for p in multiprocessing.active_children()]
    return _write(result_path, res)


def _write(path, res):
    with open(path + ".tmp", "w") as f:
        json.dump(res, f, indent=1)
    os.replace(path + ".tmp", path)
    return 0


if __name__ == "__main__":
    code = main(sys.argv[1], sys.argv[2])
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)        # (the bpy module can abort at exit after a fluid cache was read)
