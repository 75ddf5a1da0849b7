#!/usr/bin/env python3
"""Whole-process figures of ``iabc compensate`` (issue #18): start-up, read / compute / write,
peak RSS, old code against new, and the paper's path in one Python process.

    python bench/whole_process.py imports CAL [--trees old=DIR new=DIR] [--repeat 3]
    python bench/whole_process.py whole BAG CAL [--trees ...] [--modes old new ...] [--repeat 3]
    python bench/whole_process.py stages BAG CAL [--window-points N] [--workers N]
    python bench/whole_process.py paper BAG CAL [--repeat 2]

``--trees NAME=DIR`` runs the code of a source tree (``git archive <commit> | tar -x -C DIR``:
the package as committed, without anyone's uncommitted edits; ``PYTHONPATH=DIR``); the
default is this checkout as ``new``. Every child is timed with ``os.wait4`` (wall, user +
sys CPU of the child and of its workers, peak RSS of the largest process), and for modes
with workers the RSS / PSS summed over the process tree is sampled every 0.2 s. The
1-minute load average is read before every run: the machine's two cores are shared, so
the CPU time is the stable figure and wall times depend on the load; modes are run
interleaved, round after round. ``whole --check`` compares every output bag with the first
mode's (message by message: topic, type, log time, bytes).

Modes (``whole``): ``old`` / ``new`` (``iabc compensate`` of that tree, its defaults),
``new-w2`` (``--workers 2``), ``new-whole`` (``--window-points 0``: the whole scan at once),
``new-win=N`` (``--window-points N``), ``new-jit`` (``IABC_NO_AOT=1``: Numba's JIT instead of
the kernels built ahead of time by ``iabc build-kernels``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def load1() -> float:
    return os.getloadavg()[0]


def env_for(tree: Path) -> dict:
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)    # as a user runs it: the bytecode cached
    env["PYTHONPATH"] = str(tree)
    env.setdefault("HOME", "/root")
    return env


def _tree_mem(root: int) -> tuple[int, int]:
    """(sum of RSS, sum of PSS) in kB over ``root`` and its descendants."""
    pids, frontier = [], [root]
    while frontier:
        p = frontier.pop()
        pids.append(p)
        try:
            for t in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{t}/children") as f:
                    frontier += [int(c) for c in f.read().split()]
        except OSError:
            pass
    rss = pss = 0
    for p in pids:
        try:
            with open(f"/proc/{p}/smaps_rollup") as f:
                for line in f:
                    if line.startswith("Rss:"):
                        rss += int(line.split()[1])
                    elif line.startswith("Pss:"):
                        pss += int(line.split()[1])
        except OSError:
            pass
    return rss, pss


#: runs ``argv[2:]`` as its child and writes the child's wait4 figures to ``argv[1]``. A child
#: started directly by a large process reports that process's peak RSS as its own
#: ``ru_maxrss`` (Linux keeps the larger of the old and new memory at ``exec``; subprocess
#: forks or vforks this process first), so the command is started from this small one.
_LAUNCHER = """
import json, os, sys, time
t = time.perf_counter()
pid = os.fork()
if pid == 0:
    os.execvp(sys.argv[2], sys.argv[2:])
_, status, ru = os.wait4(pid, 0)
with open(sys.argv[1], "w") as f:
    json.dump({"wall_s": time.perf_counter() - t, "user_s": ru.ru_utime, "sys_s": ru.ru_stime,
               "maxrss_kb": ru.ru_maxrss, "rc": os.waitstatus_to_exitcode(status)}, f)
