"""A seeded fuzz of the CLI (issue 11): random malformed arguments and files.

For every command line: no traceback (``cli.main`` raises nothing), exit status 0 or 2, an error is one
line ``error: ...`` on stderr, and the files that were there before are byte for byte the same after a
failure (after a success, only the outputs the command printed may have changed).  A few hundred
command lines in about ten seconds: the inputs are tiny and most lines fail in argument checking."""
import json
import os
import random

import numpy as np
import pytest

from qnet_addon import cli
from tests.test_bad_input_cli import digest

CASES = 240



@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Good and bad inputs, and old outputs that must survive every failed command."""
    w = tmp_path_factory.mktemp("fuzz")
    x = np.stack(np.meshgrid(*[np.arange(8.0)] * 3, indexing="ij"), axis=-1)
    d = np.exp(-((x - 3.5) ** 2).sum(-1) / 5.0).astype(np.float32)
    np.savez(w / "v.npz", density=d, index_to_world=np.eye(4))
    np.savez(w / "nan.npz", density=np.full((2, 2, 2), np.nan, np.float32), index_to_world=np.eye(4))
    np.savez(w / "zero.npz", density=np.zeros((2, 2, 2), np.float32), index_to_world=np.eye(4))
    np.savez(w / "cplx.npz", density=np.ones((2, 2, 2), np.complex64), index_to_world=np.eye(4))
    np.savez(w / "sing.npz", density=d, index_to_world=np.zeros((4, 4)))
    np.savez(w / "flat.npz", density=d[0], index_to_world=np.eye(4))
    (w / "trunc.npz").write_bytes((w / "v.npz").read_bytes()[:300])
    (w / "garbage.npz").write_bytes(os.urandom(500))
    (w / "empty.npz").write_bytes(b"")
    (w / "garbage.vdb").write_bytes(os.urandom(300))
    (w / "adir.npz").mkdir()
    cam = {"matrix_world": [[1, 0, 0, 3.5], [0, 1, 0, 3.5], [0, 0, 1, 30], [0, 0, 0, 1]],
           "resolution_x": 12, "resolution_y": 9}
    (w / "cam.json").write_text(json.dumps(cam))
    bad_cams = {"c_bin.json": bytes(range(256)), "c_empty.json": b"", "c_list.json": b"[1]",
                "c_text.json": b"hello", "c_nan.json": json.dumps({**cam, "lens": float("nan")}).encode(),
                "c_res.json": json.dumps({**cam, "resolution_x": 1e12}).encode(),
                "c_zero.json": json.dumps({**cam, "resolution_y": 0}).encode(),
                "c_key.json": json.dumps({**cam, "bogus": 1}).encode(),
                "c_mat.json": json.dumps({**cam, "matrix_world": [[1, 2], [3, 4]]}).encode(),
                "c_type.json": json.dumps({**cam, "type": "PANO"}).encode(),
                "c_inside.json": json.dumps({**cam, "matrix_world": [[1, 0, 0, 3.5], [0, 1, 0, 3.5],
                                                                     [0, 0, 1, 3.5], [0, 0, 0, 1]]}).encode()}
    for name, data in bad_cams.items():
        (w / name).write_bytes(data)
    (w / "afile").write_text("not a folder")
    for name in ("old.npy", "old.exr", "old.png", "old.npz", "old.json", "old_qnet.exr", "old_dda.exr",
                 "old_relerr.exr", "old_Terr.exr", "old_error.png"):
        (w / name).write_bytes(b"previous " + name.encode())
    from qnet_addon.fitting.train import fit
    from qnet_addon.io.volume import Volume
    fit(Volume(d, np.eye(4)), neurons=4, seconds=3, max_iter=3).save(w / "m.npz")
    return w


NUMBERS = ("nan", "inf", "-inf", "-1", "0", "1e400", "x", "", "1.5", "2", "1e30", "0x10")
INPUTS = ("missing.npz", "adir.npz", "garbage.npz", "empty.npz", "trunc.npz", "nan.npz", "zero.npz", "cplx.npz",
          "sing.npz", "flat.npz", "garbage.vdb", "cam.json", "afile", "", "m.npz")
OUTPUTS = ("old.npy", "old.exr", "t.png", "adir.npz", "afile/t.npy", "/proc/t.npy", "v.npz", "cam.json",
           "new/sub/t.npy", "old", "", "old.npz", "afile/m.npz", "m.npy", "/proc/m.npz", "e.vdb", "c.npz",
           "old.json")
#: Per command: a line that works, and the bad values each of its options may take instead.
VALID = {
    "render": (["-o", "t.npy", "--camera-json", "cam.json"],
               {"-o": OUTPUTS, "--camera-json": ("missing.json", "adir.npz", "v.npz", "c_bin.json", "c_empty.json",
                                                 "c_list.json", "c_text.json", "c_nan.json", "c_res.json",
                                                 "c_zero.json", "c_key.json", "c_mat.json", "c_type.json",
                                                 "c_inside.json"),
                "--resolution": ("16x12", "0x0", "-5x4", "axb", "20000x20000", "100000x100000", "3x", "1x1"),
                "--percentage": NUMBERS, "--density-multiplier": NUMBERS, "--slack": NUMBERS,
                "--preview": ("p.png", "p.jpg", "old.png", "t.npy", "afile/p.png", "adir.npz", "cam.json", "old_error.png"),
                "--method": ("dda", "qnet", "both", "midpoint", "nope"),
                "--model": ("m.npz", "v.npz", "garbage.npz", "missing.npz", "trunc.npz"),
                "--backend": ("numpy", "torch", "bogus", "dda=numpy", "x=y", "qnet=numpy"),
                "--interpolation": ("nearest", "cubic"), "--frame": ("40", "x", "-3"),
                "--grid": ("density", "temperature")}),
    "fit": (["-o", "m2.npz", "--seconds", "0.3", "--neurons", "4", "--quiet"],
            {"-o": OUTPUTS, "--seconds": ("nan", "-1", "0", "x", "inf", "0.2"),
             "--neurons": ("0", "-3", "x", "100000000", "auto", "2"), "--bricks": ("1", "2", "1000", "0", "2x2", "axbxc"),
             "--target-rmse": NUMBERS, "--max-floats": ("0", "-5", "x", "100"), "--seed": ("x", "-1", "1.5", "3"),
             "--frames": ("3-1", "x", "1-2"), "--device": ("cpu", "tpu"), "--frame": ("1", "x")}),
    "export-volume": (["-o", "e.npz"], {"-o": OUTPUTS, "--frame": ("40", "x"), "--grid": ("density", "x")}),
    "export-camera": (["-o", "c.json"], {"-o": OUTPUTS, "--frame": ("40", "x"), "--camera": ("Cam",)}),
}


def _argv(rng, w):
    """A working command line with 0 to 3 things made wrong (a value, the input, a missing or extra part)."""
    def pick(xs):
        return xs[rng.randrange(len(xs))]

    cmd = pick(("render", "render", "render", "fit", "export-volume", "export-camera"))
    base, bad = VALID[cmd]
    opts = {base[i]: base[i + 1] for i in range(0, len(base) - 1, 2) if not base[i + 1].startswith("-")}
    flags = [a for a in base if a == "--quiet"]
    source = "v.npz" if cmd != "export-camera" else "x.blend"
    if cmd == "render" and rng.random() < 0.4:
        opts.update({"--method": pick(("qnet", "both")), "--model": "m.npz"})
    if cmd == "render" and rng.random() < 0.5:
        opts["--preview"] = "p.png"
    for _ in range(pick((0, 1, 1, 2, 3))):
        what = rng.random()
        if what < 0.15:
            source = pick(INPUTS)
        elif what < 0.2 and opts:
            opts.pop(pick(sorted(opts)))
        elif what < 0.25:
            flags.append(pick(("--bogus", "extra", "-o", "--allow-inside", "--json")))
        else:
            opt = pick(sorted(bad))
            opts[opt] = pick(bad[opt])
    argv = [cmd, source]
    for k, v in opts.items():
        argv += [k, v]
    return argv + flags + (["--json"] if rng.random() < 0.5 else [])


def test_random_malformed_command_lines(world, capsys, monkeypatch):
    monkeypatch.chdir(world)           # the command lines name files of the world folder
    rng = random.Random(11)
    failures = []
    for i in range(CASES):
        argv = _argv(rng, world)
        before = digest(world)
        try:
            code = cli.main(argv)
        except SystemExit as exc:      # --help only
            code = exc.code
        except BaseException as exc:   # noqa: BLE001 -- a traceback: what the test is for
            failures.append((argv, f"raised {type(exc).__name__}: {exc}"))
            capsys.readouterr()
            continue
        out, err = capsys.readouterr()
        after = digest(world)
        if code == 2:
            lines = err.strip().splitlines()
            if len(lines) != 1 or not lines[0].startswith("error: ") or "Traceback" in err:
                failures.append((argv, f"stderr {err!r}"))
            if after != before:
                changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
                failures.append((argv, f"exit 2 but changed {changed}"))
        elif code == 0:
            written = set()
            if "--json" in argv:
                result = json.loads(out)
                written = {os.path.relpath(p, world) for p in result.get("outputs", [result.get("output")]) if p}
            else:
                written = {os.path.relpath(line.split()[1], world) for line in out.splitlines()
                           if line.startswith("wrote ")}
            changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
            if not changed <= written:
                failures.append((argv, f"exit 0 changed {sorted(changed - written)} besides {sorted(written)}"))
            for name in written:          # a success is a fresh world for the next line
                if name not in before:
                    os.unlink(world / name)
        else:
            failures.append((argv, f"exit {code}: {err!r}"))
    assert not failures, "\n".join(f"{a}: {why}" for a, why in failures[:10])
