"""Kill the long jobs at random points and count what survives and what is left corrupt.

For each job (collect with 2 workers, train, eval with 2 workers, deploy-sim with its policy
server) the script starts the real `geosem` command, sends SIGKILL or SIGTERM (drawn at random)
to the command's process at a random moment of its run (uniform between 1 s and 80 % of an
uninterrupted run's duration, measured first), and then checks:

- surviving processes: descendants of the killed command still running 5 s after the signal;
- corrupt outputs: an output that exists but does not read (a dataset that fails validation or
  a chunk read, a run folder whose config, metrics or `last` checkpoint does not load, an
  eval_info.json that does not parse, an .rrd that `rerun rrd verify` refuses), or a next run
  that cannot continue, or partial files still there after it.

    .venv/bin/python bench/kill_points.py                 # 10 points per job (about 20 minutes)
    .venv/bin/python bench/kill_points.py --points 1 --jobs train,eval

Prints one line per kill and a table of the figures; exits 1 when any figure is not 0.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GRACE_S = 5.0
HANG_S = 120.0  # a signalled command still running after this long hangs
ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
TINY = ["image_size=[32,32]", "aux_size=[16,32]", "depth=2", "video_dim=32", "video_ffn=64", "action_dim_model=32",
        "action_ffn=64", "heads=2", "head_dim=16", "chunk_size=8", "future_frames=2", "frame_stride=4",
        "autoencoder.widths=[8,8,8]", "dense.features=8", "dense.reassemble_channels=[4,4]", "num_threads=1",
        "val_windows=4", "log_every=1", "val_every=4", "ckpt_every=2"]


def geosem(*args) -> list[str]:
    return [sys.executable, "-m", "geosem_cli.main", *map(str, args)]


def descendants(pid: int) -> set[int]:
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - out
        out |= frontier
    return out


def running(pids) -> set[int]:
    alive = set()
    for p in pids:
        try:
            if Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
                alive.add(p)
        except OSError:
            pass
    return alive


def run(cmd, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=timeout)


def kill_at(cmd, delay_s: float, sig: int) -> tuple[int, int | None]:
    """Start cmd, signal its process after delay_s (unless it ended); (survivors, its exit code).
    One still running HANG_S after the signal counts as a survivor (exit code None) and is killed."""
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    end = time.monotonic() + delay_s
    family: set[int] = set()
    while time.monotonic() < end and proc.poll() is None:
        family |= descendants(proc.pid)
        time.sleep(0.05)
    if proc.poll() is not None:
        return 0, proc.returncode  # finished before the kill point: nothing to count
    family |= descendants(proc.pid)
    proc.send_signal(sig)
    try:
        proc.wait(HANG_S)
        code, deadline = proc.returncode, time.monotonic() + GRACE_S
    except subprocess.TimeoutExpired:  # it hangs: a survivor itself, with no grace left for its family
        family |= descendants(proc.pid) | {proc.pid}
        code, deadline = None, time.monotonic()
    while running(family) and time.monotonic() < deadline:
        time.sleep(0.1)
    survivors = running(family)
    for p in survivors:  # leave the machine clean for the next point
        os.kill(p, signal.SIGKILL)
    proc.wait()
    return len(survivors), code


def partials(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if ".partial" in p.name or p.name.endswith(".tmp"))


# --- the jobs: (command, check of what the kill left, the next run) --------------------------------
def check_dataset(path: Path) -> str | None:
    from geosem_common.dataset_info import check_chunks
    from geosem_common.schema import SchemaError

    if not path.exists():
        return None
    try:
        damaged = check_chunks(path)["damaged"]
    except SchemaError as e:
        return f"dataset does not read: {e}"
    return f"damaged chunks {damaged}" if damaged else None


class Collect:
    name = "collect"

    def __init__(self, work: Path):
        self.out = work / "collect" / "X.hdf5"
        self.out.parent.mkdir(parents=True)

    def reset(self) -> None:
        self.out.unlink(missing_ok=True)  # not the partial files: the next run must remove those

    def command(self):
        return geosem("collect", "easy-pick", "--episodes", 30, "--workers", 2, "--resolution", 32, "--out", self.out)

    def after(self) -> str | None:
        problem = check_dataset(self.out)
        if problem:
            return problem
        done = run(geosem("collect", "easy-pick", "-n", 1, "--resolution", 32, "--out", self.out, "--overwrite"))
        if done.returncode != 0 or check_dataset(self.out):
            return f"the next collection failed: {done.stderr[-300:]}"
        left = partials(self.out.parent)
        return f"left behind after the next run: {left}" if left else None


class Train:
    name = "train"

    def __init__(self, work: Path, data: Path):
        self.data, self.out = data, work / "train" / "run"

    def reset(self) -> None:
        shutil.rmtree(self.out, ignore_errors=True)

    def command(self, resume: bool = False):
        return geosem("train", self.data, "--out", self.out, "--recipe", "paper", "--steps", 8, "--ae-steps", 30,
                      "--batch-size", 4, "--no-progress", *(["--resume"] if resume else []), *TINY)

    def after(self) -> str | None:
        from model.training import checkpoint as ckpt

        if not self.out.exists():
            return None
        try:
            if (self.out / "config.json").exists():
                json.loads((self.out / "config.json").read_text())
            if (self.out / "metrics.jsonl").exists():
                [json.loads(line) for line in (self.out / "metrics.jsonl").read_text().splitlines()]
            last = ckpt.last_step_folder(self.out)
            if last is not None:
                ckpt.load(last)
        except Exception as e:  # noqa: BLE001 - any failure to read is what is counted
            return f"run folder does not read: {type(e).__name__}: {e}"
        done = run(self.command(resume=(self.out / "config.json").exists()))
        if done.returncode != 0:
            return f"the resumed run failed: {done.stderr[-300:]}"
        recs = [json.loads(line) for line in (self.out / "metrics.jsonl").read_text().splitlines()]
        keys = [(r.get("stage"), r.get("split"), r.get("step")) for r in recs if r.get("stage") != "summary"]
        if len(keys) != len(set(keys)):
            return "metrics.jsonl repeats records after the resume"
        left = partials(self.out)
        return f"left behind after the resume: {left}" if left else None


class Eval:
    name = "eval"

    def __init__(self, work: Path):
        self.out = work / "eval" / "E"

    def reset(self) -> None:
        shutil.rmtree(self.out, ignore_errors=True)

    def command(self):
        return geosem("eval", "--policy", "expert", "--task", "easy-pick", "--episodes", 8, "--max-steps", 25,
                      "--resolution", 32, "--workers", 2, "--out", self.out, "--no-progress")

    def after(self) -> str | None:
        info = self.out / "eval_info.json"
        if info.exists():
            try:
                json.loads(info.read_text())
            except json.JSONDecodeError as e:
                return f"eval_info.json does not parse: {e}"
        done = run(self.command())
        if done.returncode != 0:
            return f"the continued evaluation failed: {done.stderr[-300:]}"
        episodes = json.loads(info.read_text())["episodes"]
        if len(episodes) != 8 or len({e["seed"] for e in episodes}) != 8:
            return f"the continued evaluation holds {len(episodes)} episodes"
        left = partials(self.out)
        return f"left behind after the next run: {left}" if left else None


class Deploy:
    name = "deploy-sim"

    def __init__(self, work: Path, checkpoint: Path):
        self.checkpoint, self.rrd = checkpoint, work / "deploy" / "D.rrd"
        self.rrd.parent.mkdir(parents=True)

    def reset(self) -> None:
        self.rrd.unlink(missing_ok=True)

    def command(self):
        return geosem("deploy-sim", self.checkpoint, "--task", "easy-pick", "--max-steps", 40, "--no-realtime",
                      "--rrd", self.rrd)

    def verify(self) -> str | None:
        if not self.rrd.exists():
            return None
        done = run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(self.rrd)], timeout=120)
        return None if done.returncode == 0 else f"the recording does not verify: {done.stderr[-300:]}"

    def after(self) -> str | None:
        problem = self.verify()
        if problem:
            return problem
        self.rrd.unlink(missing_ok=True)
        done = run(self.command())
        if done.returncode != 0 or not self.rrd.exists() or self.verify():
            return f"the next deployment failed: {done.stderr[-300:]}"
        left = partials(self.rrd.parent)
        return f"left behind after the next run: {left}" if left else None


def prepare(work: Path, needed: set[str]) -> dict:
    """The dataset train reads and the checkpoint deploy-sim serves (one short uninterrupted run)."""
    out = {}
    if needed & {"train", "deploy-sim"}:
        data = work / "data.hdf5"
        done = run(geosem("collect", "easy-pick", "-n", 6, "--resolution", 32, "--out", data))
        assert done.returncode == 0, done.stderr
        out["data"] = data
    if "deploy-sim" in needed:
        base = work / "base_run"
        done = run(geosem("train", out["data"], "--out", base, "--recipe", "paper", "--steps", 2, "--ae-steps", 5,
                          "--batch-size", 4, "--no-progress", *TINY))
        assert done.returncode == 0, done.stderr
        out["checkpoint"] = base
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=10, help="Kill points per job.")
    ap.add_argument("--jobs", default="collect,train,eval,deploy-sim")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", type=Path, default=None, help="Where the outputs go (default: a temporary folder).")
    args = ap.parse_args(argv)
    jobs = args.jobs.split(",")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="geosem-kill-"))
    work.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    ready = prepare(work, set(jobs))
    makers = {"collect": lambda: Collect(work), "train": lambda: Train(work, ready["data"]),
              "eval": lambda: Eval(work), "deploy-sim": lambda: Deploy(work, ready["checkpoint"])}
    figures = {}
    for name in jobs:
        job = makers[name]()
        # the uninterrupted run's duration bounds the kill points, so that each lands while it works
        job.reset()
        t0 = time.monotonic()
        done = run(job.command())
        assert done.returncode == 0, f"{name} fails without a kill: {done.stderr[-500:]}"
        window = (1.0, max(1.5, 0.8 * (time.monotonic() - t0)))
        tally = {"points": 0, "killed": 0, "sigkill": 0, "sigterm": 0, "surviving": 0, "corrupt": 0}
        for i in range(args.points):
            delay = rng.uniform(*window)
            sig = rng.choice([signal.SIGKILL, signal.SIGTERM])
            job.reset()
            survivors, code = kill_at(job.command(), delay, sig)
            problem = job.after()
            killed = code is not None and code != 0
            tally["points"] += 1
            tally["killed"] += int(killed)
            tally["sigkill" if sig == signal.SIGKILL else "sigterm"] += int(killed)
            tally["surviving"] += survivors
            tally["corrupt"] += int(problem is not None)
            print(f"{name:<10} point {i + 1:2d}: {sig.name} at {delay:5.1f} s -> exit {code}, "
                  f"{survivors} surviving, {problem or 'outputs intact'}", flush=True)
        figures[name] = tally
    print(f"\n{'job':<10} {'points':>6} {'killed':>6} {'SIGKILL':>7} {'SIGTERM':>7} {'surviving':>9} {'corrupt':>7}")
    for name, t in figures.items():
        print(f"{name:<10} {t['points']:>6} {t['killed']:>6} {t['sigkill']:>7} {t['sigterm']:>7} "
              f"{t['surviving']:>9} {t['corrupt']:>7}")
    print("(killed: points that landed while the job ran; surviving: processes alive 5 s after the signal; "
          "corrupt: outputs that do not read or do not continue)")
    return figures


if __name__ == "__main__":
    result = main()
    sys.exit(0 if all(t["surviving"] == 0 and t["corrupt"] == 0 for t in result.values()) else 1)
