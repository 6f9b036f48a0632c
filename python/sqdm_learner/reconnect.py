"""How a broken Scan stream (or an idempotent unary call) is tried again."""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Iterator

import grpc

@dataclass(frozen=True)
class ReconnectPolicy:
    """Bounded exponential backoff for re-opening a broken Scan stream (and retrying idempotent
    unary calls on UNAVAILABLE).

    The n-th wait is ``min(max_delay, initial_delay * multiplier**(n-1))`` times a random factor
    in [1 - jitter, 1]. It gives up after ``max_attempts`` attempts or once ``deadline`` seconds
    have passed since the stream broke, whichever comes first.
    """

    initial_delay: float = 0.1
    multiplier: float = 2.0
    max_delay: float = 2.0
    jitter: float = 0.2
    max_attempts: int = 20
    deadline: float = 30.0

    def delays(self) -> Iterator[float]:
        # One wait between two attempts: max_attempts attempts need max_attempts - 1 of them.
        d = self.initial_delay
        for _ in range(self.max_attempts - 1):
            yield d * (1.0 - self.jitter * random.random())
            d = min(self.max_delay, d * self.multiplier)


#: A policy that never reconnects.
NO_RECONNECT = ReconnectPolicy(max_attempts=0)


def _is_reset(code: grpc.StatusCode, details: str) -> bool:
    """A stream that died in transit (connection or HTTP/2 stream reset), not a server verdict."""
    if code == grpc.StatusCode.UNAVAILABLE:
        return True
    if code in (grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN, grpc.StatusCode.CANCELLED):
        d = details.lower()
        return any(s in d for s in ("rst_stream", "stream removed", "socket closed", "connection reset",
                                    "broken pipe", "goaway"))
    return False
