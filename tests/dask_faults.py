"""A fit task that holds one frame on its first try, for the killed-worker test (tests/test_distributed.py).

Workers import it by name (``tests`` is on their path, copied from the test process): the first
worker to fit ``job["meta"]["hold_frame"]`` writes its pid to ``job["meta"]["hold_marker"]`` and
waits there to be killed; the retry, on another worker, finds the marker and fits as usual."""
import os
import time

from qnet_addon.distributed.frame_task import fit_frame


def fit_frame_holding(job, frame, previous=None, data=None):
    meta = job.get("meta") or {}
    marker = meta.get("hold_marker")
    if marker and frame == meta.get("hold_frame") and not os.path.exists(marker):
        with open(marker + ".tmp", "w") as f:
            f.write(str(os.getpid()))
        os.replace(marker + ".tmp", marker)
        time.sleep(300)            # the test kills this process long before
    return fit_frame(job, frame, previous, data)
