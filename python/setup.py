"""Build hook: generates the gRPC stubs from the repository's proto/ at build time.

`pip install ./python` (or `pip wheel ./python`) runs `build_py` in an isolated environment
whose only tools are the pinned `[build-system] requires`; the stubs are generated into the build
tree, so the wheel carries them and needs no proto/ and no grpcio-tools at run time.

Where the proto is looked for, first hit wins:
  1. `$SQDM_PROTO_DIR` (a directory holding `sqdm/learner/v1/learner.proto`);
  2. `proto/` beside this file (an sdist carries a copy there, see `Sdist`);
  3. `../proto`, the repository's own (a build from a checkout: pip builds a local directory
     in place, so the parent is reachable).
A missing proto is a build error naming every place looked in, never a wheel without stubs.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).resolve().parent
PROTO_FILE = "sqdm/learner/v1/learner.proto"
PACKAGE = "sqdm_learner/_pb"
GENERATED = ("learner_pb2.py", "learner_pb2.pyi", "learner_pb2_grpc.py")


def proto_root() -> Path:
    candidates = []
    env = os.environ.get("SQDM_PROTO_DIR")
    if env:
        candidates.append(Path(env))
    candidates += [HERE / "proto", HERE.parent / "proto"]
    for c in candidates:
        if (c / PROTO_FILE).is_file():
            return c.resolve()
    raise RuntimeError(
        f"{PROTO_FILE} not found; looked in: " + ", ".join(str(c) for c in candidates)
        + " (set SQDM_PROTO_DIR to the directory holding sqdm/)"
    )


def generate(out_dir: Path) -> None:
    """Runs grpcio-tools' protoc on the proto and writes the stubs into `out_dir`.

    protoc names modules after the proto's path (`sqdm.learner.v1.learner_pb2`); the gRPC module's
    import of its messages is rewritten to a relative one so the stubs live inside this package
    and no top-level `sqdm` package is installed. The descriptor keeps the proto's real file name,
    so it matches what the server's reflection reports.
    """
    import grpc_tools
    from grpc_tools import protoc

    root = proto_root()
    proto = root / PROTO_FILE
    well_known = Path(grpc_tools.__file__).parent / "_proto"
    with tempfile.TemporaryDirectory(prefix="sqdm-stubs-") as tmp:
        rc = protoc.main(
            [
                "grpc_tools.protoc",
                f"-I{root}",
                f"-I{well_known}",
                f"--python_out={tmp}",
                f"--pyi_out={tmp}",
                f"--grpc_python_out={tmp}",
                str(proto),
            ]
        )
        if rc != 0:
            raise RuntimeError(f"protoc failed with status {rc} on {proto}")
        src = Path(tmp) / "sqdm/learner/v1"
        out_dir.mkdir(parents=True, exist_ok=True)
        for name in GENERATED:
            text = (src / name).read_text()
            if name == "learner_pb2_grpc.py":
                text, n = re.subn(
                    r"^from sqdm\.learner\.v1 import learner_pb2 as", "from . import learner_pb2 as", text, flags=re.M
                )
                if n != 1:
                    raise RuntimeError("unexpected import layout in the generated learner_pb2_grpc.py")
            (out_dir / name).write_text(text)
    digest = hashlib.sha256(proto.read_bytes()).hexdigest()
    (out_dir / "_source.py").write_text(
        '"""Which proto the stubs beside this file were generated from (written by setup.py)."""\n\n'
        f"PROTO_FILE = {PROTO_FILE!r}\nPROTO_SHA256 = {digest!r}\n"
        f"GRPCIO_TOOLS_VERSION = {getattr(grpc_tools, '__version__', '')!r}\n"
    )


class BuildPy(build_py):
    """`build_py` that also writes the generated stubs (into the source tree for editable installs)."""

    def run(self) -> None:
        super().run()
        if self.editable_mode:
            generate(HERE / PACKAGE)
        else:
            generate(Path(self.build_lib) / PACKAGE)


class Sdist(sdist):
    """`sdist` that carries a copy of the proto, so a build from the sdist needs no checkout."""

    def make_release_tree(self, base_dir: str, files) -> None:
        super().make_release_tree(base_dir, files)
        dest = Path(base_dir) / "proto" / PROTO_FILE
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(proto_root() / PROTO_FILE, dest)


setup(cmdclass={"build_py": BuildPy, "sdist": Sdist})
