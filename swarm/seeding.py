"""Every random stream of a run, named in one place.

A run's randomness comes from its scenario seed alone: each component draws from a
`numpy.random.Generator` of its own, seeded from `[seed, STREAM, ...]`, so one component's
draws never shift another's, and a lockstep run is identical for its seed however its processes
are started. Nothing else in the project calls `numpy.random.default_rng` on a seed of a run.
"""

from __future__ import annotations

import zlib

import numpy as np

WORLD = 1
"""The world's start and goal jitter."""
ROBOT = 2
"""A robot's exploration (its epsilon-greedy draws); one stream per robot."""
UPDATE_LOSS = 3
"""A robot's emulated update loss (`learning.update_loss`), apart from its exploration."""
SYNC_JITTER = 4
"""A robot's emulated jitter of merge arrivals (`learning.sync_jitter_ticks`)."""
ORCA = 7
"""The ORCA baseline's perturbations."""
RANDOM_ROBOTS = 0x5EED
"""The starts and goals of a `[random]` scenario's robots."""
FORMATION = 0xF0
"""The `shuffled` goal assignment of a scenario's `[[formations]]`; one stream per formation, so
adding a formation does not reshuffle another."""


def world(seed: int) -> np.random.Generator:
    return np.random.default_rng([seed, WORLD])


def robot(seed: int, robot_id: int) -> np.random.Generator:
    return np.random.default_rng([seed, ROBOT, robot_id])


def update_loss(seed: int, robot_id: int) -> np.random.Generator:
    return np.random.default_rng([seed, UPDATE_LOSS, robot_id])


def sync_jitter(seed: int, robot_id: int) -> np.random.Generator:
    return np.random.default_rng([seed, SYNC_JITTER, robot_id])


def orca(seed: int) -> np.random.Generator:
    return np.random.default_rng([seed, ORCA])


def random_robots(seed: int) -> np.random.Generator:
    return np.random.default_rng([seed, RANDOM_ROBOTS])


def formation(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, FORMATION, index])


def link_fate(seed: int, link: int, key: str, number: int) -> np.random.Generator:
    """The fate (loss, delay) of message `number` on `key` over injected link `link`: its own
    stream, so a fault drops the same messages however the others are timed."""
    return np.random.default_rng([seed, link, zlib.crc32(key.encode()), number])
