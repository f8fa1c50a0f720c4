"""Shared test set-up.

* The repository root goes on ``sys.path`` so ``qnet_addon``, ``operators``
  and ``tests.reference`` import as in the CLI.
* ``blender`` resets the bpy module to an empty factory file before a test
  (MolecularNodes-style), so no test sees another's objects.
* A bpy-module process that evaluated a fluid modifier aborts in a C++
  destructor at interpreter exit ("can't clean grid cache").  After pytest has
  printed its summary and decided its exit status, ``pytest_unconfigure`` ends
  the process with exactly that status via ``os._exit``: a pass stays a pass,
  a failure stays a failure, and the abort never runs.
"""
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

SAMPLES = os.path.join(ROOT, "samples")

_exit_status = {}


def pytest_sessionfinish(session, exitstatus):
    _exit_status["code"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    if "bpy" in sys.modules and "code" in _exit_status:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_exit_status["code"])


@pytest.fixture
def blender():
    """The bpy module with an empty scene, reset before each test."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy


@pytest.fixture
def samples_dir():
    return SAMPLES
