"""The benchmark suite across built-in robots (the same as ``ctpdc bench``).

    python benchmarks/suite.py [--quick] [--robots rr ur5 ...] [--out-dir out/bench]

Prints the results table (markdown); writes bench.md, bench.csv, bench.png.
"""

import sys

from ctpdc.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
