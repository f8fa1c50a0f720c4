"""Build the extension's zips, one per platform, with Blender's own extension tool, and validate them.

    python tools/build_extension.py                 # every platform -> dist/qnet_optical_depth-<ver>-<plat>.zip
    python tools/build_extension.py --here          # only this machine's platform and Python (quick)
    python tools/build_extension.py --platform linux-x64 --python 3.11 --out /tmp/ext

Steps: fetch the pinned numba and llvmlite wheels (:mod:`wheels`, skipped when
already in ``wheels/``), run ``blender_ext.py build --split-platforms`` (each
zip holds only its platform's wheels) and ``blender_ext.py validate`` on every
zip, then check each zip's wheel list.  Blender's tool runs under plain Python,
as ``blender --command extension build`` runs it; it is found in the bpy module
(``bpy/<version>/scripts/addons_core/bl_pkg/cli/blender_ext.py``), or give
``--blender-ext PATH``.

A build for some platforms or Python versions only builds a copy of the
extension's files whose manifest lists just those (Blender's tool builds every
platform the manifest declares); the zips are otherwise the same.
"""
from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import fetch_wheels as wheels  # noqa: E402  (a module named "wheels" would clash with the wheels/ folder)

ROOT = wheels.ROOT
DIST = os.path.join(ROOT, "dist")


class BuildError(RuntimeError):
    """One sentence: what went wrong and what to do."""


def blender_ext_tool():
    """Path of Blender's ``blender_ext.py`` in the bpy module (without importing bpy)."""
    spec = importlib.util.find_spec("bpy")
    if spec is not None and spec.origin:
        found = glob.glob(os.path.join(os.path.dirname(spec.origin), "*", "scripts", "addons_core", "bl_pkg",
                                       "cli", "blender_ext.py"))
        if found:
            return sorted(found)[-1]
    raise BuildError("Blender's extension tool (blender_ext.py) was not found: run this with the venv's Python "
                     "(the bpy module has it), or pass --blender-ext PATH.")


def _run_tool(tool, *args):
    r = subprocess.run([sys.executable, tool, *args], capture_output=True, text=True)
    if r.returncode:
        raise BuildError(f"Blender's extension tool failed ({' '.join(args[:1])}): "
                         f"{(r.stdout + r.stderr).strip().splitlines()[-1] if (r.stdout + r.stderr).strip() else r.returncode}")
    return r.stdout


def _top_level_excludes(manifest):
    """Top-level names the manifest's ``paths_exclude_pattern`` leaves out (``/name/`` or ``/name``)."""
    import tomllib

    with open(manifest, "rb") as f:
        pats = tomllib.load(f).get("build", {}).get("paths_exclude_pattern", [])
    return {p.strip("/") for p in pats if p.startswith("/") and "*" not in p and p.strip("/").count("/") == 0}


def _stage(dest, platforms, pythons, wheel_dir):
    """A copy of the extension's files whose manifest declares only ``platforms`` and lists only their
    wheels for ``pythons`` (taken from ``wheel_dir``); returns ``dest``."""
    manifest = os.path.join(ROOT, "blender_manifest.toml")
    skip_top = _top_level_excludes(manifest) | {"wheels", "dist", "blender_manifest.toml"}

    def ignore(folder, names):
        top = os.path.abspath(folder) == ROOT
        return [n for n in names if (top and n in skip_top) or n == "__pycache__" or n.endswith(".pyc")]

    shutil.copytree(ROOT, dest, ignore=ignore, symlinks=False)
    keep = [w for w in wheels.manifest_wheels(manifest)
            if wheels.wheel_platform(w) in platforms and wheels.wheel_python(w) in pythons]
    os.makedirs(os.path.join(dest, "wheels"))
    for w in keep:
        src = os.path.join(wheel_dir, os.path.basename(w))
        dst = os.path.join(dest, w)
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
    with open(manifest, encoding="utf-8") as f:
        text = f.read()
    text = re.sub(r"(?m)^platforms\s*=.*$", "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]", text)
    text = re.sub(r"(?ms)^wheels\s*=\s*\[.*?^\]\n",
                  lambda _m: wheels.manifest_block([os.path.basename(w) for w in keep]), text)
    with open(os.path.join(dest, "blender_manifest.toml"), "w", encoding="utf-8") as f:
        f.write(text)
    return dest


