"""Which batched SPD solve the fitter uses: speed, and whether it can deadlock.

    python bench/bench_solve.py [--reps 20] [--watchdog 60] [--out results.json]

The fitter solves two batched symmetric positive definite systems per step:
the damped LM normal equations (B bricks x 4H unknowns) and the ridge output
layer (B x H+1).  With more than one CPU thread a batched ``torch.linalg.solve``
runs MKL's getrf inside torch's OpenMP parallel_for and can deadlock or print
"Parameter 6 was incorrect on entry to DLASWP" (pytorch#141358, #142815).
Every (variant, shape) runs in its own child process under a watchdog, so a
hang shows as TIMEOUT instead of stopping the benchmark.  Variants:

* ``lu``        torch.linalg.solve, batched, the process's threads (the old code);
* ``chol``      cholesky_ex + cholesky_solve, batched, the process's threads;
* ``per``       one torch.linalg.solve per matrix, the process's threads;
* ``lu1``       torch.linalg.solve, batched, torch pinned to one thread;
* ``chol1``     cholesky_ex + cholesky_solve pinned to one thread
                (``qnet_addon.fitting.train._spd_solve``, the choice).
"""
import argparse
import json
import os
import subprocess
import sys
import time

CHILD = r"""
import sys, time, torch
HERE = sys.argv[1]
sys.path.insert(0, HERE)
mode, B, P, reps, threads = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6])
torch.set_num_threads(threads)
from qnet_addon.fitting.train import _spd_solve
g = torch.Generator().manual_seed(0)
J = torch.randn(B, 4 * P, P, dtype=torch.float64, generator=g)
A = J.transpose(1, 2) @ J + 1e-3 * torch.eye(P, dtype=torch.float64)
b = torch.randn(B, P, 1, dtype=torch.float64, generator=g)

def pinned(fn):
    n = torch.get_num_threads(); torch.set_num_threads(1)
    try: return fn()
    finally: torch.set_num_threads(n)

def chol():
    L, _ = torch.linalg.cholesky_ex(A); return torch.cholesky_solve(b, L)

fns = {"lu": lambda: torch.linalg.solve(A, b), "chol": chol,
       "per": lambda: torch.stack([torch.linalg.solve(A[k], b[k]) for k in range(B)]),
       "lu1": lambda: pinned(lambda: torch.linalg.solve(A, b)),
       "chol1": lambda: _spd_solve(torch, A, b)[0]}
fn = fns[mode]
ref = torch.linalg.solve(A[0], b[0]) if False else None
t = time.perf_counter()
for _ in range(reps):
    x = fn()
dt = (time.perf_counter() - t) / reps
res = (A @ x - b).norm() / b.norm()
print(f"{dt * 1e3:.4f} {float(res):.3e}")
"""

SHAPES = ((216, 16), (216, 64), (64, 129), (27, 257), (8, 512))
VARIANTS = ("lu", "chol", "per", "lu1", "chol1")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--watchdog", type=float, default=60.0, help="seconds before a child counts as hung")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    rows = []
    for B, P in SHAPES:
        for v in VARIANTS:
            t0 = time.perf_counter()
            try:
                r = subprocess.run([sys.executable, "-c", CHILD, root, v, str(B), str(P), str(a.reps), str(a.threads)],
                                   capture_output=True, text=True, timeout=a.watchdog)
                parts = r.stdout.split()
                ms, res = (float(parts[0]), float(parts[1])) if r.returncode == 0 and len(parts) == 2 else (None, None)
                status = "ok" if ms is not None else f"exit {r.returncode}"
                if "DLASWP" in r.stderr:
                    status += " (MKL DLASWP error)"
            except subprocess.TimeoutExpired:
                ms, res, status = None, None, f"TIMEOUT > {a.watchdog:.0f} s (hung)"
            rows.append(dict(batch=B, size=P, variant=v, ms_per_solve=ms, rel_residual=res, status=status,
                             wall=time.perf_counter() - t0))
            print(f"B={B:4d} P={P:4d} {v:6s} " + (f"{ms:9.3f} ms  residual {res:.1e}" if ms is not None else status),
                  flush=True)
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} CPUs, torch threads {a.threads}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(rows=rows, loadavg=load, threads=a.threads), f, indent=1)


if __name__ == "__main__":
    main()
