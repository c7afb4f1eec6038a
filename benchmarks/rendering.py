"""Frames/s of the side view (``powerkit.envs.pixels``) on one core: for each env, N frames
of perturbed poses drawn end to end (``SideView.render``: the jitted geometry of the batch,
then OpenCV per frame) and the drawing alone (``draw`` on precomputed pixels), the median of
several repeats. Curation and evaluation render on the host; the goal is >= 5,000 frames/s
of 64x64 so that drawing does not hold them back.

    .venv/bin/python benchmarks/rendering.py [--envs halfcheetah hopper walker2d ant]
        [--size 64] [--frames 4000] [--repeats 5] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

# One core: XLA's and OpenCV's thread pools would otherwise take both.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import cv2
import jax
import numpy as np

from common import emit_summary, print_table
from powerkit.envs.params import PixelParams
from powerkit.envs.pixels import side_view


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=["halfcheetah", "hopper", "walker2d", "ant"])
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    from brax import envs

    rows, summary = [], {"size": args.size, "frames": args.frames, "cv2": cv2.__version__}
    for name in args.envs:
        sys = envs.get_environment(name, backend="generalized").sys
        view = side_view(sys, PixelParams(size=args.size), env_id=name)
        rng = np.random.default_rng(0)
        q = np.asarray(sys.init_q)[None] + rng.normal(0, 0.1, (args.frames, sys.q_size()))
        q[:, 0] += np.linspace(0.0, 10.0, args.frames)  # the root runs forward: the ground slides
        view.render(q)  # compiles the geometry for this batch size
        end_to_end = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            view.render(q)
            end_to_end.append(time.perf_counter() - start)
        points, root_x = jax.device_get(view.geometry(np.asarray(q, np.float32)))
        fixed, ground = view.to_pixels(np.asarray(points, np.float64), np.asarray(root_x, np.float64))
        out = np.empty(view.frame_shape, np.uint8)
        draw_only = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            for i in range(args.frames):
                view.draw(fixed[i], ground[i], out)
            draw_only.append(time.perf_counter() - start)
        fps, draw_fps = args.frames / statistics.median(end_to_end), args.frames / statistics.median(draw_only)
        rows.append([name, str(len(view.kinds)), f"{fps:,.0f}", f"{draw_fps:,.0f}"])
        summary[name] = {"geoms": len(view.kinds), "frames_per_s": round(fps), "draw_frames_per_s": round(draw_fps)}
    print_table(f"side view, {args.size}x{args.size}, one core", ["env", "geoms", "frames/s (render)",
                                                                 "frames/s (draw only)"], rows)
    emit_summary(summary, args.json)


if __name__ == "__main__":
    main()
