"""Imports the stubs generated at build time, with a clear error when they are missing."""

from __future__ import annotations

try:
    from ._pb import learner_pb2 as pb2
    from ._pb import learner_pb2_grpc as pb2_grpc
    from ._pb import _source as source
except ImportError as e:  # pragma: no cover - only a source tree that was never built
    raise ImportError(
        "sqdm_learner's generated gRPC stubs are missing: install the package "
        "(`pip install ./python`) instead of importing it from the source tree"
    ) from e

__all__ = ["pb2", "pb2_grpc", "source"]
