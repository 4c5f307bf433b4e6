#!/usr/bin/env python3
"""Whole-process wall time of two `tessera` builds on one scene, compared pair by pair.

Usage: scripts/ab-wall.py BASE HEAD SCENE.xml [PAIRS]

Runs `BIN render SCENE --out <tmp>` for BASE and HEAD alternately (which goes first
alternates too), after three warm-up pairs, and prints each build's mean and median and
the median of the per-pair ratios HEAD/BASE. This machine is shared and its speed drifts
within minutes; running all of one build before the other (as hyperfine does) lets the
drift decide, where pairs taken a moment apart do not.
"""

import statistics
import subprocess
import sys
import tempfile
import time


def main() -> None:
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    base, head, scene = sys.argv[1:4]
    pairs = int(sys.argv[4]) if len(sys.argv) > 4 else 30
    out = tempfile.mkdtemp(prefix="ab-wall-")

    def run(binary: str) -> float:
        start = time.perf_counter()
        subprocess.run([binary, "render", scene, "--out", out], stdout=subprocess.DEVNULL, check=True)
        return time.perf_counter() - start

    for _ in range(3):
        run(base)
        run(head)
    tb, th = [], []
    for i in range(pairs):
        if i % 2:
            tb.append(run(base))
            th.append(run(head))
        else:
            th.append(run(head))
            tb.append(run(base))
    ratios = [h / b for b, h in zip(tb, th)]
    ms = lambda v: v * 1e3
    print(
        f"{scene}: base mean {ms(statistics.mean(tb)):.1f} ms (median {ms(statistics.median(tb)):.1f}), "
        f"head mean {ms(statistics.mean(th)):.1f} ms (median {ms(statistics.median(th)):.1f}), "
        f"median head/base {statistics.median(ratios):.2f} over {pairs} pairs"
    )


if __name__ == "__main__":
    main()
