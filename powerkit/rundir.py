"""The run directory: atomic writes, metrics.jsonl, TensorBoard, msgpack checkpoints.

Nothing is pickled. Every file is written to a temporary name and renamed, so a run killed
mid-write leaves the previous complete file (or none), never half of one.
"""

from __future__ import annotations

import json
import math
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def describe_host() -> dict[str, Any]:
    """The machine a run ran on, for ``results.json``: its numbers differ from another CPU's
    (a float summed in another order moves a chaotic PPO run elsewhere) and so do its timings."""
    import jax
    import jaxlib

    cpu = platform.processor() or platform.machine()
    try:  # Linux names the CPU model only here.
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "devices": sorted({d.device_kind for d in jax.devices()})}


def new_file_mode() -> int:
    """The mode ``open()`` would give a new file under the current umask; mkstemp's temp
    files are 0600, and a dataset saved for reuse should be as readable as any other file."""
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, new_file_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None  # JSON has no NaN
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(_jsonable(obj), indent=2) + "\n")


class RunLogger:
    """Scalars to ``metrics.jsonl`` and TensorBoard; vectors become one scalar per index."""

    def __init__(self, run_dir: Path):
        from tensorboardX import SummaryWriter

        self.path = run_dir / "metrics.jsonl"
        self.writer = SummaryWriter(str(run_dir / "tensorboard"))

    def log(self, stage: str, step: int, metrics: dict[str, Any]) -> None:
        row = {"stage": stage, "step": int(step), "time": time.time(), **_jsonable(metrics)}
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        for name, value in metrics.items():
            tag = f"{stage}/{name}"
            if isinstance(value, (list, tuple, np.ndarray)):
                for i, v in enumerate(np.asarray(value, np.float64).ravel()):
                    if math.isfinite(v):
                        self.writer.add_scalar(f"{tag}/{i}", v, step)
            elif isinstance(value, (int, float, np.number)) and math.isfinite(float(value)):
                self.writer.add_scalar(tag, float(value), step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def save_checkpoint(path: Path, tree: Any) -> None:
    from flax import serialization

    atomic_write_bytes(path, serialization.to_bytes(tree))


def load_checkpoint(path: Path, target: Any) -> Any:
    """Restore into ``target``'s structure; a corrupt or mismatched file is a clear error."""
    from flax import serialization

    from powerkit.errors import PowerkitError

    try:
        return serialization.from_bytes(target, path.read_bytes())
    except Exception as exc:
        raise PowerkitError(f"checkpoint {path}: cannot be restored ({type(exc).__name__}: {exc}); "
                            "delete it to recompute that stage") from exc
