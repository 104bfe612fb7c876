"""The committed generated modules match ``protos/t2mem.proto`` (``make protos`` regenerates them)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2

from t2mem_protos import t2mem_pb2, t2mem_pb2_grpc

ROOT = Path(__file__).resolve().parents[2]
GENERATED = ("t2mem_pb2.py", "t2mem_pb2_grpc.py", "t2mem_pb2.pyi")
STALE = "protos/ generated modules are stale: run `make protos` and commit the result"


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory) -> Path:
    """protoc output for the current proto, in a temporary tree, plus its descriptor set."""
    out = tmp_path_factory.mktemp("protos")
    subprocess.run(
        [
            sys.executable, "-m", "grpc_tools.protoc", "-I", f"t2mem_protos={ROOT / 'protos'}",
            f"--python_out={out}", f"--grpc_python_out={out}", f"--pyi_out={out}",
            f"--descriptor_set_out={out / 'set.pb'}", "t2mem_protos/t2mem.proto",
        ],
        check=True,
        cwd=ROOT,
    )  # fmt: skip
    return out


def _generator_version(text: str) -> str:
    return re.search(r"GRPC_GENERATED_VERSION = '([^']+)'", text).group(1)


def _without_json_names(messages) -> None:
    """protoc's descriptor sets spell out json_name; the embedded descriptor leaves it implicit."""
    for message in messages:
        for f in message.field:
            f.ClearField("json_name")
        _without_json_names(message.nested_type)


def test_descriptor_matches_the_proto(regenerated):
    fresh = descriptor_pb2.FileDescriptorSet.FromString((regenerated / "set.pb").read_bytes()).file[0]
    committed = descriptor_pb2.FileDescriptorProto.FromString(t2mem_pb2.DESCRIPTOR.serialized_pb)
    _without_json_names(fresh.message_type)
    assert committed == fresh, STALE


def test_files_match_byte_for_byte(regenerated):
    committed_grpc = (ROOT / "protos" / "t2mem_pb2_grpc.py").read_text()
    fresh_grpc = (regenerated / "t2mem_protos" / "t2mem_pb2_grpc.py").read_text()
    if _generator_version(committed_grpc) != _generator_version(fresh_grpc):
        pytest.skip(
            f"installed grpcio-tools generates for grpcio {_generator_version(fresh_grpc)}, the committed "
            f"files for {_generator_version(committed_grpc)} (the descriptor test still checks content)"
        )
    for name in GENERATED:
        assert (ROOT / "protos" / name).read_bytes() == (regenerated / "t2mem_protos" / name).read_bytes(), (
            f"{name}: {STALE}"
        )


def test_grpc_module_imports_pb2_as_part_of_the_package():
    source = Path(t2mem_pb2_grpc.__file__).read_text()
    assert "from t2mem_protos import t2mem_pb2" in source
    assert t2mem_pb2_grpc.t2mem__protos_dot_t2mem__pb2 is t2mem_pb2
    assert t2mem_pb2.DESCRIPTOR.services_by_name["PolicyService"].full_name == "t2mem.v1.PolicyService"
