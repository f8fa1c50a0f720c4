"""A child for tests/test_procs.py: ``python -m tests.procs_child`` through ``qnet_addon.procs.run``.

The request's ``"do"`` picks a behaviour; every behaviour that outlives its first
moments reports its pid first (a progress line), so the test can check it was reaped.
"""
import os
import signal
import sys
import time

from qnet_addon import errors, procs

WHAT = "The test child"
ADVICE = "run the test again"


def work(request, progress, cancel):
    do = request["do"]
    progress({"pid": os.getpid()})
    if do == "count":
        for i in range(request["n"]):
            progress({"i": i})
        return {"sum": sum(range(request["n"]))}
    if do == "noise":                       # stray output must not break the protocol
        print("hello from print")
        os.write(1, b"{\"done\": \"not from serve\"}\n")
        sys.stdout.flush()
        return "clean"
    if do == "paths":
        import qnet_addon
        import qnet_extra_probe             # found only through procs.EXTRA_PATHS
        return {"core": qnet_addon.__file__, "probe": qnet_extra_probe.VALUE}
    if do == "error":
        raise errors.ProxyError(request["sentence"])
    if do == "bug":
        raise RuntimeError("boom")
    if do == "wait_cancel":
        cancel.wait()
        raise errors.FitCancelled("The test child was cancelled.")
    if do == "ignore_cancel" or do == "sleep":
        while True:
            time.sleep(1.0)
    if do == "sigkill":
        os.kill(os.getpid(), signal.SIGKILL)
    if do == "exit":
        sys.stderr.write("first words\nlast words\n")
        sys.stderr.flush()
        os._exit(3)
    raise ValueError(f"unknown behaviour {do!r}")


if __name__ == "__main__":
    procs.serve(work, WHAT, "free some memory")
