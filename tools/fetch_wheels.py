"""Download the pinned numba and llvmlite wheels the extension ships (into ``wheels/``, not in git).

Blender's Python has NumPy but no numba, so an extension that wants compiled
kernels inside Blender bundles the wheels and lists them in
``blender_manifest.toml`` (``wheels = [...]``); Blender installs the ones that
match the running platform and Python when the extension is installed, offline.

    python tools/fetch_wheels.py                    # every platform x Python (see PLATFORMS, PYTHONS)
    python tools/fetch_wheels.py --platform linux-x64 --python 3.11
    python tools/fetch_wheels.py --here             # only this machine's platform and Python
    python tools/fetch_wheels.py --write-manifest   # after changing a pin: rewrite the manifest's list

The versions are the pins of ``requirements.txt`` (the venv's numba is the one
the tests and benchmarks measure).  Each wheel is fetched with ``pip download
--only-binary=:all: --no-deps --platform ... --python-version ...``; a wheel
already in ``wheels/`` is not fetched again.  The file names pip gets must be
the ones the manifest lists: a pin change without ``--write-manifest`` is one
sentence, not a broken build.
"""
from __future__ import annotations

import argparse
import os
import platform as _platform
import re
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WHEELS_DIR = os.path.join(ROOT, "wheels")
MANIFEST = os.path.join(ROOT, "blender_manifest.toml")
REQUIREMENTS = os.path.join(ROOT, "requirements.txt")

#: Blender platform -> the pip ``--platform`` tag to ask for.  pip accepts a wheel built for an
#: older baseline than the tag (manylinux 2.17..2.28; macOS 11..12); numba 0.68's macOS wheels
#: need macOS 12, so Blender on macOS 11 falls back to NumPy (the panel says why).
PLATFORMS = {
    "linux-x64": "manylinux_2_28_x86_64",
    "windows-x64": "win_amd64",
    "macos-arm64": "macosx_12_0_arm64",
}
#: Python versions of the Blender releases supported: 3.11 (Blender 4.2 - 5.0), 3.13 (5.1+).
PYTHONS = ("3.11", "3.13")
PACKAGES = ("numba", "llvmlite")


class WheelError(RuntimeError):
    """One sentence: what went wrong and what to do."""


def pins(requirements=REQUIREMENTS):
    """``{package: version}`` of :data:`PACKAGES` from requirements.txt."""
    found = {}
    with open(requirements, encoding="utf-8") as f:
        for line in f:
            m = re.match(r"\s*([A-Za-z0-9_.-]+)\s*==\s*([^\s#;]+)", line)
            if m and m.group(1).lower() in PACKAGES:
                found[m.group(1).lower()] = m.group(2)
    missing = [p for p in PACKAGES if p not in found]
    if missing:
        raise WheelError(f"requirements.txt pins no version of {', '.join(missing)}; add "
                         f"{' and '.join(p + '==VERSION' for p in missing)}.")
    return found


def this_platform():
    """This machine's Blender platform name (e.g. ``linux-x64``), or None when no wheels are shipped for it."""
    system = {"Linux": "linux", "Windows": "windows", "Darwin": "macos"}.get(_platform.system())
    machine = {"x86_64": "x64", "amd64": "x64", "arm64": "arm64", "aarch64": "arm64"}.get(_platform.machine().lower())
    name = f"{system}-{machine}"
    return name if name in PLATFORMS else None


def this_python():
    return f"{sys.version_info[0]}.{sys.version_info[1]}"


def wheel_platform(filename):
    """The Blender platform a wheel file is for (from its platform tag), or None."""
    tag = os.path.basename(filename)[:-len(".whl")].split("-")[-1]
    if tag.startswith("manylinux") and tag.endswith("x86_64"):
        return "linux-x64"
    if tag == "win_amd64":
        return "windows-x64"
    if tag.startswith("macosx") and tag.endswith(("arm64", "universal2")):
        return "macos-arm64"
    return None


def wheel_python(filename):
    """``"3.11"`` from a ``cp311`` wheel (None for another interpreter tag)."""
    tag = os.path.basename(filename).split("-")[-3]
    m = re.fullmatch(r"cp3(\d+)", tag)
    return f"3.{m.group(1)}" if m else None


def manifest_wheels(manifest=MANIFEST):
    """The manifest's ``wheels`` list (paths relative to the extension, ``./wheels/NAME.whl``)."""
    import tomllib

    with open(manifest, "rb") as f:
        return list(tomllib.load(f).get("wheels", []))


def _check_choice(values, allowed, what):
    for v in values:
        if v not in allowed:
            raise WheelError(f"Unknown {what} {v!r}; use {', '.join(allowed)}.")


