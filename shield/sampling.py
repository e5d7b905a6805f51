"""The policy's action distribution in numpy: per-axis softmax and Gumbel-max sampling.

The sampling rule (shared with the exported ``imagine.onnx``, ``cade.export.cade.network.
sample_with_noise``): for each action axis, the sampled choice is the argmax of the logits
plus standard Gumbel noise, a draw from ``softmax(logits)`` (the Gumbel-max trick). Given the
noise it is an argmax (one ONNX node, and the same float32 sums in numpy and in the graph),
and the noise is drawn in numpy, so the run's generator decides every sample.
"""

from __future__ import annotations

import numpy as np

from cade.contract import ACTION_NVEC, ONE_HOT_DIM

_K = 3
"""Choices per axis (every axis of the action contract has three)."""


def action_probs(logits: np.ndarray) -> np.ndarray:
    """Per-axis softmax: ``(..., 12)`` logits -> ``(..., 4, 3)`` probabilities."""
    z = np.asarray(logits, dtype=np.float64).reshape(*np.shape(logits)[:-1], len(ACTION_NVEC), _K)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def gumbel_noise(rng: np.random.Generator, rows: int | tuple[int, ...]) -> np.ndarray:
    """Standard Gumbel noise ``(*rows, 12)`` float32, one value per logit: ``-log(E)`` for
    ``E ~ Exp(1)`` (float32 ziggurat draws: a third of the time of ``Generator.gumbel``)."""
    shape = (rows,) if isinstance(rows, int) else tuple(rows)
    e = rng.standard_exponential((*shape, ONE_HOT_DIM), dtype=np.float32)
    np.maximum(e, np.finfo(np.float32).tiny, out=e)  # E = 0 would be an infinite logit
    np.log(e, out=e)
    return np.negative(e, out=e)


def sample_with_noise(logits: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """One action per row of ``logits`` ``(B, 12)`` given Gumbel ``noise`` ``(B, 12)`` ->
    ``(B, 4)`` int64: per axis, the argmax of ``logits + noise`` (float32)."""
    z = np.asarray(logits, dtype=np.float32) + np.asarray(noise, dtype=np.float32)
    return z.reshape(*z.shape[:-1], len(ACTION_NVEC), _K).argmax(axis=-1)


def sample_actions(logits: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per row of ``logits`` ``(B, 12)`` sampled per axis -> ``(B, 4)`` int64."""
    return sample_with_noise(logits, gumbel_noise(rng, np.shape(logits)[:-1]))
