"""Device and precision selection: CPU always works, CUDA is used when present."""
from __future__ import annotations

import warp as wp

from .errors import ConfigError

PRECISIONS = {"float32": wp.float32, "float64": wp.float64}

_initialised = False


def configure_logging():
    """Keep Warp quiet: no banner, no per-module load lines (warnings and errors still show)."""
    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING


def init():
    """Initialise Warp once, quietly."""
    global _initialised
    if not _initialised:
        configure_logging()
        wp.init()
        _initialised = True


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
