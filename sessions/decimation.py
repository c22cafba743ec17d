"""Which topics a recording keeps on which frames: per-topic decimation and an images-off mode.

The loop asks ``RecordPlan.wants(topic, frame)`` before it copies a message into the
recorder, so a decimated topic costs the loop nothing on the frames it skips. Telemetry is
recorded on every frame whatever the plan (the summary counts frames, rates and latencies
from it, and it is small); the truth residual and its weights go together (a residual is
read with the weights of its frame).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from sessions import schemas

DECIMABLE = frozenset(schemas.IMAGE_TOPICS | {schemas.LOOP_ESTIMATE, schemas.LOOP_COMMAND})
DEFAULT_EVERY = {schemas.SLM_PHASE: 10}  # the SLM's 1152 x 1920 panel is large and changes as the command does


@dataclass(frozen=True)
class RecordPlan:
    """``every``: topic -> record it on frames k with k % n == 0 (1: every frame; topics not
    named are recorded every frame); ``images``: False records no image topic at all (WFS,
    science, SLM, truth), only the loop's JSON topics."""

    every: Mapping[str, int] = field(default_factory=lambda: dict(DEFAULT_EVERY))
    images: bool = True

    def __post_init__(self):
        problems = check_every(self.every)
        if problems:
            raise ValueError("; ".join(problems))

    def wants(self, topic: str, frame: int) -> bool:
        if not self.images and topic in schemas.IMAGE_TOPICS:
            return False
        return frame % self.every.get(topic, 1) == 0


def check_topic(topic: str, n: object) -> str:
    """What is wrong with recording ``topic`` every ``n`` frames ("" when nothing)."""
    if topic not in DECIMABLE:
        return (
            f"{topic!r} cannot be decimated; decimable topics: {', '.join(sorted(DECIMABLE))} "
            f"({schemas.LOOP_TELEMETRY} is recorded every frame)"
        )
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        return f"{topic}: record every N frames needs a whole N >= 1, got {n!r}"
    return ""


def check_every(every: Mapping[str, int]) -> list[str]:
    """What is wrong with a per-topic decimation (empty when nothing)."""
    problems = [problem for problem in (check_topic(topic, n) for topic, n in every.items()) if problem]
    residual, weight = every.get(schemas.TRUTH_RESIDUAL, 1), every.get(schemas.TRUTH_WEIGHT, 1)
    if residual != weight:
        problems.append(
            f"{schemas.TRUTH_RESIDUAL} (every {residual}) and {schemas.TRUTH_WEIGHT} (every {weight}) "
            "must be decimated alike: a residual is read with the weights of its frame"
        )
    return problems


def parse_every(text: str) -> tuple[str, int]:
    """``TOPIC=N`` (e.g. ``/wfs/image=10``) as (topic, N)."""
    topic, sep, n = text.partition("=")
    if not sep or not n.strip().isdigit():
        raise ValueError(f"{text!r}: give TOPIC=N, e.g. /wfs/image=10")
    problem = check_topic(topic.strip(), int(n))
    if problem:
        raise ValueError(problem)
    return topic.strip(), int(n)
