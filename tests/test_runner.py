"""The test runner neither turns a pass into a failure nor hides a real failure.

A bpy-module process that evaluated a fluid modifier aborts at exit (SIGABRT,
"can't clean grid cache").  conftest.py ends the process with pytest's own exit
status once the summary is printed.  These tests run pytest in a child process
on a test that triggers the abort, once passing and once failing.
"""
import os
import subprocess
import sys
import textwrap

import pytest

from conftest import ROOT, SAMPLES

BODY = """
import bpy

def test_fluid_domain_evaluated():
    bpy.ops.wm.open_mainfile(filepath={blend!r})
    bpy.context.scene.frame_set({frame})
    assert {verdict}
"""


def run_child(tmp_path, verdict):
    test = tmp_path / "test_child.py"
    test.write_text(textwrap.dedent(BODY.format(blend=os.path.join(SAMPLES, "adaptive", "adaptive.blend"),
                                                frame=40, verdict=verdict)))
    env = dict(os.environ, PYTHONPATH=os.path.join(ROOT, "tests"))
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "conftest",
                           str(test)], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)


def test_the_abort_exists_without_the_guard(tmp_path):
    """Sanity: the plain process really dies at exit, so the guard is needed."""
    script = tmp_path / "plain.py"
    script.write_text(textwrap.dedent(f"""
        import bpy
        bpy.ops.wm.open_mainfile(filepath={os.path.join(SAMPLES, "adaptive", "adaptive.blend")!r})
        bpy.context.scene.frame_set(40)
    """))
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0


@pytest.mark.parametrize("verdict,code,line", [("True", 0, "1 passed"), ("False", 1, "1 failed")])
def test_exit_status_is_pytests_own(tmp_path, verdict, code, line):
    proc = run_child(tmp_path, verdict)
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert line in proc.stdout
