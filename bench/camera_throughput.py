"""What a polarization camera frame costs in polsun_core: a raw mono16 mosaic to per-block
measurements, and with per-superpixel AoLP/DoLP images, against resolution and block size.
Prints one Markdown table (ms per frame on one core: the median of --repeat runs, and the
fastest in brackets), with three stages on their own for scale (CameraHead.measure runs them
in bands of block rows, so they do not add up to it), and the one-off cost of a camera info's
rays and rows.

Frames come from the simulated camera (polsun_core.camera_sim: a 185° fisheye at the zenith,
12-bit), so the blocks' statuses are those of a clear sky. Runs without a colcon build:

    python bench/camera_throughput.py [--repeat 15] [--sizes 640x480 1280x1024 2448x2048]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

# one core, as a node's frame callback runs: BLAS may not spread a product over the others
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src" / "polsun_core"))

from polsun_core import mosaic
from polsun_core.camera import CameraConfig, CameraHead
from polsun_core.camera_sim import CameraSimConfig, CameraSimulator
from polsun_core.lens import Intrinsics

BLOCK_SIZES = (4, 8, 16, 32)
FIELD_OF_VIEW_DEG = 185.0


def timed(run: Callable[[], object], repeat: int) -> tuple[float, float]:
    """(median, fastest) wall time of `run` in ms."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), 1e3 * min(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--sizes", nargs="+", default=["640x480", "1280x1024", "2448x2048"])
    args = parser.parse_args()
    print("| frame | block | measure: blocks | measure: blocks + AoLP/DoLP images | blocks | ok "
          "| whole-frame stages: planes, noise fit, images |")
    print("|---|---|---|---|---|---|---|")
    one_off = []
    for size in args.sizes:
        width, height = (int(v) for v in size.split("x"))
        intrinsics = Intrinsics.ideal_fisheye(width, height, FIELD_OF_VIEW_DEG)
        frame = CameraSimulator(CameraSimConfig(), intrinsics).render()
        raw = frame.image
        layout = mosaic.MosaicLayout()
        planes = mosaic.superpixel_planes(raw)
        residual = mosaic.redundancy(planes, layout)
        stages = [timed(lambda: mosaic.superpixel_planes(raw), args.repeat),
                  timed(lambda: mosaic.frame_noise(planes, residual, layout, 0.0, 4095.0), args.repeat),
                  timed(lambda: mosaic.polarization_images(planes, layout), args.repeat)]
        for block_size in BLOCK_SIZES:
            head = CameraHead(CameraConfig(block_size=block_size, saturation_dn=4095.0))
            start = time.perf_counter()
            head.geometry(intrinsics)
            one_off.append((size, block_size, 1e3 * (time.perf_counter() - start)))
            blocks = timed(lambda: head.measure(raw, frame.encoding, intrinsics), args.repeat)
            both = timed(lambda: head.measure(raw, frame.encoding, intrinsics, images=True), args.repeat)
            result = head.measure(raw, frame.encoding, intrinsics)
            print(f"| {width}×{height} ({width * height / 1e6:.1f} MP) | {block_size} "
                  f"| {blocks[0]:.1f} ({blocks[1]:.1f}) | {both[0]:.1f} ({both[1]:.1f}) "
                  f"| {result.status.size} | {int(result.ok.sum())} "
                  f"| {', '.join(f'{m:.1f} ({f:.1f})' for m, f in stages)} |")
    print()
    print("| frame | block | rays and rows, once per camera info (ms) |")
    print("|---|---|---|")
    for size, block_size, ms in one_off:
        print(f"| {size} | {block_size} | {ms:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
