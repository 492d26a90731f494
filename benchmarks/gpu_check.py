"""One GPU check: render, training, learning and fusion figures of this machine in one results file.

    scripts/gpu-check                 # the whole check, under 8 minutes on one GPU (`make gpu-check`)
    scripts/gpu-check --dry-run       # the same steps at toy size on the CPU, under 3 minutes on 2 cores

Steps, in order, each timed and each in its own process (so a step that hangs or runs long is stopped at its
deadline without taking the others with it):

- ``render``: the same crops of the default config (``configs/default.yaml``) through
  ``SyntheticDataset.render_item`` on each Cycles device (cpu, cuda, optix), one warm Blender session per device;
  crops/s, and the object PSNR (``bench_render_quality.quality``) of each device's RGB crops against a
  higher-spp, undenoised reference of the same crops rendered on the CPU and against the CPU's own crops, so
  that a speed-up is read at equal quality. A device Cycles does not see is reported "absent" with the reason.
- ``training``: the paper's training step (ResNet-50, batch 50, DS inputs; forward, masked L2, backward, Adam,
  float16 autocast on CUDA as ``xsection train`` runs it) in steps/s on CUDA and, for the ratio, a few on the CPU.
- ``learning``: ``bench_learning``'s render, train and evaluate functions at a small fixed budget (fixed views
  and epochs), with each run's RMSE as a ratio to the mean-thickness baseline.
- ``fusion``: the fuser's frames/s on ``bench_fusion``'s tabletop scene, one grid, DF and thickness fusion.

``--budget-s`` bounds the whole run: a step may use the time left less the minimum kept for the steps after it,
is stopped at that deadline (what it finished is kept, marked ``timeout``), and a step with less than its minimum
left is skipped with a note. Writes ``OUT/results.json`` and ``OUT/results.md`` (default ``out/gpu-check``),
rewritten after every step, so a run cut short still leaves a file.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
for _p in (str(ROOT), str(HERE)):  # the benchmark modules import each other by file name
    if _p not in sys.path:
        sys.path.insert(0, _p)
from common import cpu_model  # noqa: E402

SECTIONS = ("render", "training", "learning", "fusion")
RENDER_DEVICES = ("cpu", "cuda", "optix")
# GPUs first: their figures are what the check is for, and the CPU's reference crops (many samples) take what
# time is left to them.
RENDER_ORDER = ("optix", "cuda", "cpu")
# A tiny frame and a few rooms: the dry run's crops keep the default crop size (the trainer's input) but cost
# a fraction of a 640x480 view.
_TINY = {"image": {"width": 160, "height": 120}, "background": {"type": "procedural", "count": 4, "holes": True}}

SETTINGS = {
    "full": {
        "budget_s": 470,
        "render": {"config": "configs/default.yaml", "overrides": {}, "crops": 32, "ref_samples": 512,
                   "device_min_s": {"optix": 20, "cuda": 20, "cpu": 45}},
        "training": {"backbone": "resnet50", "batch": 50, "inputs": "ds", "warmup": 3,
                     "steps": {"cuda": 50, "cpu": 3}},
        "learning": {"config": "configs/learning.yaml", "overrides": {}, "runs": ["ds-plain", "ds-unet", "rgbd-unet"],
                     "epochs": 12, "workers": 4},
        "fusion": {"scene": "tabletop", "res": 256, "frames": 13},
        "torch_threads": None,  # torch's default: one per core
        # Seconds kept for a step when the ones before it plan their deadlines; less than this left: skipped.
        "min_s": {"render": 60, "training": 30, "learning": 90, "fusion": 30},
    },
    "dry": {
        "budget_s": 170,
        "render": {"config": "configs/default.yaml", "overrides": _TINY, "crops": 3, "ref_samples": 64,
                   "device_min_s": {"optix": 6, "cuda": 6, "cpu": 12}},
        "training": {"backbone": "resnet18", "batch": 2, "inputs": "ds", "warmup": 1, "steps": {"cuda": 3, "cpu": 3}},
        # Half the views held out, so that 2 views per object still give a "val" split beside "test_objects".
        "learning": {"config": "configs/learning.yaml", "runs": ["ds-unet"], "epochs": 2, "workers": 0,
                     "overrides": {**_TINY, "views_per_object": 2, "validation_fraction": 0.5,
                                   "render": {"samples": 1}}},
        "fusion": {"scene": "tabletop", "res": 64, "frames": 4},
        # One torch thread: on a loaded 2-core machine two threads spin against each other (a step 10x slower).
        "torch_threads": 1,
        "min_s": {"render": 25, "training": 10, "learning": 30, "fusion": 10},
    },
}


# --- small helpers ------------------------------------------------------------------------------------------------


def _finite(x: float) -> float | None:
    """``x`` as a JSON number, or None where it is not finite (JSON has no inf or NaN)."""
    return float(x) if x is not None and math.isfinite(x) else None


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    os.replace(tmp, path)  # a reader (the parent after a kill) never sees half a file


def _tail(text: str, n: int = 1500) -> str:
    return text[-n:].strip()


def _last_json(text: str) -> dict | None:
    """The last line of ``text`` that parses as a JSON object (Blender and Cycles print lines of their own)."""
    for line in reversed(text.splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                continue
    return None


def run_group(cmd: list[str], timeout_s: float) -> tuple[int | None, str, str]:
    """(exit status or None on timeout, stdout, stderr) of ``cmd`` in its own process group, the whole group
    killed at ``timeout_s`` (a step's render workers are its children and must not outlive it)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(ROOT),
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=max(timeout_s, 1.0))
        return proc.returncode, out, err
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        return None, out, err


