"""Crops per second of the default config: this tree against an older commit, side by side in one run.

Each variant is a Python process with its own warm Blender session, rendering samples of the default config
(configs/default.yaml) through ``SyntheticDataset.render_item`` (plan, render passes, composite, crop: what the
shard engine of ``make dataset`` calls per crop). The driver hands the same sample to each variant in turn and
waits for it, so only one renders at a time and the load of other processes falls on all of them alike; the
order of the variants alternates from sample to sample (ABAB, then BABA).

Variants: ``base`` is the tree of ``--baseline`` (default a60285b, exported with ``git archive``), ``new``
this tree with its config defaults; ``--variant NAME=JSON`` adds this tree with ``render.*`` overrides, for
example ``legacy-sampling='{"light_tree": true, ...}'`` to separate fixed-cost from per-sample changes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SUBPACKAGES = ("dataset_spec", "shaders", "blender_addon", "pipelines")

WORKER = r"""
import json, sys, time
from collections import defaultdict
from pathlib import Path
from xsection_toolkit.blender_addon.renderer import BlenderRenderer
from xsection_toolkit.dataset_spec.config import load_config
from xsection_toolkit.pipelines.synthetic import SyntheticDataset
root, overrides, threads = Path(sys.argv[1]), json.loads(sys.argv[2]), json.loads(sys.argv[3])
ds = SyntheticDataset(load_config(root / "configs/default.yaml", {"render": overrides} if overrides else None))
renderer = BlenderRenderer(threads=threads)
print(json.dumps({"ready": renderer.blender_version}), flush=True)
for line in sys.stdin:
    index = int(line)
    t = time.perf_counter()
    ds.render_item(renderer, index, defaultdict(float))  # what the shard engine calls per sample
    # Work started for the next sample is this one's: it must not overlap another variant (a60285b has none).
    # Trees of every age are compared: the feed of today's, the dataset's own prefetch of older ones.
    feed = getattr(ds, "feed", None)
    (feed.wait if feed is not None else getattr(ds, "wait_for_prefetch", lambda: None))()
    print(json.dumps({"index": index, "s": time.perf_counter() - t}), flush=True)
"""


def export_tree(commit: str, dest: Path) -> Path:
    """An importable ``xsection_toolkit`` package of ``commit`` under ``dest``; returns the folder for PYTHONPATH."""
    src = dest / "src"
    src.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", commit], check=True,
                             capture_output=True).stdout
    tar = dest / "tree.tar"
    tar.write_bytes(archive)
    with tarfile.open(tar) as t:
        t.extractall(src, filter="data")
    pkg = dest / "pkg"
    shutil.copytree(src / "xsection_toolkit", pkg / "xsection_toolkit")
    for name in SUBPACKAGES:
        shutil.copytree(src / name, pkg / "xsection_toolkit" / name)
    (pkg / "configs").symlink_to(src / "configs")
    return pkg


class Variant:
    def __init__(self, name: str, root: Path, pythonpath: Path | None, overrides: dict, threads):
        env = dict(os.environ)
        if pythonpath is not None:
            env["PYTHONPATH"] = str(pythonpath)
        self.name, self.overrides, self.seconds = name, overrides, []
        self.proc = subprocess.Popen([sys.executable, "-c", WORKER, str(root), json.dumps(overrides),
                                      json.dumps(threads)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     env=env, text=True, cwd=str(root))
        self.version = self._reply()["ready"]

    def _reply(self) -> dict:
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"variant {self.name} exited with {self.proc.wait()}")
            if line.startswith("{"):
                return json.loads(line)

    def render(self, index: int) -> float:
        self.proc.stdin.write(f"{index}\n")
        self.proc.stdin.flush()
        return self._reply()["s"]

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=40, help="crops per variant")
    ap.add_argument("--baseline", default="a60285b")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=JSON",
                    help="this tree with render.* overrides (repeatable)")
    ap.add_argument("--threads", type=int, default=None, help="Cycles threads of every variant (default: all)")
    ap.add_argument("--name", default="render_throughput", help="result file name under benchmarks/results/")
    args = ap.parse_args()
    extra = [(v.split("=", 1)[0], json.loads(v.split("=", 1)[1])) for v in args.variant]
    with tempfile.TemporaryDirectory(prefix="xsection-baseline-") as tmp:
        pkg = export_tree(args.baseline, Path(tmp))
        variants = [Variant(f"base ({args.baseline})", pkg, pkg, {}, args.threads),
                    Variant("new", ROOT, None, {}, args.threads)]
        variants += [Variant(name, ROOT, None, ov, args.threads) for name, ov in extra]
        # Warm every session on a sample outside the measured set (meshes, kernels, denoiser).
        warm = args.samples
        for v in variants:
            v.render(warm)
        t0 = time.perf_counter()
        for i in range(args.samples):
            order = variants if i % 2 == 0 else variants[::-1]
            for v in order:
                v.seconds.append(v.render(i))
        wall = time.perf_counter() - t0
        for v in variants:
            v.close()
    base = variants[0]
    rows = [f"{args.samples} default-config crops (samples 0..{args.samples - 1}) per variant through "
            f"`render_item`, variants interleaved crop by crop in one run ({wall:.0f} s), Cycles threads "
            f"{args.threads or 'all'}; bpy {variants[1].version}.", "",
            "| variant | render.* overrides | crops/s | s per crop (median) | speed vs base |", "|---|---|---|---|---|"]
    for v in variants:
        rate = len(v.seconds) / sum(v.seconds)
        med = sorted(v.seconds)[len(v.seconds) // 2]
        rows.append(f"| {v.name} | {json.dumps(v.overrides) if v.overrides else '-'} | {rate:.2f} | {med:.3f} | "
                    f"{sum(base.seconds) / sum(v.seconds):.2f}x |")
        print(rows[-1], flush=True)
    write_result(args.name, "Render throughput: this tree against the baseline, side by side", rows)


if __name__ == "__main__":
    main()
