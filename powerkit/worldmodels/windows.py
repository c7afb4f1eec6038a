"""Rows chained into windows of consecutive steps: what a multi-step world model trains on.

A one-step member learns ``(s, a) -> (s', r)`` from single rows. A member that carries a
latent state across steps (``world_model: conv_latent``) must also learn to be right after
several of its own steps, so it trains on *windows*: a row, the row that starts where it
ended, and so on for ``horizon`` rows. A window that runs into an episode's end (or a row
the dataset does not have, e.g. one a subsample left out) is cut there: its later steps are
masked out of the loss, never filled from another episode.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from powerkit.data.transitions import Transitions


class WindowBatch(NamedTuple):
    """``horizon`` chained rows per window (numpy or jax arrays; leading axes ``[..., B]``)."""

    obs: object  # [..., B, *obs_shape]: the observation the window starts from
    action: object  # [..., B, T] int or [..., B, T, action_dim]
    reward: object  # [..., B, T]
    next_obs: object  # [..., B, T, *obs_shape]: the real observation after each step
    mask: object  # [..., B, T] float: 1 where step t is a real step of the window's episode


def successor_rows(data: Transitions) -> np.ndarray:
    """``[N]``: for each row, the row of ``data`` that starts from its next observation in the
    same episode (``-1``: none; the episode ended there or the row is not in ``data``). A
    terminated row has no successor."""
    row_of_frame = np.full(len(data.frames), -1, np.int64)
    row_of_frame[data.obs_index] = np.arange(len(data), dtype=np.int64)
    succ = row_of_frame[data.next_index]
    same_episode = np.zeros(len(data), bool)
    linked = succ >= 0
    same_episode[linked] = data.episode_id[succ[linked]] == data.episode_id[linked]
    return np.where(same_episode & ~np.asarray(data.terminated, bool), succ, -1)


def window_rows(succ, idx, horizon: int, xp=np):
    """``(rows [..., T], mask [..., T])``: from each row of ``idx`` (any shape), it and its
    ``horizon - 1`` successors; where a window is cut, the row repeats its last real row and
    the mask is 0. numpy, or ``jax.numpy`` inside a jitted program (``xp``)."""
    rows, valid = [idx], [xp.ones(idx.shape, bool)]
    for _ in range(horizon - 1):
        nxt = succ[rows[-1]]
        ok = valid[-1] & (nxt >= 0)
        rows.append(xp.where(ok, nxt, rows[-1]))
        valid.append(ok)
    return xp.stack(rows, -1), xp.stack(valid, -1).astype(xp.float32)


def gather_windows(data: Transitions, succ: np.ndarray, idx: np.ndarray, horizon: int) -> WindowBatch:
    """The windows starting at rows ``idx`` (any shape) of ``data``, gathered on the host."""
    idx = np.asarray(idx)
    rows, mask = window_rows(succ, idx, horizon)
    return WindowBatch(data.observe(data.obs_index[idx]), data.action[rows], data.reward[rows],
                       data.observe(data.next_index[rows]), mask)