def machine() -> dict:
    """GPU (name, driver, memory) from nvidia-smi, CPU, memory and OS; no torch or bpy import (they are the
    steps' to load, within their time)."""
    gpus, why = [], None
    smi = shutil.which("nvidia-smi")
    if smi is None:
        why = "nvidia-smi not found"
    else:
        try:
            res = subprocess.run([smi, "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                                 capture_output=True, text=True, timeout=20)
            for line in res.stdout.strip().splitlines():
                name, driver, mem = (s.strip() for s in line.split(","))
                gpus.append({"name": name, "driver": driver, "memory": mem})
            if not gpus:
                why = f"nvidia-smi lists no GPU (exit {res.returncode}: {_tail(res.stderr, 200)})"
        except (OSError, subprocess.TimeoutExpired, ValueError) as e:
            why = f"nvidia-smi failed: {type(e).__name__}: {e}"
    mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {"gpus": gpus, "gpu": ", ".join(g["name"] for g in gpus) or f"none ({why})",
            "driver": ", ".join(sorted({g["driver"] for g in gpus})) or None,
            "cpu": cpu_model(), "cores": len(os.sched_getaffinity(0)), "memory_gib": round(mem_gib, 1),
            "os": f"{platform.system()} {platform.release()}", "python": platform.python_version()}


# --- render: one Blender session per device, in its own process ---------------------------------------------------


def render_worker(params: dict) -> int:
    """Render ``params["indices"]`` on ``params["device"]`` and save the crops to ``params["out"]`` (npz).

    Prints one JSON line: ``{"absent": reason}`` where Cycles has no such device, else the session's device,
    Blender version, per-crop seconds and the GPUs Cycles sees.
    """
    from collections import defaultdict

    import numpy as np

    from xsection_toolkit.blender_addon import compat
    from xsection_toolkit.blender_addon.renderer import BlenderRenderer
    from xsection_toolkit.dataset_spec.config import load_config, merge
    from xsection_toolkit.pipelines.synthetic import SyntheticDataset

    device, deadline = params["device"], params["deadline"]
    cfg_path = ROOT / params["config"]
    config = load_config(cfg_path, merge(params["overrides"], {"render": {"device": device}}))
    try:
        renderer = BlenderRenderer(device=device)  # first: an absent device is told before the objects are checked
    except ValueError as e:  # compat.select_device: a named GPU type that Cycles does not see
        print(json.dumps({"absent": str(e)}), flush=True)
        return 0
    ds = SyntheticDataset(config)

    def crop(dataset, index):
        t = time.perf_counter()
        rec = dataset.render_item(renderer, index, defaultdict(float))[0]
        if dataset.feed is not None:
            dataset.feed.wait()  # the background made ahead for the next crop is this crop's work
        return rec, time.perf_counter() - t

    t0 = time.perf_counter()
    crop(ds, params["warm_index"])  # kernels, meshes, denoiser: outside the measured crops
    warm_s = time.perf_counter() - t0
    recs, seconds = [], []
    for i in params["indices"]:
        if seconds and time.time() > deadline - 2 * max(seconds):
            break  # keep what is done for the step's report rather than be killed mid-crop
        rec, s = crop(ds, i)
        recs.append(rec)
        seconds.append(s)
    arrays = {k: np.stack([r[k] for r in recs]) for k in ("rgb", "mask", "depth", "thickness")}
    ref_s = None
    if params.get("ref_samples"):
        # The same plan (camera, lights, background) with many samples and no denoiser: the quality yardstick.
        ref_ds = SyntheticDataset(load_config(cfg_path, merge(params["overrides"], {"render": {
            "device": device, "samples": params["ref_samples"], "denoise": False}})))
        t = time.perf_counter()
        refs = []
        for i in params["indices"][:len(recs)]:
            if refs and time.time() > deadline - 2 * (time.perf_counter() - t) / len(refs):
                break
            refs.append(crop(ref_ds, i)[0]["rgb"])
        ref_s = time.perf_counter() - t
        arrays["ref_rgb"] = np.stack(refs)
    np.savez(params["out"], seconds=np.array(seconds), **arrays)
    print(json.dumps({"device": renderer.render_device, "blender": renderer.blender_version,
                      "seconds": seconds, "warm_s": warm_s, "ref_s": ref_s, "visible_gpus": compat.visible_gpus(),
                      "crop_size": list(ds.crop_size), "image": [ds.width, ds.height]}), flush=True)
    renderer.close()
    return 0


def section_render(s: dict, deadline: float, report) -> dict:
    import numpy as np
    from bench_render_quality import quality

    n = s["crops"]
    out = {"config": s["config"], "overrides": s["overrides"] or None, "crops": n, "indices": [0, n - 1],
           "reference": {"samples": s["ref_samples"], "denoise": False, "device": "cpu"}, "devices": {}}
    work = Path(tempfile.mkdtemp(prefix="gpu-check-render-"))
    try:
        crops = {}
        out["devices"] = {d: {"status": "pending"} for d in RENDER_DEVICES}
        # Every device through its own worker, absent or not: the dry run on a CPU-only machine then takes the
        # very path (BlenderRenderer(device=...), compat.select_device) that a GPU machine takes.
        for k, device in enumerate(RENDER_ORDER):
            entry = out["devices"][device] = {}
            mins = s["device_min_s"]
            dev_deadline = deadline - sum(mins[d] for d in RENDER_ORDER[k + 1:])
            left = dev_deadline - time.time()
            if left < mins[device]:
                entry.update(status="skipped", reason=f"out of time ({left:.0f} s left for it, {mins[device]} s needed)")
                report(out)
                continue
            params = {"device": device, "config": s["config"], "overrides": s["overrides"],
                      "indices": list(range(n)), "warm_index": n, "deadline": dev_deadline - 3,
                      "ref_samples": s["ref_samples"] if device == "cpu" else None, "out": str(work / f"{device}.npz")}
            t = time.perf_counter()
            rc, so, se = run_group([sys.executable, __file__, "--render-worker", json.dumps(params)], left - 2)
            entry["seconds"] = round(time.perf_counter() - t, 1)
            reply = _last_json(so)
            if rc is None:
                entry.update(status="timeout", reason=f"stopped at the step's deadline after {entry['seconds']} s")
            elif rc != 0 or reply is None:
                entry.update(status="failed", reason=f"exit {rc}: {_tail(se)}")
            elif "absent" in reply:
                entry.update(status="absent", reason=reply["absent"])
            else:
                sec = reply["seconds"]
                entry.update(status="ok", render_device=reply["device"], blender=reply["blender"], crops=len(sec),
                             crops_per_s=len(sec) / sum(sec), s_per_crop_median=statistics.median(sec),
                             warm_s=reply["warm_s"])
                if reply["ref_s"] is not None:
                    out["reference"]["seconds"] = round(reply["ref_s"], 1)
                out["blender"], out["crop_size"], out["image"] = reply["blender"], reply["crop_size"], reply["image"]
                with np.load(params["out"]) as f:
                    crops[device] = dict(f)
                out["visible_gpus"] = reply["visible_gpus"]
            report(out)
        cpu = crops.get("cpu")
        for device, c in crops.items():
            entry = out["devices"][device]
            if cpu is None:
                continue
            k = min(len(c["rgb"]), len(cpu["rgb"]))
            masks = [m.astype("float32") for m in cpu["mask"][:k]]
            if "ref_rgb" in cpu:
                kr = min(k, len(cpu["ref_rgb"]))
                psnr, ssim = quality(list(c["rgb"][:kr]), list(zip(cpu["ref_rgb"][:kr], masks[:kr])))
                entry.update(psnr_vs_reference_db=_finite(psnr), ssim_vs_reference=_finite(ssim), reference_crops=kr)
            psnr, _ = quality(list(c["rgb"][:k]), list(zip(cpu["rgb"][:k], masks)))
            entry["psnr_vs_cpu_db"] = _finite(psnr)  # None (infinite) for the CPU itself
            both = (c["mask"][:k] > 0) & (cpu["mask"][:k] > 0)
            either = (c["mask"][:k] > 0) | (cpu["mask"][:k] > 0)
            entry["mask_iou_vs_cpu"] = float(both.sum() / max(either.sum(), 1))
            # The dataset's own signal: does the data pass agree across devices, not only the image?
            for key in ("depth", "thickness"):
                a, b = c[key][:k][both].astype(np.float64), cpu[key][:k][both].astype(np.float64)
                ok = np.isfinite(a) & np.isfinite(b)
                entry[f"{key}_mean_abs_diff_mm_vs_cpu"] = float(1000 * np.abs(a[ok] - b[ok]).mean()) if ok.any() else None
            if out["devices"]["cpu"].get("crops_per_s"):
                entry["speedup_vs_cpu"] = entry["crops_per_s"] / out["devices"]["cpu"]["crops_per_s"]
        short = [f"{d} {e['status']}" for d, e in out["devices"].items() if e["status"] in ("skipped", "timeout")]
        short += [f"{d} {e['crops']} of {n} crops" for d, e in out["devices"].items() if e.get("crops", n) < n]
        ref_n = out["devices"]["cpu"].get("reference_crops")
        if ref_n is not None and ref_n < n:
            short.append(f"reference {ref_n} of {n} crops (PSNR over those)")
        if short:
            out["partial"] = "out of time: " + ", ".join(short)
        report(out)
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


# --- training: the paper's step on CUDA and the CPU ---------------------------------------------------------------


def train_steps(backbone: str, inputs: str, batch: int, device: str, warmup: int, steps: int,
                deadline: float) -> dict:
    """Steps/s of forward + masked L2 + backward + Adam on random crop-sized batches (``bench_trainer``'s step,
    with the batch as a parameter); on CUDA with float16 autocast and cuDNN autotuning as ``xsection train``."""
    import torch

    from xsection_toolkit.dataset_spec.crop import CROP_SIZE
    from xsection_toolkit.trainer.metrics import masked_l2
    from xsection_toolkit.trainer.model import XSectionNet

    torch.manual_seed(0)
    dev = torch.device(device)
    amp = dev.type == "cuda"
    if amp:
        torch.backends.cudnn.benchmark = True
    model = XSectionNet(backbone, inputs, pretrained=None).to(dev).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    w, h = CROP_SIZE
    channels = {"ds": 2, "rgbd": 5}[inputs]
    x = torch.randn(batch, channels, h, w, device=dev)
    t = torch.rand(batch, 1, h, w, device=dev) * 0.1
    m = (torch.rand(batch, 1, h, w, device=dev) > 0.5).to(torch.uint8)

    def sync():
        if amp:
            torch.cuda.synchronize()

    times = []
    for i in range(warmup + steps):
        if times and time.time() + 2 * max(times) > deadline:
            break
        sync()
        t0 = time.perf_counter()
        with torch.autocast(dev.type, dtype=torch.float16, enabled=amp):
            p = model(x)
        loss = masked_l2(p.float(), t, m)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        sync()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    if not times:
        raise RuntimeError(f"no timed step within the deadline ({warmup} warm-up steps)")
    return {"status": "ok", "name": torch.cuda.get_device_name(dev) if amp else cpu_model(), "amp": amp,
            "threads": torch.get_num_threads(), "steps": len(times), "warmup_steps": warmup,
            "steps_per_s": len(times) / sum(times), "s_per_step_median": statistics.median(times),
            "crops_per_s": batch * len(times) / sum(times),
            "peak_memory_gib": torch.cuda.max_memory_allocated(dev) / 2**30 if amp else None}


def section_training(s: dict, deadline: float, report) -> dict:
    import torch

    from xsection_toolkit.dataset_spec.crop import CROP_SIZE

    out = {"backbone": s["backbone"], "batch": s["batch"], "inputs": s["inputs"], "crop": list(CROP_SIZE),
           "pretrained": None, "torch": torch.__version__, "torch_cuda": torch.version.cuda, "devices": {}}
    if torch.cuda.is_available():
        # CUDA first: it is the figure asked for; the CPU steps only give the ratio and may be cut short.
        try:
            out["devices"]["cuda"] = train_steps(s["backbone"], s["inputs"], s["batch"], "cuda", s["warmup"],
                                                 s["steps"]["cuda"], deadline - 15)
        except Exception as e:  # noqa: BLE001 - a CUDA that torch sees but cannot run (driver, memory): say so
            out["devices"]["cuda"] = {"status": "failed", "reason": f"{type(e).__name__}: {e}"}
    else:
        out["devices"]["cuda"] = {"status": "absent", "reason": "torch.cuda.is_available() is False "
                                  f"(torch {torch.__version__}, built with CUDA {torch.version.cuda})"}
    report(out)
    out["devices"]["cpu"] = train_steps(s["backbone"], s["inputs"], s["batch"], "cpu", 1, s["steps"]["cpu"], deadline)
    cuda = out["devices"]["cuda"]
    if cuda["status"] == "ok":
        out["cuda_over_cpu"] = cuda["steps_per_s"] / out["devices"]["cpu"]["steps_per_s"]
    short = [f"{d} {e['steps']} of {s['steps'][d]} steps" for d, e in out["devices"].items()
             if e["status"] == "ok" and e["steps"] < s["steps"][d]]
    if short:
        out["partial"] = "out of time: " + ", ".join(short)
    return out


# --- learning: bench_learning's steps at a fixed small budget -----------------------------------------------------


def section_learning(s: dict, deadline: float, report) -> dict:
    import bench_learning as bl
    import torch
    import yaml

    from xsection_toolkit.dataset_spec.config import merge

    raw = yaml.safe_load((ROOT / s["config"]).read_text())
    config = merge(raw, s["overrides"])
    out = {"config": s["config"], "overrides": s["overrides"] or None, "epochs": s["epochs"],
           "preset": "small-data", "torch_threads": s["torch_threads"], "device": "cuda" if torch.cuda.is_available() else "cpu", "runs": {}}
    work = Path(tempfile.mkdtemp(prefix="gpu-check-learning-"))
    try:
        cfg_path = work / "config.json"
        cfg_path.write_text(json.dumps(config))
        render_s, manifest = bl.render_dataset(cfg_path, work / "data")
        counts: dict[str, int] = {}
        for e in manifest["shards"]:
            for k, v in e["splits"].items():
                counts[k] = counts.get(k, 0) + v
        splits = [x for x in ("val", "test_objects") if counts.get(x)]
        out.update(render_s=round(render_s, 1), crops=manifest["num_samples"], splits=counts,
                   render_devices=manifest.get("render_devices"))
        report(out)
        for name in s["runs"]:
            run_dir = work / "runs" / name
            summary = bl.train_run(name, work / "data", run_dir, s["epochs"], s["torch_threads"], s["workers"])
            t = time.time()
            evals = bl.evaluate_run(run_dir / "best.pt", work / "data", run_dir, splits)
            entry = {"train_s": round(summary["wall_s"], 1), "eval_s": round(time.time() - t, 1),
                     "epochs_run": summary.get("epoch"), "settings": bl.RUNS[name]}
            for split in splits:
                cols = evals[split]["columns"]
                base, model = cols["Baseline"], list(cols.values())[1]
                entry[split] = {"rmse_m": model["rmse"], "baseline_rmse_m": base["rmse"],
                                "rmse_ratio": model["rmse"] / base["rmse"],
                                "rmse_log_ratio": model["rmse_log"] / base["rmse_log"],
                                "abs_rel": model["abs_rel"], "baseline_abs_rel": base["abs_rel"],
                                "pixels": evals[split]["pixels"]}
            out["runs"][name] = entry
            report(out)
            rest = s["runs"][s["runs"].index(name) + 1:]
            if rest and time.time() + entry["train_s"] + entry["eval_s"] > deadline:
                # A run cut at the deadline would report nothing: leave the rest out and say so.
                out["partial"] = f"out of time: runs {', '.join(rest)} not trained"
                break
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


# --- fusion: bench_fusion's scene, one grid -----------------------------------------------------------------------


def section_fusion(s: dict, deadline: float, report) -> dict:
    import warnings

    import bench_fusion as bf
    import numpy as np

    from xsection_toolkit.fusion import OutOfBoundsWarning

    warnings.simplefilter("ignore", OutOfBoundsWarning)  # the table plane runs past the grid on purpose
    threads = len(os.sched_getaffinity(0))
    t = time.perf_counter()
    K, frames = bf.scene_frames(s["scene"], s["frames"])
    out = {"scene": s["scene"], "grid": f"{s['res']}^3", "frames": s["frames"], "frame_size": [bf.W, bf.H],
           "threads": threads, "engine": "numba (CPU; the fuser has no GPU engine)",
           "scene_s": round(time.perf_counter() - t, 1), "methods": {}}
    for kind, label in (("thick", "thickness"), ("df", "DF")):
        run = bf.make_runner(f"numba:{threads}:{kind}", s["res"])
        times, updates = [], []
        for i, fr in enumerate(frames):
            if len(times) > 1 and time.time() + 2 * max(times) > deadline:
                break
            dt, u = run(fr, K)
            if i:  # frame 0 compiles and warms, as in bench_fusion
                times.append(dt)
                updates.append(u)
        out["methods"][label] = {"frames_timed": len(times), "frames_per_s": len(times) / sum(times),
                                 "ms_per_frame_median": 1000 * float(np.median(times)),
                                 "voxel_updates_per_frame": float(np.median(updates))}
        report(out)
    short = [f"{k} {e['frames_timed']} of {s['frames'] - 1} frames" for k, e in out["methods"].items()
             if e["frames_timed"] < s["frames"] - 1]
    if short:
        out["partial"] = "out of time: " + ", ".join(short)
    return out


SECTION_FUNCS = {"render": section_render, "training": section_training, "learning": section_learning,
                 "fusion": section_fusion}


def section_child(name: str, mode: str, deadline: float, result: Path) -> int:
    """Run one step in this process; its (partial) result is rewritten to ``result`` as it goes."""
    report = lambda data: _write_json(result, data)  # noqa: E731
    settings = SETTINGS[mode]
    if settings["torch_threads"] and name in ("training", "learning"):
        import torch

        torch.set_num_threads(settings["torch_threads"])
    out = SECTION_FUNCS[name]({**settings[name], "torch_threads": settings["torch_threads"]}, deadline, report)
    report(out)
    return 0


# --- the report ---------------------------------------------------------------------------------------------------


def _f(x, fmt="{:.2f}"):
    return "-" if x is None else fmt.format(x)


def markdown(res: dict) -> str:
    m = res["machine"]
    lines = ["# GPU check" + (" (dry run: toy sizes, figures not comparable)" if res["dry_run"] else ""), "",
             f"- machine: GPU {m['gpu']}; driver {m['driver'] or '-'}; CPU {m['cpu']} ({m['cores']} cores), "
             f"{m['memory_gib']} GiB, {m['os']}, Python {m['python']}",
             f"- date: {res['date']}", f"- command: `{res['command']}`",
             f"- budget {res['budget_s']} s, wall {res['wall_s']:.1f} s", "",
             "| step | status | seconds | note |", "|---|---|---|---|"]
    for name in SECTIONS:
        sec = res["sections"][name]
        lines.append(f"| {name} | {sec['status']} | {_f(sec.get('seconds'), '{:.1f}')} | {sec.get('note') or ''} |")
    r = res["sections"]["render"]
    lines += ["", f"## Render: `{r.get('config', '-')}`, {r.get('crops', '-')} crops per device through "
              "`render_item`", "", f"Reference: {r.get('reference', {}).get('samples', '-')} spp, no denoiser, "
              "on the CPU; PSNR over object pixels of the RGB crops.", "",
              "| device | status | Cycles device | crops/s | s per crop (median) | vs CPU | PSNR vs reference (dB) "
              "| PSNR vs CPU crops (dB) | thickness diff vs CPU (mm) | note |", "|---|---|---|---|---|---|---|---|---|---|"]
    for dev, e in r.get("devices", {}).items():
        rd = e.get("render_device")
        lines.append(f"| {dev} | {e.get('status')} | {rd['type'] + ': ' + rd['name'] if rd else '-'} | "
                     f"{_f(e.get('crops_per_s'))} | {_f(e.get('s_per_crop_median'), '{:.3f}')} | "
                     f"{_f(e.get('speedup_vs_cpu'), '{:.2f}x')} | {_f(e.get('psnr_vs_reference_db'))} | "
                     f"{_f(e.get('psnr_vs_cpu_db'))} | {_f(e.get('thickness_mean_abs_diff_mm_vs_cpu'), '{:.3f}')} | "
                     f"{e.get('reason', '')} |")
    t = res["sections"]["training"]
    lines += ["", f"## Training step: {t.get('backbone', '-')}, batch {t.get('batch', '-')}, "
              f"{str(t.get('inputs', '-')).upper()} inputs, crop {t.get('crop', '-')}", "",
              "| device | status | name | AMP | steps/s | s per step (median) | crops/s | timed steps | note |",
              "|---|---|---|---|---|---|---|---|---|"]
    for dev, e in t.get("devices", {}).items():
        lines.append(f"| {dev} | {e.get('status')} | {e.get('name', '-')} | {e.get('amp', '-')} | "
                     f"{_f(e.get('steps_per_s'), '{:.3f}')} | {_f(e.get('s_per_step_median'), '{:.3f}')} | "
                     f"{_f(e.get('crops_per_s'), '{:.1f}')} | {e.get('steps', '-')} | {e.get('reason', '')} |")
    if t.get("cuda_over_cpu"):
        lines += ["", f"CUDA over CPU: {t['cuda_over_cpu']:.1f}x steps/s."]
    lr = res["sections"]["learning"]
    lines += ["", f"## Learning: `{lr.get('config', '-')}`, {lr.get('crops', '-')} crops, {lr.get('epochs', '-')} "
              f"epochs per run on {lr.get('device', '-')} (render {_f(lr.get('render_s'), '{:.0f}')} s)", "",
              "| run | split | RMSE (m) | baseline RMSE (m) | RMSE / baseline | RMSE(log) / baseline | train s |",
              "|---|---|---|---|---|---|---|"]
    for name, e in lr.get("runs", {}).items():
        for split in ("val", "test_objects"):
            if split in e:
                v = e[split]
                lines.append(f"| {name} | {split} | {v['rmse_m']:.4f} | {v['baseline_rmse_m']:.4f} | "
                             f"{v['rmse_ratio']:.2f}x | {v['rmse_log_ratio']:.2f}x | {e['train_s']:.0f} |")
    fu = res["sections"]["fusion"]
    lines += ["", f"## Fusion: `{fu.get('scene', '-')}` scene, grid {fu.get('grid', '-')}, "
              f"{fu.get('threads', '-')} threads, {fu.get('engine', '-')}", "",
              "| method | frames/s | ms per frame (median) | voxel updates per frame | timed frames |", "|---|---|---|---|---|"]
    for name, e in fu.get("methods", {}).items():
        lines.append(f"| {name} | {e['frames_per_s']:.2f} | {e['ms_per_frame_median']:.1f} | "
                     f"{e['voxel_updates_per_frame'] / 1e6:.2f} M | {e['frames_timed']} |")
    return "\n".join(lines) + "\n"


def write_results(out_dir: Path, res: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_json(out_dir / "results.json", res)
    (out_dir / "results.md").write_text(markdown(res))


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--dry-run", action="store_true",
                    help="the same steps at toy size (tiny images, 3 crops, ResNet-18 batch 2, a small grid)")
    ap.add_argument("--budget-s", type=float, help="wall-clock limit of the whole run (default 470, dry run 170)")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "gpu-check", help="folder of results.json and results.md")
    ap.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these steps (the others: skipped)")
    ap.add_argument("--render-worker", metavar="JSON", help=argparse.SUPPRESS)
    ap.add_argument("--section", nargs=4, metavar=("NAME", "MODE", "DEADLINE", "RESULT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.render_worker:
        return render_worker(json.loads(args.render_worker))
    if args.section:
        name, mode, deadline, result = args.section
        return section_child(name, mode, float(deadline), Path(result))

    t_start = time.time()
    mode = "dry" if args.dry_run else "full"
    settings = SETTINGS[mode]
    budget = float(args.budget_s if args.budget_s is not None else settings["budget_s"])
    end = t_start + budget
    shown = prog or Path(sys.argv[0]).name
    res = {"dry_run": args.dry_run, "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
           "command": " ".join([shown, *(argv if argv is not None else sys.argv[1:])]), "budget_s": budget,
           "machine": machine(), "wall_s": 0.0,
           "sections": {n: {"status": "pending", "seconds": None, "note": None} for n in SECTIONS}}
    args.out.mkdir(parents=True, exist_ok=True)
    write_results(args.out, res)
    failed = []
    for k, name in enumerate(SECTIONS):
        later = sum(settings["min_s"][n] for n in SECTIONS[k + 1:] if not args.only or n in args.only)
        left = end - time.time()
        sec = res["sections"][name]
        if args.only and name not in args.only:
            sec.update(status="skipped", note="not in --only")
        elif left - later < settings["min_s"][name]:
            sec.update(status="skipped", note=f"out of budget: {left:.0f} s left of {budget:.0f}, this step needs "
                       f"{settings['min_s'][name]} s and the later ones {later} s")
        else:
            deadline = end - later
            result = args.out / f".{name}.json"
            result.unlink(missing_ok=True)
            print(f"gpu-check: {name} (deadline in {deadline - time.time():.0f} s)", file=sys.stderr, flush=True)
            t = time.time()
            rc, so, se = run_group([sys.executable, __file__, "--section", name, mode, repr(deadline), str(result)],
                                   deadline - time.time() + 3)
            sec["seconds"] = round(time.time() - t, 1)
            if result.exists():
                sec.update(json.loads(result.read_text()))
                result.unlink()
            if rc is None:
                sec.update(status="timeout", note=f"stopped at its deadline after {sec['seconds']} s; the figures "
                           "here are what it finished")
            elif rc != 0:
                sec.update(status="failed", note=f"exit {rc}: {_tail(se)}")
                failed.append(name)
            else:
                sec["status"] = "partial" if sec.get("partial") else "ok"
                sec["note"] = sec.get("partial")
                for dev, e in sec.get("devices", {}).items():
                    if e.get("status") == "failed":
                        sec["status"] = "failed"
                        sec["note"] = f"{dev}: {e.get('reason')}"
                        failed.append(name)
        res["wall_s"] = time.time() - t_start
        write_results(args.out, res)
        print(f"gpu-check: {name} {sec['status']} ({_f(sec['seconds'], '{:.1f}')} s)"
              + (f": {sec['note']}" if sec.get("note") else ""), file=sys.stderr, flush=True)
    print((args.out / "results.md").read_text())
    print(f"wrote {args.out / 'results.json'} and results.md in {res['wall_s']:.1f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
