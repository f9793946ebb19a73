"""Device and precision selection: CPU always works, CUDA is used when present."""
from __future__ import annotations

import time
from collections import defaultdict

import warp as wp

from .errors import ConfigError

PRECISIONS = {"float32": wp.float32, "float64": wp.float64}

_initialised = False


def configure_logging():
    """Keep Warp quiet: no banner, no per-module load lines (warnings and errors still show)."""
    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING


def _cuda_driver_loadable() -> bool:
    """Whether the NVIDIA driver library loads (Warp's own probe, done first in Python)."""
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return True  # only the Linux probe is mirrored here; elsewhere Warp speaks for itself
    for name in ("libcuda.so", "libcuda.so.1"):
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            pass
    return False


def init():
    """Initialise Warp once, quietly.

    On a machine without the NVIDIA driver Warp's native init prints "Warp CUDA warning:
    Could not find or load the NVIDIA CUDA driver" on every start, also for --device cpu;
    that says nothing a CPU run needs, so there (and only there) its stderr is held back.
    """
    global _initialised
    if not _initialised:
        configure_logging()
        if _cuda_driver_loadable():
            wp.init()
        else:
            _quiet_native_stderr(wp.init)
        _initialised = True


def _quiet_native_stderr(fn):
    """fn() with file descriptor 2 pointed at /dev/null (native code writes there, not to sys.stderr)."""
    import os
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            try:
                return fn()
            finally:
                os.dup2(saved, 2)
    finally:
        os.close(saved)


def scalar_type(precision: str):
    if precision not in PRECISIONS:
        raise ConfigError(f"solver.precision = {precision!r}: must be one of {sorted(PRECISIONS)}")
    return PRECISIONS[precision]


def cuda_available() -> bool:
    init()
    return wp.get_cuda_device_count() > 0


def available_devices() -> list[str]:
    """'cpu' and every CUDA device."""
    init()
    return ["cpu"] + [f"cuda:{i}" for i in range(wp.get_cuda_device_count())]


def resolve_device(device=None):
    """None or "auto" -> the first CUDA device if present, else the CPU."""
    init()
    if device is None or device == "auto":
        return wp.get_device("cuda:0" if cuda_available() else "cpu")
    name = str(device)
    if name.startswith("cuda") and not cuda_available():
        raise ConfigError(f"solver.device = {name!r}: no CUDA device is available (use 'cpu')")
    try:
        return wp.get_device(name)
    except Exception as exc:  # warp raises a bare RuntimeError for unknown names
        raise ConfigError(f"solver.device = {name!r}: {exc}") from None


class PhaseTimer:
    """Host wall time per named phase [s] (`seconds`), shared by the Solver and its Contact.

    profile: wait for the device at the end of every phase, so device work is attributed to
    the phase that launched it (else it lands in whichever phase next reads from the device).
    Names with a "/" are parts of the phase before it ("contact/detect" lies inside "contact").
    """

    def __init__(self, device, profile: bool = False):
        self.device = device
        self.profile = bool(profile)
        self.seconds = defaultdict(float)

    def end(self, phase: str, t0: float) -> float:
        """Add the time since t0 [s, perf_counter] to `phase`; returns now."""
        if self.profile:
            wp.synchronize_device(self.device)
        t = time.perf_counter()
        self.seconds[phase] += t - t0
        return t
