"""Machine description for benchmark output: ``machine_info() -> dict`` (platform, cores, CPU model, numpy)."""
from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    """CPU model name from /proc/cpuinfo ('unknown' where that file is absent)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict:
    """The machine a benchmark ran on, as a JSON-ready dict."""
    import numpy
    return {"platform": platform.platform(), "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "cpu_model": cpu_model(), "numpy": numpy.__version__}


if __name__ == "__main__":
    import json
    print(json.dumps(machine_info()))
