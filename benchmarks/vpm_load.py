"""Loading an SVD-size VPM folder: the meta-device build + assigned weights against a random init + copy.

    python benchmarks/vpm_load.py [--keep DIR]

Writes an SVD-size UNet (random weights, fp32, 6.1 GB) in the VPM layout once, then loads it in a fresh process
each way and reports wall time and the process's peak resident memory. One JSON line.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LOAD = {
    # what VideoPredictionModel.from_pretrained does now: shapes on the meta device, the checkpoint's tensors
    # assigned as the parameters
    "meta_assign": "from vampo.models.vpm import VideoPredictionModel as V; V.from_pretrained(P, with_vae=False)",
    # what it did before: a randomly initialised UNet on the CPU, then the checkpoint copied into it
    "init_copy": (
        "from diffusers import UNetSpatioTemporalConditionModel as U; from vampo.models.checkpoint import "
        "read_json, read_state_dict; import pathlib; p = pathlib.Path(P) / 'unet'; "
        "u = U.from_config(read_json(p / 'config.json')); u.load_state_dict(read_state_dict(p), strict=True)"
    ),
}


def _timed(code: str, path: Path) -> dict[str, float]:
    """Wall time and peak RSS (GB) of `code` in a fresh interpreter (import time excluded)."""
    prog = (
        "import resource, time, torch, diffusers, vampo.models.vpm\n"
        f"P = {str(path)!r}\n"
        "t0 = time.perf_counter()\n"
        f"{code}\n"
        "print(time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)\n"
    )
    out = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, check=True).stdout.split()
    return {"wall_s": round(float(out[-2]), 1), "peak_rss_gb": round(float(out[-1]), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", type=Path, default=None, help="write (or reuse) the SVD-size folder here")
    args = ap.parse_args()
    import torch

    from vampo.models.presets import SVD_VPM
    from vampo.models.vpm import VideoPredictionModel

    root = args.keep or Path(tempfile.mkdtemp(prefix="vpm_load_"))
    folder = root / "svd_vpm"
    t0 = time.perf_counter()
    if not (folder / "unet").is_dir():
        torch.manual_seed(0)
        VideoPredictionModel.from_config(SVD_VPM, with_vae=False).save_pretrained(folder)
    write_s = time.perf_counter() - t0
    params = sum(t.numel() for t in VideoPredictionModel.from_pretrained(folder, with_vae=False).unet.parameters())
    rows = {name: _timed(code, folder) for name, code in LOAD.items()}
    print(json.dumps({"benchmark": "vpm_load", "unet_parameters": params, "write_s": round(write_s, 1), **rows,
                      "self_peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)}))


if __name__ == "__main__":
    main()
