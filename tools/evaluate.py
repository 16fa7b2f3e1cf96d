"""Recompute metrics.json and report.md of a finished run folder: ``python tools/evaluate.py RUN_DIR
[--arch auto|cpu|cuda]`` (paper Sec. IV-B; see arborsplat_ti/evaluation/run_metrics.py)."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

# torch's OpenMP workers otherwise spin and starve Taichi (tests/conftest.py); before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arborsplat_ti.backend import select_backend  # noqa: E402
from arborsplat_ti.evaluation.run_metrics import HEADLINE, evaluate_run  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--arch", choices=["auto", "cpu", "cuda"], default="auto")
    args = p.parse_args(argv)
    metrics = evaluate_run(args.run_dir, device=str(select_backend(args.arch).device))
    print(json.dumps({k: metrics.get(k) for k in HEADLINE}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
