"""Every command block of the README runs as written, from a fresh copy of the repository.

The README's fenced blocks are of three kinds:

* ```bash: commands. Each one runs here, in order, in a fresh copy of the working tree (the
  files git tracks or would track, nothing it ignores) with a virtual environment of its own,
  as a reader would run them: from the copy's root, with that ``.venv`` active. The one
  exception is ``bash tools/bootstrap.sh test``, which *is* this test suite (CI runs it,
  ``.ci/run``): here it runs as written plus ``--collect-only -q``, so the command, its
  set-up and the collection are checked without the suite running itself.
  A block after ``<!-- readme-test: long -->`` takes tens of seconds (fits, the demo); it
  still runs, with a longer timeout. A block after ``<!-- readme-test: needs PATH -->`` runs
  when PATH exists in the copy, and is skipped (saying so) until it does.
* ```python: the API's main lines. The runnable script is ``docs/example_api.py`` (a bash
  block runs it); every code line of the README's python block must be a line of that script.
* ```text: output shown, or commands that need a ``blender`` executable.

The copy's ``.venv`` sees the installed packages of the one running the tests (a ``.pth``
file), so no package is downloaded except the build backend ``pip install -e .`` fetches, and
bootstrap's requirements stamp is written so it does not reinstall them. The compiled numba
kernels are copied with their sources (same mtimes), so the copy loads them instead of
compiling them again; everything else starts fresh. After the last block, everything the
commands wrote must lie in ``out/`` (or the venv, caches and pip's egg-info).
"""
import hashlib
import os
import re
import shutil
import subprocess
import sys
import sysconfig

import pytest

from conftest import ROOT

README = os.path.join(ROOT, "README.md")
EXAMPLE = os.path.join(ROOT, "docs", "example_api.py")
FENCE = re.compile(r"(?:<!--\s*readme-test:\s*(?P<mark>[^>]*?)\s*-->\s*\n)?^```(?P<lang>[\w-]*)\n(?P<body>.*?)^```\s*$",
                   re.M | re.S)
RECURSIVE = "bash tools/bootstrap.sh test"
TIMEOUT_S = {"short": 120, "long": 420}


def blocks():
    """[(language, body, mark)] of README.md's fenced blocks, in order."""
    with open(README, encoding="utf-8") as fh:
        text = fh.read()
    return [(m["lang"], m["body"], (m["mark"] or "").strip()) for m in FENCE.finditer(text)]


def bash_blocks():
    return [(body, mark) for lang, body, mark in blocks() if lang == "bash"]


def test_every_block_is_bash_python_or_text():
    langs = [lang for lang, _, _ in blocks()]
    assert langs and set(langs) <= {"bash", "python", "text"}, langs
    assert langs.count("bash") >= 6 and langs.count("python") == 1


def test_the_python_block_is_part_of_the_runnable_example():
    with open(EXAMPLE, encoding="utf-8") as fh:
        example = {line.strip() for line in fh}
    (snippet,) = [body for lang, body, _ in blocks() if lang == "python"]
    code = [line.strip() for line in snippet.splitlines() if line.strip() and not line.strip().startswith("#")]
    missing = [line for line in code if line not in example]
    assert not missing, f"README python lines not in docs/example_api.py: {missing}"


def test_the_quick_start_comes_first_with_the_picture_under_it():
    with open(README, encoding="utf-8") as fh:
        text = fh.read()
    first = bash_blocks()[0][0]
    assert "bash tools/bootstrap.sh demo" in first and RECURSIVE in first
    after = text[text.index(first) + len(first):]
    assert after.lstrip("`\n").startswith("![") and "(docs/demo.png)" in after.split("\n", 3)[2]
    assert os.path.getsize(os.path.join(ROOT, "docs", "demo.png")) < 400_000


