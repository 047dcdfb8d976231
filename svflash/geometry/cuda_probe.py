"""Whether pycolmap can run dense MVS here: a CUDA build and a GPU, probed in subprocesses
(the CUDA build aborts the process without a GPU)."""
from __future__ import annotations

import subprocess
import sys

__all__ = ["cuda_mvs_available"]


_CUDA_PROBE = ("import pycolmap, sys; "
               "flag = getattr(pycolmap, 'has_cuda', None); "
               "flag = flag() if callable(flag) else flag; "
               "sys.stdout.write('1' if flag else '0')")


def cuda_mvs_available(timeout: float = 60.0) -> bool:
    """Whether pycolmap can run dense MVS (``patch_match_stereo``): a CUDA build and a GPU.

    Probed in a subprocess, since the CUDA build aborts the process (SIGABRT) without a
    GPU; any failure of the probe counts as False.
    """
    try:
        done = subprocess.run([sys.executable, "-c", _CUDA_PROBE], capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.SubprocessError):
        return False
    if done.returncode != 0 or done.stdout.strip() != "1":
        return False
    try:
        probe = ("import torch, sys; sys.stdout.write('1' if torch.cuda.is_available() else '0')")
        gpu = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=timeout)
        return gpu.returncode == 0 and gpu.stdout.strip() == "1"
    except (OSError, subprocess.SubprocessError):
        return False
