"""The fit command that hung, run N times in a row under a watchdog.

    python bench/bench_no_hang.py VOLUME.npz [--runs 20] [--seconds 120] [--target-rmse 0.0575]
                                  [--threads 2] [--out results.json]

Issue 9: ``python -m qnet_addon fit v.npz --neurons auto --bricks auto
--target-rmse 0.0575 --seconds 120 --seed 0 -o m.npz`` ran for 13 minutes
(a batched torch.linalg.solve deadlocked in MKL with more than one thread).
Each run is that command in a child process with ``OMP_NUM_THREADS`` =
--threads; the watchdog kills a run that has not finished within 1.5 x its
budget + 30 s and counts it as a hang.  It prints each run's wall time, CPU
time (user + sys of the child), the reached RMSE and whether the budget held
(wall <= 1.1 x seconds + the setup constant ``SETUP_S``).
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

from qnet_addon.fitting.train import SETUP_S  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("volume")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--target-rmse", type=float, default=0.0575)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--extra", default="--neurons auto --bricks auto", help="further fit arguments")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads), MKL_NUM_THREADS=str(a.threads))
    limit = 1.5 * a.seconds + 30.0
    rows = []
    with tempfile.TemporaryDirectory(prefix="qnet_no_hang_") as tmp:
        for i in range(a.runs):
            out = os.path.join(tmp, f"m{i}.npz")
            cmd = [sys.executable, "-m", "qnet_addon", "fit", a.volume, *a.extra.split(),
                   "--target-rmse", str(a.target_rmse), "--seconds", str(a.seconds), "--seed", "0",
                   "-o", out, "--json", "--quiet"]
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            try:
                r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=limit)
                wall = time.perf_counter() - t0
                status = "ok" if r.returncode == 0 else f"exit {r.returncode}: {r.stderr.strip()[-300:]}"
                res = json.loads(r.stdout) if r.returncode == 0 else {}
            except subprocess.TimeoutExpired:
                wall, status, res = time.perf_counter() - t0, f"HUNG (killed after {limit:.0f} s)", {}
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            fit_s = res.get("model", {}).get("fit_seconds")
            rmse = (res.get("model", {}).get("training") or {}).get("rmse")
            held = fit_s is not None and fit_s <= 1.1 * a.seconds + SETUP_S
            rows.append(dict(run=i, status=status, wall=wall, cpu=cpu, fit_seconds=fit_s, rmse=rmse,
                             budget_held=held, loadavg=os.getloadavg()[0]))
            print(f"run {i:2d}: {status:6s} wall {wall:6.1f} s (fit {fit_s if fit_s is None else round(fit_s, 1)} s)"
                  f" cpu {cpu:6.1f} s rmse {rmse} budget held {held} load {os.getloadavg()[0]:.1f}", flush=True)
            if status.startswith("HUNG"):
                break
    ok = sum(r["status"] == "ok" for r in rows)
    print(f"{ok}/{a.runs} runs finished; hung: {sum(r['status'].startswith('HUNG') for r in rows)}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(runs=rows, argv=vars(a)), f, indent=1)
    return 0 if ok == a.runs else 1


if __name__ == "__main__":
    sys.exit(main())
