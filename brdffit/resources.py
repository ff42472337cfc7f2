"""Memory before work: every command estimates what it will allocate and refuses what would not fit.

A process that runs out of memory dies of a kernel kill or a JAX traceback,
and on a shared machine it takes other jobs with it.  So the large
allocations (samples x starts x channels in a fit, pixels x G-buffer targets in
a render, samples x channels in a generator) are estimated first, from
per-element costs measured here (``benchmarks/memory.py`` checks each estimate
against the peak resident memory of a real run), and compared with the memory
the machine has available now, or with the limit the user gives
(``max_memory``).  Nothing is allocated before the check passes.
"""

from __future__ import annotations

import os
import re

from .errors import OptionError, ResourceError

#: bytes per (sample, channel) of one fit start: the Jacobian and its tangents in float64, per parameter
FIT_BYTES_PER_VALUE_PARAM = 8 * 6
#: bytes per (sample, channel) of one start, whatever the parameter count: residuals, basis, data
FIT_BYTES_PER_VALUE = 8 * 40
#: bytes per generated (sample, channel): directions, values, noise draws and the model's temporaries
GENERATE_BYTES_PER_VALUE = 8 * 60
#: bytes per pixel of a render: G-buffer planes (float32), the lighting pass's temporaries, the images
RENDER_BYTES_PER_PIXEL = 4 * 90
#: what the interpreter, JAX and the compiled code take before any data (measured: ~0.6 GB)
BASE = 1 << 30
#: share of the available memory a command may plan to use
SHARE = 0.8


def parse_size(text) -> int:
    """``"4G"``, ``"512M"``, ``"2.5GB"``, ``1000000`` -> bytes."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = float(text)
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kKmMgGtT]?)[iI]?[bB]?\s*", str(text))
        if not m:
            raise OptionError("max_memory", f"{{option}} '{text}': expected a size such as 4G, 512M or 2.5GB")
        value = float(m.group(1)) * 1024 ** " KMGT".index(m.group(2).upper() or " ")
    if not value > 0:
        raise OptionError("max_memory", f"{{option}} {text!r}: must be positive")
    return int(value)


def available() -> int:
    """Memory this process may use now: MemAvailable, or the cgroup's limit less its use where lower."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    for limit_path, usage_path in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            with open(limit_path) as f:
                raw = f.read().strip()
            with open(usage_path) as f:
                used = int(f.read().strip())
        except (OSError, ValueError):
            continue
        if raw.isdigit() and int(raw) < 1 << 60:
            room = int(raw) - used
            avail = room if avail is None else min(avail, room)
        break
    if avail is None:  # no /proc (not Linux): physical memory
        try:
            avail = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            avail = 8 << 30
    return max(int(avail), 0)


def _gb(n: int) -> str:
    return f"{n / (1 << 30):.3g} GB" if n >= 1 << 30 else f"{n / (1 << 20):.3g} MB"


def check(need: int, what: str, option: str | None, max_memory=None) -> int:
    """Raise :class:`ResourceError` unless ``need`` bytes fit; ``option`` is what the user can lower."""
    limit = parse_size(max_memory) if max_memory is not None else int(SHARE * available())
    source = "the limit max_memory" if max_memory is not None else "the memory available now"
    if need > limit:
        hint = f": lower {{option}}" if option else ""
        raise ResourceError(f"{what} would need about {_gb(need)}, more than {source} ({_gb(limit)}){hint}",
                            option)
    return need


def fit_bytes(n_values: int, n_params: int, starts: int, batch: int = 1) -> int:
    """Peak bytes of a fit of ``n_values`` (samples x channels) from ``starts`` starts, ``batch`` sets at once."""
    per_start = n_values * (FIT_BYTES_PER_VALUE + FIT_BYTES_PER_VALUE_PARAM * n_params)
    return BASE + per_start * starts * batch


def generate_bytes(n_samples: int, n_channels: int) -> int:
    return BASE + n_samples * n_channels * GENERATE_BYTES_PER_VALUE


def render_bytes(width: int, height: int, panels: int = 1) -> int:
    return BASE + width * height * RENDER_BYTES_PER_PIXEL * max(panels, 1)
