"""Pictures of a visual run: what the world models see and how the agent runs.

- ``open_loop.png`` (the world-model stage): real frames of one episode at 1, 5, 20 and 50
  steps after its start, and beneath them each member's frame predicted open loop from
  the same start on the same recorded actions — drift shows at a glance.
- ``episode.gif`` (the evaluation): one real-env evaluation episode on real frames.

Written with OpenCV (PNG) and Pillow (GIF, a dependency of matplotlib).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

OPEN_LOOP_HORIZONS = (1, 5, 20, 50)
SCALE = 2  # 64 px frames drawn at 128 px, nearest neighbour
LABEL = 14  # px of the label band above each column and left of each row
LABEL_WIDTH = 28


def open_loop_frames(member, params, data, horizons=OPEN_LOOP_HORIZONS) -> tuple[list[int], np.ndarray, np.ndarray] | None:
    """``(horizons, real [H, h, w, 3], predicted [M, H, h, w, 3])`` uint8 for the first chained
    episode window of ``data`` (horizons longer than every window are dropped; None if none)."""
    import jax
    import jax.numpy as jnp

    from powerkit.worldmodels.member import open_loop
    from powerkit.worldmodels.train import episode_windows

    horizons = sorted(horizons)
    rows = np.zeros((0, 0), np.int64)
    while horizons and len(rows := episode_windows(data, horizons[-1])) == 0:
        horizons = horizons[:-1]
    if not horizons:
        return None
    window = rows[0]
    start = jnp.asarray(data.observe(data.obs_index[window[:1]]), jnp.float32)  # [1, H, W, 3k]
    actions = jnp.asarray(data.action[window])[:, None]  # [T, 1, ...]

    # [M, T, h, w, 3]: the newest frame of each step's predicted stack
    predicted = np.asarray(jax.jit(lambda p: open_loop(member, p, start, actions)[:, :, 0, ..., -3:])(params))
    at = [h - 1 for h in horizons]
    real = data.frames[data.next_index[window[at]]]
    return horizons, real, np.clip(np.round(predicted[:, at]), 0, 255).astype(np.uint8)


def _tile(frame: np.ndarray) -> np.ndarray:
    return cv2.resize(frame, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_NEAREST)


def _text(image: np.ndarray, text: str, x: int, y: int) -> None:
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (20, 20, 20), 1, cv2.LINE_AA)


def write_open_loop_strip(path: Path, horizons: list[int], real: np.ndarray, predicted: np.ndarray) -> Path:
    """A grid: a label row of horizons, then the real frames, then one row per member."""
    h, w = real.shape[1] * SCALE, real.shape[2] * SCALE
    rows = 1 + len(predicted)
    image = np.full((LABEL + rows * h, LABEL_WIDTH + len(horizons) * w, 3), 255, np.uint8)
    for j, step in enumerate(horizons):
        _text(image, f"t+{step}", LABEL_WIDTH + j * w + 4, LABEL - 3)
    for i, (name, frames) in enumerate([("real", real), *((f"m{k}", p) for k, p in enumerate(predicted))]):
        _text(image, name, 2, LABEL + i * h + h // 2)
        for j, frame in enumerate(frames):
            image[LABEL + i * h:LABEL + (i + 1) * h, LABEL_WIDTH + j * w:LABEL_WIDTH + (j + 1) * w] = _tile(frame)
    cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return path


def write_gif(path: Path, frames: np.ndarray, fps: int = 20) -> Path:
    """``frames [T, h, w, 3]`` uint8 as an animated GIF, each frame drawn at ``SCALE``x."""
    from PIL import Image

    images = [Image.fromarray(_tile(f)) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path


def visual_pictures_of(results: dict[str, Any]) -> list[str]:
    """The picture files a run's results name (relative to its run directory)."""
    wm, ev = results.get("world_models") or {}, results.get("eval") or {}
    return [p for p in (wm.get("open_loop_picture"), ev.get("episode_gif")) if p]
