"""Shared by the benchmarks: where a result ran, and how it is written."""
from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import torch

RESULTS = Path(__file__).parent / "results"


def machine() -> dict:
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def write(name: str, payload: dict, markdown: str) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps({"machine": machine(), **payload}, indent=2, default=str))
    m = machine()
    header = f"Machine: {m['cores']} cores ({m['cpu']}), torch {m['torch']} ({m['torch_threads']} threads), Python {m['python']}, {m['date']}.\n\n"
    (RESULTS / f"{name}.md").write_text(header + markdown + "\n")
    print(header + markdown)


def quiet() -> None:
    import warnings

    from fdtorchrl.logs import quiet_logs

    quiet_logs()
    warnings.filterwarnings("ignore")  # benchmark tables only
