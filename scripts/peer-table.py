#!/usr/bin/env python3
"""Our side of ../shared/perf/peer-times.md: every scene there rendered by `tessera render`
(whole process, wall time from start to exit, both cores), the median of RUNS runs after
one warm-up (one run, no warm-up, for scenes whose C++ time is over 5 s), beside the
fastest correct C++ course tracer's time from that table.

Usage: scripts/peer-table.py [RUNS] [--only SUBSTRING]   (after cargo build --release)

The C++ times come from the shared table (measured on this machine kind, not in the same
run), so single ratios move with the machine's drift; scripts/ab-wall.py alternates two
builds for a close comparison.
"""
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
TABLE = SHARED / "perf" / "peer-times.md"
SCENES = SHARED / "scenes" / "ceng795"
BIN = REPO / "target" / "release" / "tessera"


def rows():
    """(scene, resolution, C++ tracer, C++ seconds) of the shared table."""
    for line in TABLE.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 4 and cells[0].endswith(".xml") and re.fullmatch(r"[0-9.]+", cells[3]):
            yield cells[0], cells[1], cells[2], float(cells[3])


def wall(scene: Path, out: Path) -> float:
    t = time.perf_counter()
    subprocess.run([str(BIN), "render", str(scene), "--out", str(out)], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def main():
    args = sys.argv[1:]
    only = None
    if "--only" in args:
        k = args.index("--only")
        only = args[k + 1]
        del args[k:k + 2]
    runs = int(args[0]) if args else 3
    print(f"Tessera: `tessera render SCENE --out DIR`, median of {runs} runs after a warm-up "
          f"(one run over 5 s), {time.strftime('%Y-%m-%d')}; C++: ../shared/perf/peer-times.md.\n")
    print("| scene | resolution x spp | C++ tracer | C++ (s) | Tessera (s) | Tessera / C++ |")
    print("|---|---|---|---|---|---|")
    over = 0
    total = 0
    with tempfile.TemporaryDirectory() as tmp:
        for scene, res, tracer, cpp in rows():
            if only and only not in scene:
                continue
            path = SCENES / scene
            n = 1 if cpp > 5 else runs
            if n > 1:
                wall(path, Path(tmp))
            ours = statistics.median(wall(path, Path(tmp)) for _ in range(n))
            ratio = ours / cpp
            total += 1
            over += ratio > 0.5
            print(f"| {scene} | {res} | {tracer} | {cpp:.3f} | {ours:.3f} | {ratio:.2f} |", flush=True)
    print(f"\n{over} of {total} scenes above 0.5.")


if __name__ == "__main__":
    main()
