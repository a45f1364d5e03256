"""Training throughput: image passes per second (both Siamese branches counted) of the
reference trainer (the plain modules and the C allocator's own settings, as every run before the
fast layout) against the current one (``--engine fast``, ``--heap keep``), with the fast layout
on the allocator's defaults between them (what each change gives), alternated round by round in one run on the same cached bank.

Each measurement is a real ``followerml train`` process; its rate is read from its own log
(``log.jsonl`` every step) over the steps after the first few, so start-up, bank loading and
the one-off costs of the first steps are left out. The last line printed is
``train_passes_per_s=N before=M ratio=R`` with medians over the rounds.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from . import inject, paths

ENGINES = {  # name -> the trainer's arguments besides the common ones
    "before": ["--engine", "reference", "--heap", "default"],
    # the fast layout alone, to show what each of the two changes gives
    "fast_default_heap": ["--engine", "fast", "--heap", "default"],
    "after": ["--engine", "fast", "--heap", "keep"],
}


def _rate(log: Path, skip: int) -> float:
    rows = [json.loads(x) for x in log.read_text().splitlines()]
    rows = [r for r in rows if "images_per_s" in r]
    if len(rows) < skip + 2:
        raise RuntimeError(f"{log}: only {len(rows)} steps logged")
    a, b = rows[skip], rows[-1]
    return (b["passes"] - a["passes"]) / (b["time"] - a["time"])


def measure(engine: list[str], passes: int, common: list[str], skip: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "followerml", "train", "--passes", str(passes), "--out", tmp,
               "--log-every", "1", "--no-progress", *common, *engine]
        env = dict(os.environ, PYTHONPATH=str(paths.REPO_ROOT / "scripts"))
        subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
        return _rate(Path(tmp) / "log.jsonl", skip)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=30, help="optimizer steps per measurement")
    p.add_argument("--batch", type=int, default=32, help="pairs per step (both trainers)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--bank-pairs", type=int, default=1000)
    p.add_argument("--procedural-only", action="store_true",
                   help="a procedural bank (no authors' data needed; the smoke test uses it)")
    p.add_argument("--json", type=Path, default=None, help="write the figures here too")
    args = p.parse_args(argv)

    common = ["--batch", str(args.batch), "--threads", str(args.threads), "--bank-pairs",
              str(args.bank_pairs), "--seed", "0", "--bank-seed", "424242", "--ramp", "1000000000", "--w-start", "0.5",
              "--w", "0.5", "--max-saturated", "1", "--checkpoint-every", "1e9"]
    if args.procedural_only:
        common.append("--procedural-only")
    else:  # render the bank once, outside the timed runs
        inject.load_or_build(inject.BankSpec(n_pairs=args.bank_pairs, seed=424242), progress=False)
    passes = 2 * args.batch * args.steps
    skip = min(5, args.steps // 3)
    rates: dict[str, list[float]] = {k: [] for k in ENGINES}
    for r in range(args.rounds):
        for name, engine in ENGINES.items():
            rates[name].append(measure(engine, passes, common, skip))
            print(f"round {r + 1}: {name} {rates[name][-1]:.1f} passes/s", flush=True)
    medians = {name: statistics.median(r) for name, r in rates.items()}
    before, after = medians["before"], medians["after"]
    result = {"before_passes_per_s": rates["before"], "after_passes_per_s": rates["after"],
              "median_before": before, "median_after": after, "ratio": after / before,
              "passes_per_s": rates, "medians": medians,
              "engines": {name: " ".join(a) for name, a in ENGINES.items()},
              "batch_pairs": args.batch, "threads": args.threads, "steps": args.steps,
              "rounds": args.rounds, "cpu": _cpu_model(), "commit": _commit(),
              "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "command": "scripts/bench_train " + " ".join(argv if argv is not None else sys.argv[1:])}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    print(f"train_passes_per_s={after:.1f} before={before:.1f} ratio={after / before:.2f}")
    return 0


def _commit() -> str:
    """HEAD, with "+dirty" when the working tree differs from it (what was measured)."""
    def git(*a: str) -> str:
        return subprocess.run(["git", *a], cwd=paths.REPO_ROOT, capture_output=True, text=True).stdout.strip()
    head = git("rev-parse", "HEAD") or "unknown"
    return head + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


if __name__ == "__main__":
    sys.exit(main())