def check_zip(path, platform, pythons):
    """The zip holds exactly the numba and llvmlite wheels of ``platform`` x ``pythons``, and nothing of
    ``wheels/`` besides; one sentence otherwise."""
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
    held = sorted(n for n in names if n.startswith("wheels/"))
    want = sorted({(pkg, py) for pkg in wheels.PACKAGES for py in pythons})
    got = sorted((os.path.basename(n).split("-")[0].lower(), wheels.wheel_python(n)) for n in held)
    wrong = [n for n in held if wheels.wheel_platform(n) != platform or not n.endswith(".whl")]
    if wrong or got != want:
        raise BuildError(f"{os.path.basename(path)} holds the wheels {[os.path.basename(n) for n in held]}, not "
                         f"numba and llvmlite for {platform} and Python {', '.join(pythons)}; rebuild it.")
    return held


def build(platforms=None, pythons=None, out=DIST, download=True, tool=None, log=print, wheel_dir=None):
    """Build and validate one zip per platform into ``out``; returns ``{platform: zip path}``.
    ``wheel_dir``: where the wheels are (default ``wheels/``)."""
    platforms = list(platforms or wheels.PLATFORMS)
    pythons = list(pythons or wheels.PYTHONS)
    tool = tool or blender_ext_tool()
    wheel_dir = os.path.abspath(wheel_dir or wheels.WHEELS_DIR)
    if download:
        wheels.download(platforms, pythons, dest=wheel_dir, log=log)
    missing = [w for w in wheels.manifest_wheels()
               if wheels.wheel_platform(w) in platforms and wheels.wheel_python(w) in pythons
               and not os.path.isfile(os.path.join(wheel_dir, os.path.basename(w)))]
    if missing:
        raise BuildError(f"{len(missing)} wheels are missing from wheels/ (e.g. {os.path.basename(missing[0])}); "
                         "run `python tools/fetch_wheels.py` first.")
    os.makedirs(out, exist_ok=True)
    full = set(platforms) == set(wheels.PLATFORMS) and set(pythons) == set(wheels.PYTHONS) \
        and wheel_dir == os.path.abspath(wheels.WHEELS_DIR)
    with tempfile.TemporaryDirectory(prefix="qnet_build_") as tmp:
        source = ROOT if full else _stage(os.path.join(tmp, "src"), platforms, pythons, wheel_dir)
        built = os.path.join(tmp, "zips")
        os.makedirs(built)
        _run_tool(tool, "build", "--split-platforms", "--source-dir", source, "--output-dir", built)
        result = {}
        for plat in platforms:
            zips = glob.glob(os.path.join(built, f"*-{plat.replace('-', '_')}.zip"))
            if len(zips) != 1:
                raise BuildError(f"Blender's tool built {len(zips)} zips for {plat}; expected one.")
            _run_tool(tool, "validate", zips[0])
            held = check_zip(zips[0], plat, pythons)
            dst = os.path.join(out, os.path.basename(zips[0]))
            shutil.move(zips[0], dst + ".tmp")
            os.replace(dst + ".tmp", dst)
            result[plat] = dst
            log(f"{os.path.relpath(dst)}: {os.path.getsize(dst) / 1e6:.1f} MB, {len(held)} wheels, validated")
    return result


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--platform", action="append", choices=list(wheels.PLATFORMS),
                   help="Blender platform (repeatable; default: all)")
    p.add_argument("--python", action="append", choices=list(wheels.PYTHONS),
                   help="Python version of the wheels (repeatable; default: all)")
    p.add_argument("--here", action="store_true", help="only this machine's platform and Python")
    p.add_argument("--out", default=DIST, help="folder for the zips (default: dist/)")
    p.add_argument("--no-download", action="store_true", help="use the wheels already in wheels/")
    p.add_argument("--blender-ext", help="path of Blender's blender_ext.py")
    args = p.parse_args(argv)
    platforms, pythons = args.platform, args.python
    try:
        if args.here:
            if wheels.this_platform() is None or wheels.this_python() not in wheels.PYTHONS:
                raise BuildError(f"No wheels are shipped for this machine (Python {wheels.this_python()}); "
                                 "pick --platform and --python.")
            platforms, pythons = [wheels.this_platform()], [wheels.this_python()]
        build(platforms, pythons, args.out, not args.no_download, args.blender_ext)
    except (BuildError, wheels.WheelError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
