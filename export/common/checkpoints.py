"""Random-number-generator state capture/restore for resumable runs."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch


def rng_state(generator: torch.Generator, env_rng: np.random.Generator) -> dict[str, Any]:
    """Every RNG a run draws from: python, numpy global, torch global, the action sampler and
    the environment's generator."""
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "sampler": generator.get_state(),
        "env": env_rng.bit_generator.state,
    }


def restore_rng_state(
    state: dict[str, Any], generator: torch.Generator, env_rng: np.random.Generator
) -> None:
    """Inverse of :func:`rng_state`."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    generator.set_state(state["sampler"])
    env_rng.bit_generator.state = state["env"]
