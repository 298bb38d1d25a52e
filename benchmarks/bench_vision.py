"""Per-frame time of the synthetic renderer and the ArUco detector (640x480, with noise).

Run: ``python benchmarks/bench_vision.py [--frames N]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.realtime.vision import ArucoDetector, MarkerSpec, SyntheticRenderer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=200)
    args = parser.parse_args()
    camera = Camera.from_look_at(Intrinsics(800, 800, 320, 240), [0.0, -1.2, 1.5], [0.0, 0.5])
    marker = MarkerSpec(size_m=0.05, height_m=0.03)
    renderer = SyntheticRenderer(camera, marker, noise_std=2.0, rng=np.random.default_rng(0))
    detector = ArucoDetector(camera.intrinsics.K, None, marker, floor=camera)
    rng = np.random.default_rng(1)
    render_ms, detect_ms, found = [], [], 0
    for _ in range(args.frames):
        x = np.array([rng.uniform(-0.4, 0.4), rng.uniform(0.25, 0.75), rng.uniform(-np.pi, np.pi)])
        t0 = time.perf_counter()
        image = renderer.render(x)
        render_ms.append((time.perf_counter() - t0) * 1e3)
        det = detector.detect(image)
        detect_ms.append(det.detect_s * 1e3)
        found += det.found
    for name, v in (("render", render_ms), ("detect", detect_ms)):
        print(f"{name}: median {np.median(v):.2f} ms, p95 {np.percentile(v, 95):.2f} ms, "
              f"max {np.max(v):.2f} ms")
    print(f"found {found}/{args.frames}")


if __name__ == "__main__":
    main()
