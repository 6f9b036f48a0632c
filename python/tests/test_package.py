"""The installed package itself: what the wheel carries, and that it runs without proto/."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import sqdm_learner as sq
from conftest import ROOT

PROTO = ROOT / "proto" / "sqdm" / "learner" / "v1" / "learner.proto"


def test_the_package_under_test_is_the_installed_one():
    """Not python/sqdm_learner from the source tree (which has no stubs)."""
    here = Path(sq.__file__).resolve()
    assert "site-packages" in here.parts, here
    assert not here.is_relative_to(ROOT / "python"), here


def test_stubs_match_the_repository_proto():
    """The bundled stubs were generated from this checkout's proto (a stale install fails)."""
    assert sq.PROTO_SHA256 == hashlib.sha256(PROTO.read_bytes()).hexdigest()
    assert sq.pb2.DESCRIPTOR.name == "sqdm/learner/v1/learner.proto"
    assert sq.pb2.DESCRIPTOR.services_by_name["Learner"].full_name == "sqdm.learner.v1.Learner"
    assert hasattr(sq.pb2_grpc, "LearnerStub")


def test_the_wheel_carries_the_generated_stubs():
    wheel = os.environ.get("SQDM_WHEEL")
    if not wheel:
        pytest.fail("SQDM_WHEEL is not set: run scripts/test-python-client.sh, which builds the wheel")
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ("learner_pb2.py", "learner_pb2.pyi", "learner_pb2_grpc.py", "_source.py"):
        assert f"sqdm_learner/_pb/{f}" in names, sorted(names)
    assert "sqdm_learner/py.typed" in names
    assert not any(n.endswith(".proto") for n in names), "the wheel needs no proto"
    assert not any(n.startswith("sqdm/") for n in names), "no top-level sqdm package"


def test_imports_without_proto_or_grpc_tools(tmp_path):
    """A fresh interpreter in an empty directory, with grpc_tools made unimportable, imports the
    package and builds messages: nothing is generated or read from proto/ at run time."""
    code = (
        "import sys; sys.modules['grpc_tools'] = None\n"
        "import sqdm_learner as sq\n"
        "c = sq.session_config(4, 4, 1.0, method='ssgpr')\n"
        "assert c.method == sq.pb2.METHOD_SSGPR\n"
        "print('ok')\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("SQDM_")}
    out = subprocess.run([sys.executable, "-P", "-c", code], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
