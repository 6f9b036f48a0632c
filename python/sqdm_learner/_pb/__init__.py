"""The gRPC stubs generated from proto/sqdm/learner/v1/learner.proto at build time (setup.py).

`learner_pb2` (messages), `learner_pb2_grpc` (the `LearnerStub`) and `_source` (the proto's
sha256) are written here by the build; they are not in the source tree.
"""
