"""Run every benchmark in one go (``make bench``); each writes benchmarks/results/<name>.md.

Copy the figures into BENCHMARKS.md with the machine and date they print.
"""

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCRIPTS = ["bench_render.py", "bench_render_profile.py", "bench_render_quality.py", "bench_render_throughput.py", "bench_clutter.py",
           "bench_render_memory.py", "bench_workers.py", "bench_dataset.py", "bench_ycbv.py", "bench_trainer.py",
           "bench_fusion.py"]


def main() -> int:
    failed = []
    for name in SCRIPTS:
        path = HERE / name
        if not path.exists():
            continue
        print(f"== {name}", flush=True)
        if subprocess.run([sys.executable, str(path)]).returncode != 0:
            failed.append(name)
    if failed:
        print(f"failed: {failed}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
