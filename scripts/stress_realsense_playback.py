"""Open and close recordings many times on a loaded machine: a check of the SDK's teardown.

Stopping a playback sensor while the playback's read thread still reads frames corrupted the heap
in pyrealsense2 2.59 ("pure virtual method called", "corrupted double-linked list") about once
per 100 cycles with 4 busy processes on 2 cores. `RealSenseCamera.close()` pauses the playback
first. The crash is too rare on an idle machine for a unit test to catch, so this script
reproduces the load instead; run it after upgrading pyrealsense2. It prints JSON and exits 1 when
any child process died.

    python scripts/stress_realsense_playback.py [--busy 4] [--cycles 200] [--runs 4]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "realsense"
CYCLES = """
import sys, time
from toolstudio.rig.realsense import RealSenseCamera, RealSenseConfig
for i in range(int(sys.argv[2])):
    with RealSenseCamera(RealSenseConfig(playback_file=sys.argv[1])) as cam:
        time.sleep((i % 5) * 0.004)  # closed at different points of the recording
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--busy", type=int, default=4, help="busy-looping processes as load")
    ap.add_argument("--cycles", type=int, default=200, help="open/close cycles per run")
    ap.add_argument("--runs", type=int, default=4, help="runs per recording")
    args = ap.parse_args(argv)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    runs = []
    try:
        for name in ("markers.db3", "move.db3"):
            for _ in range(args.runs):
                t0 = time.perf_counter()
                done = subprocess.run(
                    [sys.executable, "-c", CYCLES, str(FIXTURES / name), str(args.cycles)],
                    capture_output=True,
                    text=True,
                )
                runs.append(
                    {
                        "recording": name,
                        "returncode": done.returncode,
                        "wall_s": round(time.perf_counter() - t0, 1),
                        "stderr_tail": done.stderr.strip().splitlines()[-1:] or [],
                    }
                )
    finally:
        for b in busy:
            b.kill()
    crashed = sum(r["returncode"] != 0 for r in runs)
    print(
        json.dumps(
            {"busy": args.busy, "cycles": args.cycles, "crashed_runs": crashed, "runs": runs},
            indent=1,
        )
    )
    return 1 if crashed else 0


if __name__ == "__main__":
    raise SystemExit(main())