"""


def run_child(cmd: list[str], env: dict, sample_tree: bool = False, cwd: str | None = None) -> dict:
    """Wall, CPU (user + sys, children included), peak RSS (largest process) of ``cmd``,
    started by a small launcher process (see ``_LAUNCHER``)."""
    import tempfile

    load = load1()
    fd, rpath = tempfile.mkstemp(prefix="iabc_rusage_", suffix=".json")
    os.close(fd)
    p = subprocess.Popen([PY, "-c", _LAUNCHER, rpath, *cmd], env=env, cwd=cwd,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = [0, 0]
    out: list[str] = []
    err: list[str] = []
    readers = [threading.Thread(target=lambda: out.extend(p.stdout), daemon=True),
               threading.Thread(target=lambda: err.extend(p.stderr), daemon=True)]
    for r in readers:
        r.start()
    done = threading.Event()
    if sample_tree:
        def sample():                      # never waits for the child: wait4 below reaps it
            while not done.is_set():
                r, s = _tree_mem(p.pid)
                peak[0], peak[1] = max(peak[0], r), max(peak[1], s)
                done.wait(0.2)
        threading.Thread(target=sample, daemon=True).start()
    p.wait()
    done.set()
    for r in readers:
        r.join(5)
    try:
        with open(rpath) as f:
            ru = json.load(f)
    finally:
        os.unlink(rpath)
    p.returncode = ru["rc"]
    res = {"wall_s": ru["wall_s"], "cpu_s": ru["user_s"] + ru["sys_s"], "user_s": ru["user_s"],
           "sys_s": ru["sys_s"], "maxrss_mb": ru["maxrss_kb"] / 1024, "load1": load,
           "rc": p.returncode, "stdout": "".join(out)[-2000:]}
    if sample_tree:   # the launcher (~10 MB) is part of the sampled tree
        res["tree_rss_mb"], res["tree_pss_mb"] = peak[0] / 1024, peak[1] / 1024
    if p.returncode:
        res["stderr"] = "".join(err)[-1500:]
    return res


def bag_digest(bag: Path) -> tuple[int, str]:
    """(messages, sha256 of every message's topic, type, log time and bytes, in order)."""
    sys.path.insert(0, str(ROOT))
    from iabc_ros.io.bag import _bag_sources, _open_reader

    h = hashlib.sha256()
    n = 0
    for src in _bag_sources(Path(bag)):
        with _open_reader(src) as reader:
            for c, t, raw in reader.messages():
                h.update(f"{c.topic}\0{c.msgtype}\0{int(t)}\0{len(raw)}\0".encode())
                h.update(bytes(raw))
                n += 1
    return n, h.hexdigest()


def _file_sha(path: Path) -> str:
    """sha256 of a file, read in 1 MB blocks: this process stays small, because a child it
    starts inherits its peak RSS into the child's ``ru_maxrss`` (Linux counts the memory of
    the forked copy before ``exec``)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def parse_trees(items: list[str] | None) -> dict[str, Path]:
    trees = {"new": ROOT}
    for it in items or []:
        name, _, d = it.partition("=")
        trees[name] = Path(d).resolve()
    return trees


def _emit(res: dict, json_path: str | None) -> None:
    show = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in res.items()
            if k not in ("stdout",)}
    print(json.dumps(show), flush=True)
    if json_path:
        with open(json_path, "a") as f:
            f.write(json.dumps(res) + "\n")


# --------------------------------------------------------------------------- imports
#: start-up of each entry point: what runs before the first message is read
IMPORT_SNIPPETS = {
    "iabc compensate": "from iabc_ros.cli import parser; parser.build_parser(); "
                       "import iabc_ros.cli.compensate; "
                       "from iabc_ros.calibration.calibfile import load_calibration; "
                       "load_calibration(CAL, load_model='lazy')",
    "iabc verify": "from iabc_ros.cli import parser; parser.build_parser(); "
                   "import iabc_ros.cli.verify; "
                   "from iabc_ros.calibration.calibfile import load_calibration; "
                   "load_calibration(CAL, load_model='lazy')",
    "compensation node (import)": "import iabc_ros.nodes.compensation_node",
    "compensation node (import + calibration)":
        "import iabc_ros.nodes.compensation_node; "
        "from iabc_ros.calibration.calibfile import load_calibration; "
        "load_calibration(CAL, load_model='lazy')",
    "compensation node (import + calibration + kernels)":
        "import iabc_ros.nodes.compensation_node as n; "
        "from iabc_ros.calibration.calibfile import load_calibration; "
        "load_calibration(CAL, load_model='lazy'); n.warm_up_kernels(); n.warm_up_clouds(); "
        "from iabc_ros.io.fastinput import ProfileDecoder; ProfileDecoder().warm_up()",
    "calibration node (import)": "import iabc_ros.nodes.calibration_node",
}


def cmd_imports(a) -> None:
    trees = parse_trees(a.trees)
    for r in range(a.repeat):
        for name, code in IMPORT_SNIPPETS.items():
            for tree_name, tree in trees.items():
                code_ = ("import time, sys; t = time.perf_counter(); "
                         + code.replace("CAL", repr(str(a.cal)))
                         + "; print(time.perf_counter() - t, 'sklearn' in sys.modules, "
                           "'skops.io' in sys.modules, "
                           "'rosbags.typesys.stores.ros2_jazzy' in sys.modules)")
                res = run_child([PY, "-c", code_], env_for(tree), cwd="/tmp")
                res.update(what=name, tree=tree_name, round=r)
                if res["rc"] == 0:
                    dt, skl, sko, jazzy = res["stdout"].split()
                    res.update(in_process_s=float(dt), sklearn=skl == "True",
                               skops=sko == "True", jazzy_store=jazzy == "True")
                _emit(res, a.json)


# --------------------------------------------------------------------------- whole
def _mode_cmd(mode: str, bag: Path, cal: Path, out: Path,
              storage: str) -> tuple[str, list[str], dict]:
    tree, _, variant = mode.partition("-")
    cmd = [PY, "-m", "iabc_ros.cli", "-q", "compensate", str(bag), "--calibration", str(cal),
           "--out", str(out), "--storage", storage]
    env = {}
    if variant == "jit":
        env["IABC_NO_AOT"] = "1"
    elif variant == "w2":
        cmd += ["--workers", "2"]
    elif variant == "whole":
        cmd += ["--window-points", "0"]
    elif variant.startswith("win="):
        cmd += ["--window-points", variant[4:]]
    elif variant:
        raise SystemExit(f"unknown mode {mode}")
    return tree, cmd, env


def cmd_whole(a) -> None:
    trees = parse_trees(a.trees)
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    ref = None
    for r in range(a.repeat):
        for mode in a.modes:
            tree, _, _ = _mode_cmd(mode, a.bag, a.cal, Path("x"), a.storage)
            d = work / mode
            shutil.rmtree(d, ignore_errors=True)
            d.mkdir()
            out = d / "out"                 # the same output name for every mode: whole files
            _, cmd, extra = _mode_cmd(mode, a.bag, a.cal, out, a.storage)
            res = run_child(cmd, {**env_for(trees[tree]), **extra}, sample_tree="w2" in mode,
                            cwd=str(work))
            res.update(mode=mode, round=r, bag=str(a.bag))
            if res["rc"] == 0 and a.check:
                n, dig = bag_digest(out)
                if ref is None:
                    ref = (mode, dig)
                res["messages"] = n
                res["same_as"] = ref[0]
                res["same"] = dig == ref[1]
                res["files"] = {f.name: _file_sha(f) for f in sorted(out.iterdir())}
            if not a.keep:
                shutil.rmtree(d, ignore_errors=True)
            _emit(res, a.json)


# --------------------------------------------------------------------------- stages
def cmd_stages(a) -> None:
    """In process: load the calibration, then the replay; its seconds and CPU seconds per
    stage (read = pass 1 into the spool; plan = the checks, synchronisation and normal
    statistics; compensate_write = the windows, their clouds and the writes)."""
    import resource

    sys.path.insert(0, str(ROOT))
    t0, c0 = time.perf_counter(), time.process_time()
    from iabc_ros.app.replay import DEFAULT_WINDOW_POINTS, ReplayOptions, compensate_bag
    from iabc_ros.calibration.calibfile import load_calibration

    cal = load_calibration(a.cal, load_model="lazy")
    t_imp, c_imp = time.perf_counter() - t0, time.process_time() - c0
    out = Path(a.work) / "stages_out"
    shutil.rmtree(out, ignore_errors=True)
    load = load1()
    opts = ReplayOptions(window_points=a.window_points if a.window_points is not None
                         else DEFAULT_WINDOW_POINTS, workers=a.workers, threads=a.threads)
    ch0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = compensate_bag(a.bag, cal, out, options=opts, storage=a.storage,
                       input_kwargs={"time_offset_s": cal.time_offset_s})
    ch1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    res = dict(r.times)
    res.update(imports_s=t_imp, imports_cpu_s=c_imp, n_points=r.n_points, windows=r.n_windows,
               workers_cpu_s=(ch1.ru_utime - ch0.ru_utime) + (ch1.ru_stime - ch0.ru_stime),
               maxrss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
               load1=load, window_points=opts.window_points, workers=a.workers)
    shutil.rmtree(out, ignore_errors=True)
    _emit(res, a.json)


# --------------------------------------------------------------------------- paper
def cmd_paper(a) -> None:
    """The paper's path in this process: read the bag (rosbags, message by message) +
    synchronise + Open3D KD-tree normals (knn 30) + features + two HGBM predictions (one per
    target: scikit-learn HistGradientBoostingRegressor, 300 iterations, 31 leaves, fitted
    beforehand on 50 k points of this scan against the calibration's table: not timed) +
    the forward model. Beside it, this package's path in the same process: the batched
    reader + synchronise + the organised normals + the table (``compensate_cell_points``)."""
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from iabc_ros.app.compensate import compensate_cell_points
    from iabc_ros.calibration.calibfile import load_calibration
    from iabc_ros.calibration.features import features_from_normals
    from iabc_ros.compensation.normals import laser_emitter_positions, normals_open3d
    from iabc_ros.core.geometry import lds_to_workpiece
    from iabc_ros.core.sync import synchronise
    from iabc_ros.io.bag import read_cell_bag

    cal = load_calibration(a.cal, load_model="lazy")
    import open3d  # noqa: F401  (imported before timing, like scikit-learn)
    from sklearn.ensemble import HistGradientBoostingRegressor

    def features(fast: bool):
        scan, enc, _ = read_cell_bag(a.bag, fast=fast)
        pts = synchronise(scan, enc, time_offset_s=cal.time_offset_s)
        t_read = time.perf_counter()
        he = cal.hand_eye
        P0 = lds_to_workpiece(pts.x_s, pts.z_s, pts.tool_position, he)
        L = laser_emitter_positions(pts.tool_position, he, cal.emitter_z)
        n = normals_open3d(P0, L)
        return pts, features_from_normals(pts.x_s, pts.z_s, n @ he.rotation, cal.emitter_z), t_read

    # the two HGBM models (fitted once, not timed)
    pts, X, _ = features(True)
    ok = np.all(np.isfinite(X), axis=1)
    idx = np.random.default_rng(0).choice(np.flatnonzero(ok), size=min(50_000, int(ok.sum())),
                                          replace=False)
    Y = cal.model_table.predict(X[idx])
    models = [HistGradientBoostingRegressor(max_iter=a.max_iter, max_leaf_nodes=31,
                                            random_state=0).fit(X[idx], Y[:, j]) for j in range(2)]
    compensate_cell_points(pts, cal, threads=a.threads)           # kernels loaded, not timed
    for r in range(a.repeat):
        res: dict = {"round": r, "load1": load1(), "n_points": pts.n_points}
        c0, t0 = time.process_time(), time.perf_counter()
        scan, enc, _ = read_cell_bag(a.bag)
        pts = synchronise(scan, enc, time_offset_s=cal.time_offset_s)
        compensate_cell_points(pts, cal, threads=a.threads)
        res["ours_s"], res["ours_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
        for tag, fast in (("paper", False), ("paper_fastread", True)):
            c0, t0 = time.process_time(), time.perf_counter()
            pts, X, t_read = features(fast)
            ok = np.all(np.isfinite(X), axis=1)
            D = np.zeros((X.shape[0], 2))
            for j in range(2):
                D[ok, j] = models[j].predict(X[ok])
            lds_to_workpiece(pts.x_s + D[:, 0], pts.z_s + D[:, 1], pts.tool_position, cal.hand_eye)
            res[f"{tag}_s"], res[f"{tag}_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
            res[f"{tag}_read_sync_s"] = t_read - t0
        _emit(res, a.json)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("imports")
    p.add_argument("cal", type=Path)
    for name in ("whole", "stages", "paper"):
        q = sub.add_parser(name)
        q.add_argument("bag", type=Path)
        q.add_argument("cal", type=Path)
        q.add_argument("--threads", type=int, default=2)
        q.add_argument("--storage", default="sqlite3")
        q.add_argument("--work", default="/tmp/iabc_whole_process")
    for q in (p, sub.choices["whole"], sub.choices["paper"]):
        q.add_argument("--repeat", type=int, default=2)
    for q in (p, sub.choices["whole"]):
        q.add_argument("--trees", nargs="+", default=None, metavar="NAME=DIR")
    sub.choices["paper"].add_argument("--max-iter", type=int, default=300,
                                      help="HGBM iterations of the paper's models (300)")
    w = sub.choices["whole"]
    w.add_argument("--modes", nargs="+", default=["old", "new"])
    w.add_argument("--check", action="store_true", help="compare every output with the first mode's")
    w.add_argument("--keep", action="store_true", help="keep the output bags")
    s = sub.choices["stages"]
    s.add_argument("--window-points", type=int, default=None)
    s.add_argument("--workers", type=int, default=1)
    for q in sub.choices.values():
        q.add_argument("--json", default=None, help="also append JSON lines here")
    a = ap.parse_args(argv)
    {"imports": cmd_imports, "whole": cmd_whole, "stages": cmd_stages, "paper": cmd_paper}[a.cmd](a)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