def _copy_tree(dst):
    """The working tree as a fresh clone would have it (tracked and not-ignored files), mtimes kept."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, listed):
        src = os.path.join(ROOT, rel)
        if os.path.isfile(src) and not os.path.islink(src):
            os.makedirs(os.path.dirname(os.path.join(dst, rel)), exist_ok=True)
            shutil.copy2(src, os.path.join(dst, rel))
    # numba's cached kernels (compiled output, keyed on their sources' mtimes, which copy2 kept)
    for folder, _, files in os.walk(os.path.join(ROOT, "qnet_addon")):
        for f in files:
            if f.endswith((".nbi", ".nbc")):
                rel = os.path.relpath(os.path.join(folder, f), ROOT)
                os.makedirs(os.path.dirname(os.path.join(dst, rel)), exist_ok=True)
                shutil.copy2(os.path.join(ROOT, rel), os.path.join(dst, rel))


def _venv(clone):
    """A .venv of the clone's own that sees this interpreter's packages, with bootstrap's stamp."""
    venv = os.path.join(clone, ".venv")
    subprocess.run([sys.executable, "-m", "venv", venv], check=True, capture_output=True, timeout=120)
    inner = subprocess.run([os.path.join(venv, "bin", "python"), "-c",
                            "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                           capture_output=True, text=True, check=True).stdout.strip()
    with open(os.path.join(inner, "readme_test_shared.pth"), "w") as fh:
        fh.write(sysconfig.get_paths()["purelib"] + "\n")
    with open(os.path.join(clone, "requirements.txt"), "rb") as fh:
        digest = hashlib.sha256(fh.read()).hexdigest()
    with open(os.path.join(venv, ".requirements.sha256"), "w") as fh:
        fh.write(digest + "\n")
    return venv


def _files(root):
    out = set()
    for folder, dirs, files in os.walk(root):
        dirs[:] = [d for d in dirs if d not in (".venv", "__pycache__") and not d.endswith(".egg-info")]
        out |= {os.path.relpath(os.path.join(folder, f), root) for f in files}
    return out


@pytest.fixture(scope="module")
def clone(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("readme") / "clone")
    _copy_tree(root)
    venv = _venv(root)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(VIRTUAL_ENV=venv, PATH=os.path.join(venv, "bin") + os.pathsep + env.get("PATH", ""))
    state = {"root": root, "env": env, "before": _files(root), "ran": []}
    yield state


def _script(body):
    """The block as bash runs it; the recursive test command only collects (see the module docstring)."""
    lines = []
    for line in body.splitlines():
        command = line.split("#", 1)[0].rstrip()
        if command == RECURSIVE:
            line = f"{RECURSIVE} --collect-only -q  # {line}"
        lines.append(line)
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("index", range(len(bash_blocks())))
def test_bash_block_runs_as_written(clone, index):
    body, mark = bash_blocks()[index]
    if mark.startswith("needs "):
        path = mark.split(None, 1)[1]
        if not os.path.exists(os.path.join(clone["root"], path)):
            clone["ran"].append(index)
            pytest.skip(f"the block needs {path}, which this tree does not have yet")
    timeout = TIMEOUT_S["long" if mark == "long" else "short"]
    proc = subprocess.run(["bash", "-euo", "pipefail", "-c", _script(body)], cwd=clone["root"], env=clone["env"],
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"README block {index + 1} failed:\n{body}\n--- stdout\n{proc.stdout[-3000:]}" \
                                 f"\n--- stderr\n{proc.stderr[-3000:]}"
    clone["ran"].append(index)
    if "bootstrap.sh demo" in body:
        out = os.path.join(clone["root"], "out")
        assert {"plume_f0040_demo.png", "plume_f0040_tau_dda.exr", "plume_f0040_tau_qnet.exr",
                "plume_f0040_model.npz"} <= set(os.listdir(out))
        assert "exact trilinear DDA" in proc.stdout and "Q-Net (auto)" in proc.stdout
    if RECURSIVE in body:
        assert re.search(r"tests/test_readme\.py(::|: \d+)", proc.stdout), proc.stdout[-2000:]   # it collected


def test_the_commands_wrote_only_into_out(clone):
    if len(clone["ran"]) != len(bash_blocks()):
        pytest.skip("not every README block ran (or was skipped for a missing file)")
    new = sorted(_files(clone["root"]) - clone["before"])
    # the extension build writes its zips to dist/ and the wheels it downloads to wheels/ (both ignored)
    stray = [p for p in new if not p.startswith(("out" + os.sep, "dist" + os.sep, "wheels" + os.sep))]
    assert new and not stray, f"README commands wrote outside out/, dist/ and wheels/: {stray}"
