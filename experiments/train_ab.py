"""Trains several distance-network configurations side by side on one device and tabulates them.

    python experiments/train_ab.py --out outputs/ab \\
        --common "train=gpu progress=false train.self.time_budget_s=450" \\
        --arm reuse1="net=self train.self.data_reuse=1" \\
        --arm reuse4="net=self train.self.data_reuse=4"

Each arm is one `experiments/train_distance.py` process with the common overrides, then its
own (hydra syntax), started at the same time so that the arms share the machine alike: on a
GPU each gets 1 / (number of arms) of its memory (`XLA_PYTHON_CLIENT_MEM_FRACTION`, 0.9 in
all, unless the variable is set). The arms share one held-out test set per kind
(`--testset-dir`, default a temporary directory, removed at the end), so their figures compare
on the same samples. Writes, under
`--out`: `<arm>/` (the run directory: checkpoint, train.json, eval.json, eval.md, figure),
`<arm>.log`, and `ab.json` / `ab.md`: per arm its overrides, exit status, steps, training time,
the device and the evaluation's MAE, band MAE, 99th percentile and maximum error, gradient
cosine in the band (mean, median, outside the robot) and false-safe rate. Prints `ab.json`.
Exits non-zero if any arm failed (the table still lists it). An arm whose `eval.json` already
exists under `--out` is not rerun (a stopped A/B resumes).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gms_jax.provenance import atomic_write_text, git_revision

TRAIN = Path(__file__).with_name("train_distance.py")
METRICS = ("mae", "band_mae", "p99_abs_error", "max_abs_error", "grad_cosine_band",
           "grad_cosine_band_median", "grad_cosine_band_outside", "false_safe_rate")  # fmt: skip
_NAME = re.compile(r"[A-Za-z0-9_.-]+")


def parse_arm(text: str) -> tuple[str, list[str]]:
    """'name=overrides' -> (name, [override, ...])."""
    name, sep, rest = text.partition("=")
    if not sep or not _NAME.fullmatch(name):
        raise argparse.ArgumentTypeError(
            f"--arm must be NAME=\"overrides\" with NAME of letters, digits, '_', '.', '-'; "
            f"got {text!r}"
        )
    overrides = shlex.split(rest)
    loose = [o for o in overrides if "=" not in o and not o.startswith("~")]
    if loose:  # e.g. --arm net=self: the name is missing
        raise argparse.ArgumentTypeError(
            f'--arm {text!r}: {loose} are not overrides (key=value); write NAME="overrides"'
        )
    return name, overrides


def summarize(name: str, overrides: list[str], run_dir: Path, returncode: int | None) -> dict:
    """One table row from an arm's run directory (what exists of it)."""
    row: dict = {"arm": name, "overrides": " ".join(overrides), "returncode": returncode}
    train_json, eval_json = run_dir / "train.json", run_dir / "eval.json"
    if train_json.exists():
        record = json.loads(train_json.read_text())
        row |= {"kind": record.get("kind"), "steps": record.get("steps"),
                "train_time_s": record.get("train_time_s")}  # fmt: skip
    if eval_json.exists():
        ev = json.loads(eval_json.read_text())
        row |= {"device": ev.get("device"), "test_set_sha256": ev["test_set"]["sha256"]}
        row |= {k: ev["metrics"].get(k) for k in METRICS}
    return row


def markdown(rows: list[dict]) -> str:
    """The rows as a Markdown table (millimetres for errors, percent for false-safe)."""

    def cell(row, key, scale=1.0, fmt="{:.3f}"):
        v = row.get(key)
        return "-" if v is None else fmt.format(v * scale)

    mm = (1e3, "{:.2f}")
    lines = ["| arm | overrides | steps | time [s] | MAE / band MAE [mm] | p99 / max [mm] | "
             "grad cosine: mean / median / outside | false-safe [%] | status |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        status = "ok" if r["returncode"] == 0 else f"failed ({r['returncode']})"
        lines.append(
            f"| {r['arm']} | `{r['overrides']}` | {r.get('steps', '-')} | "
            f"{cell(r, 'train_time_s', fmt='{:.0f}')} | "
            f"{cell(r, 'mae', *mm)} / {cell(r, 'band_mae', *mm)} | "
            f"{cell(r, 'p99_abs_error', *mm)} / {cell(r, 'max_abs_error', *mm)} | "
            f"{cell(r, 'grad_cosine_band')} / {cell(r, 'grad_cosine_band_median')} / "
            f"{cell(r, 'grad_cosine_band_outside')} | "
            f"{cell(r, 'false_safe_rate', 100, '{:.3f}')} | "
            f"{status} |"
        )  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arm", type=parse_arm, action="append", required=True,
                        help='NAME="train_distance.py overrides" (repeat)')  # fmt: skip
    parser.add_argument("--common", default="progress=false",
                        help="overrides for every arm, before the arm's own")  # fmt: skip
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--testset-dir", type=Path, default=None)
    parser.add_argument("--keep-opt-state", action="store_true",
                        help="keep each arm's opt_state.safetensors (to resume it)")  # fmt: skip
    args = parser.parse_args(argv)
    names = [name for name, _ in args.arm]
    if len(set(names)) != len(names):
        parser.error(f"arm names must differ, got {names}")
    common = shlex.split(args.common)
    args.out.mkdir(parents=True, exist_ok=True)
    own_testsets = args.testset_dir is None
    testsets = args.testset_dir or Path(tempfile.mkdtemp(prefix="gms_ab_testsets_"))
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / len(args.arm):.3f}")

    procs: dict[str, subprocess.Popen | None] = {}
    t0 = time.monotonic()
    try:
        for name, overrides in args.arm:
            run_dir = args.out / name
            if (run_dir / "eval.json").exists():
                print(f"[{name}] done before, kept: {run_dir}", file=sys.stderr)
                procs[name] = None
                continue
            cmd = [sys.executable, str(TRAIN), *common, *overrides,
                   f"testset_dir={testsets}", f"hydra.run.dir={run_dir.resolve()}"]  # fmt: skip
            log = open(args.out / f"{name}.log", "w")  # the child keeps its copy
            procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
            log.close()
            print(f"[{name}] started: {shlex.join(cmd[1:])}", file=sys.stderr)
        codes = {}
        for name, p in procs.items():
            codes[name] = 0 if p is None else p.wait()
            print(f"[{name}] exit {codes[name]} after {time.monotonic() - t0:.0f} s",
                  file=sys.stderr)  # fmt: skip
    except KeyboardInterrupt:
        for p in procs.values():
            if p is not None and p.poll() is None:
                p.terminate()
        raise
    finally:
        if own_testsets:
            shutil.rmtree(testsets, ignore_errors=True)

    rows = []
    for name, overrides in args.arm:
        run_dir = args.out / name
        if not args.keep_opt_state:
            (run_dir / "opt_state.safetensors").unlink(missing_ok=True)
        rows.append(summarize(name, common + overrides, run_dir, codes[name]))
    result = {"git_revision": git_revision(), "wall_s": round(time.monotonic() - t0, 1),
              "mem_fraction_per_arm": env["XLA_PYTHON_CLIENT_MEM_FRACTION"],
              "arms": rows}  # fmt: skip
    atomic_write_text(args.out / "ab.json", json.dumps(result, indent=2))
    atomic_write_text(args.out / "ab.md", markdown(rows))
    print(json.dumps(result, indent=2))
    return 0 if all(c == 0 for c in codes.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
