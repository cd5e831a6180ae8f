"""The inference-backend study (same as ``i2c-fg study inference``): see i2c_fg/studies/inference.py.

    python benchmarks/inference_study.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from i2c_fg.studies import inference


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/inference_study"))
    args = parser.parse_args()
    inference.run(args.out, quick=args.quick)


if __name__ == "__main__":
    main()
