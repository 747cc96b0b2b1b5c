"""Builds the package with its gRPC stubs generated from the repository's proto/.

`pip install ./python` runs grpc_tools.protoc over proto/proto/descrl/v1/*.proto into
the built package's descrl/v1/ (the stubs are never committed). DESCRL_PROTO_DIR
points elsewhere when the package is built outside the repository.
"""

import glob
import os

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = os.path.dirname(os.path.abspath(__file__))


def proto_root():
    root = os.environ.get("DESCRL_PROTO_DIR", os.path.join(HERE, "..", "proto", "proto"))
    if not glob.glob(os.path.join(root, "descrl", "v1", "*.proto")):
        raise SystemExit(
            f"descrl: no descrl/v1/*.proto under {root}: build from the repository "
            "(pip install ./python) or set DESCRL_PROTO_DIR to proto/proto"
        )
    return root


def generate(out_dir):
    from grpc_tools import protoc  # a build requirement (pyproject.toml)

    root = proto_root()
    protos = sorted(glob.glob(os.path.join(root, "descrl", "v1", "*.proto")))
    include = os.path.join(os.path.dirname(protoc.__file__), "_proto")
    args = ["protoc", f"-I{root}", f"-I{include}", f"--python_out={out_dir}", f"--grpc_python_out={out_dir}"]
    args += [os.path.relpath(p, root) for p in protos]
    if protoc.main(args) != 0:
        raise SystemExit(f"descrl: protoc failed on {protos}")


class BuildWithStubs(build_py):
    def run(self):
        super().run()
        generate(self.build_lib)


setup(cmdclass={"build_py": BuildWithStubs})
