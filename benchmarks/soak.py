"""Soak test of the real-time loop: ``flatvpc realtime --sim exp1`` at Te = 20 ms for 30 min.

It runs the CLI as a user would, in a child process, samples the child's resident memory
(``VmRSS`` in ``/proc``) every few seconds, and reports:

* rows of ``log.csv`` against the periods asked for (nothing lost) and the ending;
* overruns (count and share), latency median / p99 / max, jitter p99;
* resident memory at 1 min and at the end, and its growth in between (target < 10 MB):
  the first minute is left out because the imports, the JIT-free numpy warm-up and the
  first allocations of OpenCV settle there.

Run: ``python benchmarks/soak.py [--minutes 30] [--te 0.02] [--out DIR] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def rss_mb(pid: int) -> float | None:
    """Resident memory of a process (MB), None once it has gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _sample(proc: subprocess.Popen[bytes], every_s: float) -> list[tuple[float, float]]:
    t0 = time.monotonic()
    samples: list[tuple[float, float]] = []
    while proc.poll() is None:
        rss = rss_mb(proc.pid)
        if rss is not None:
            samples.append((time.monotonic() - t0, rss))
        time.sleep(every_s)
    return samples


def _at(samples: list[tuple[float, float]], t_s: float) -> float:
    return min(samples, key=lambda s: abs(s[0] - t_s))[1]


def soak(minutes: float, te_s: float, out: Path, every_s: float = 5.0) -> dict[str, object]:
    duration_s = 60.0 * minutes
    cmd = [sys.executable, "-m", "flatvpc.cli", "realtime", "--sim", "exp1", "--te", str(te_s),
           "--duration", str(duration_s), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    samples = _sample(proc, every_s)
    err = proc.stderr.read().decode() if proc.stderr else ""
    m = json.loads((out / "metrics.json").read_text())
    rows = len((out / "log.csv").read_text().splitlines()) - 1
    periods = round(duration_s / te_s)
    settle = min(60.0, duration_s / 4)
    rss_start, rss_end = _at(samples, settle), samples[-1][1]
    return {
        "command": " ".join(cmd[1:]), "exit_code": proc.returncode, "stderr": err.strip(),
        "ending": m["ending"], "stop_acknowledged": m["stop_acknowledged"],
        "periods": periods, "rows": rows, "rows_lost": periods - rows,
        "overruns": m["overruns"], "overrun_share": m["overrun_share"],
        "latency_ms": m["latency_ms"], "jitter_ms": m["jitter_ms"],
        "max_px_after_transient": m.get("max_px_after_transient"),
        "rss_mb_at_settle": rss_start, "settle_s": settle, "rss_mb_end": rss_end,
        "rss_mb_peak": max(s[1] for s in samples),
        "rss_growth_mb": rss_end - rss_start, "rss_samples": len(samples),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--te", type=float, default=0.02)
    parser.add_argument("--out", type=Path, help="run folder (default: a temporary one)")
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args()
    if not (math.isfinite(args.minutes) and args.minutes > 0):
        parser.error("--minutes must be > 0")
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "soak"
        report = soak(args.minutes, args.te, out)
    text = json.dumps(report, indent=2, allow_nan=False)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    ok = report["rows_lost"] == 0 and report["rss_growth_mb"] < 10.0 and report["exit_code"] == 0
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