def _pip_download(package, version, platform, python, dest):
    cmd = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check", "--no-input", "--quiet",
           "--only-binary=:all:", "--no-deps", "--platform", PLATFORMS[platform], "--python-version", python,
           "--implementation", "cp", "--dest", dest, f"{package}=={version}"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        last = (r.stderr.strip().splitlines() or ["pip failed"])[-1]
        raise WheelError(f"pip could not download {package}=={version} for {platform}, Python {python} ({last}); "
                         "check the network and that PyPI has that wheel.")
    got = [f for f in os.listdir(dest) if f.endswith(".whl") and f.lower().startswith(package + "-")]
    if len(got) != 1:
        raise WheelError(f"pip download of {package}=={version} for {platform}, Python {python} gave "
                         f"{len(got)} wheels; expected one.")
    return got[0]


def download(platforms=None, pythons=None, dest=WHEELS_DIR, check_manifest=True, log=print):
    """Fetch the pinned wheels for ``platforms`` x ``pythons`` (None: all) into ``dest``;
    returns the wheel paths.  Wheels already in ``dest`` under a name the manifest lists are kept."""
    platforms = list(platforms or PLATFORMS)
    pythons = list(pythons or PYTHONS)
    _check_choice(platforms, list(PLATFORMS), "platform")
    _check_choice(pythons, list(PYTHONS), "Python version")
    versions = pins()
    listed = {os.path.basename(w) for w in manifest_wheels()} if check_manifest else set()
    os.makedirs(dest, exist_ok=True)
    out = []
    for plat in platforms:
        for py in pythons:
            for pkg in PACKAGES:
                have = [n for n in listed if n.lower().startswith(f"{pkg}-{versions[pkg]}-")
                        and wheel_platform(n) == plat and wheel_python(n) == py
                        and os.path.isfile(os.path.join(dest, n))]
                if have:
                    out.append(os.path.join(dest, have[0]))
                    continue
                with tempfile.TemporaryDirectory(dir=dest, prefix=".download-") as tmp:
                    name = _pip_download(pkg, versions[pkg], plat, py, tmp)
                    if check_manifest and name not in listed:
                        raise WheelError(f"pip gave {name}, which blender_manifest.toml does not list (a pin in "
                                         "requirements.txt changed?); run `python tools/fetch_wheels.py "
                                         "--write-manifest` and commit the manifest.")
                    os.replace(os.path.join(tmp, name), os.path.join(dest, name))
                log(f"downloaded {name}")
                out.append(os.path.join(dest, name))
    return out


def manifest_block(names):
    """The manifest's ``wheels = [...]`` text for wheel file names."""
    order = {p: i for i, p in enumerate(PLATFORMS)}
    names = sorted(names, key=lambda n: (order.get(wheel_platform(n), 99), wheel_python(n) or "", n))
    return "wheels = [\n" + "".join(f'  "./wheels/{n}",\n' for n in names) + "]\n"


def write_manifest(names, manifest=MANIFEST):
    """Replace the manifest's ``wheels = [...]`` block (or add one before ``[permissions]``)."""
    with open(manifest, encoding="utf-8") as f:
        text = f.read()
    block = manifest_block(names)
    new, n = re.subn(r"(?ms)^wheels\s*=\s*\[.*?^\]\n", block, text)
    if not n:
        new = text.replace("\n[permissions]", "\n" + block + "\n[permissions]", 1)
    tmp = manifest + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(new)
    os.replace(tmp, manifest)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--platform", action="append", choices=list(PLATFORMS), help="Blender platform (repeatable; "
                   "default: all)")
    p.add_argument("--python", action="append", choices=list(PYTHONS), help="Python version (repeatable; "
                   "default: all)")
    p.add_argument("--here", action="store_true", help="only this machine's platform and Python")
    p.add_argument("--dest", default=WHEELS_DIR, help="folder for the wheels (default: wheels/)")
    p.add_argument("--write-manifest", action="store_true",
                   help="download every wheel afresh and write their names into blender_manifest.toml")
    args = p.parse_args(argv)
    try:
        if args.write_manifest:
            with tempfile.TemporaryDirectory() as tmp:
                paths = download(dest=tmp, check_manifest=False)
                os.makedirs(args.dest, exist_ok=True)
                for path in paths:
                    shutil.copy2(path, os.path.join(args.dest, os.path.basename(path)))
            write_manifest([os.path.basename(x) for x in paths])
            print(f"blender_manifest.toml lists {len(paths)} wheels")
            return 0
        platforms, pythons = args.platform, args.python
        if args.here:
            if this_platform() is None or this_python() not in PYTHONS:
                raise WheelError(f"No wheels are shipped for this machine ({_platform.system()} "
                                 f"{_platform.machine()}, Python {this_python()}); pick --platform and --python.")
            platforms, pythons = [this_platform()], [this_python()]
        paths = download(platforms, pythons, args.dest)
    except WheelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(paths)} wheels in {os.path.relpath(args.dest)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
