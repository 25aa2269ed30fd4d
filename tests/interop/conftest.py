"""Fixtures for the interop tests: Python stubs generated from our .proto by
grpcio-tools (an independent protobuf compiler), and a running `e3pose serve`."""
import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


# A session's first reply under the default safety table ([safety]
# confirm_first_estimate): its own estimate, sent flagged until the next
# navigator agrees with it.
HELD_FIRST_ESTIMATE = "the session's first estimate: sent flagged, unconfirmed until the next navigator agrees"


def assert_served(pb2, reply, k: int) -> None:
    """Navigator k of a session whose estimates all agree: the first is held, the rest OK."""
    if k == 0:
        assert (reply.status, reply.reason) == (pb2.STATUS_LOW_CONFIDENCE, HELD_FIRST_ESTIMATE), reply.reason
    else:
        assert reply.status == pb2.STATUS_OK, reply.reason


def _binary() -> Path:
    exe = os.environ.get("E3POSE_BIN")
    if exe:
        return Path(exe)
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    for profile in ("debug", "release"):
        p = target / profile / "e3pose"
        if p.exists():
            return p
    raise RuntimeError("e3pose binary not built: run cargo build -p e3pose-server first")


@pytest.fixture(scope="session")
def stubs(tmp_path_factory):
    from grpc_tools import protoc

    out = tmp_path_factory.mktemp("stubs")
    proto_dir = ROOT / "proto" / "proto"
    rc = protoc.main([
        "protoc", f"-I{proto_dir}", f"--python_out={out}", f"--grpc_python_out={out}",
        str(proto_dir / "e3pose" / "v1" / "e3pose.proto"),
    ])
    assert rc == 0, "grpcio-tools could not compile e3pose.proto"
    for d in (out / "e3pose", out / "e3pose" / "v1"):
        (d / "__init__.py").touch()
    sys.path.insert(0, str(out))
    from e3pose.v1 import e3pose_pb2, e3pose_pb2_grpc

    return e3pose_pb2, e3pose_pb2_grpc


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def permissive_bundle(dst: Path) -> Path:
    """The random-weight golden bundle with brain threshold 0: untrained, so
    every voxel counts as brain, which is enough to exercise the plumbing."""
    src = ROOT / "train" / "fixtures" / "golden" / "tiny"
    dst.mkdir(parents=True, exist_ok=True)
    for f in ("manifest.json", "weights.safetensors"):
        shutil.copy(src / f, dst / f)
    m = json.loads((dst / "manifest.json").read_text())
    m["preprocessing"]["brain_threshold"] = 0.0
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


class Server:
    def __init__(self, tmp: Path, config_text: str = "", calibration: dict | None = None,
                 file_size_limit: int | None = None):
        self.grpc_port = _free_port()
        self.http_port = _free_port()
        self.record_dir = tmp / "recordings"
        model = permissive_bundle(tmp / "bundle")
        if calibration is not None:
            (model / "confidence.json").write_text(json.dumps(calibration))
        self.model = model
        config = []
        if config_text:
            path = tmp / "e3pose.toml"
            path.write_text(config_text)
            config = ["--config", str(path)]
        self.proc = subprocess.Popen(
            [str(_binary()), "serve", *config, "--model", str(model), "--backend", "cpu",
             "--grpc-listen", f"127.0.0.1:{self.grpc_port}",
             "--http-listen", f"127.0.0.1:{self.http_port}",
             "--record-dir", str(self.record_dir)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )
        if file_size_limit is not None:
            # `ulimit -f` for the server alone, set before any session opens a
            # recording: a disk that fills at that size.
            resource.prlimit(self.proc.pid, resource.RLIMIT_FSIZE, (file_size_limit, file_size_limit))
        deadline = time.time() + 60
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError("server exited: " + self.proc.stderr.read().decode())
            try:
                socket.create_connection(("127.0.0.1", self.grpc_port), timeout=0.5).close()
                return
            except OSError:
                time.sleep(0.1)
        self.proc.kill()
        raise RuntimeError("server did not start listening within 60 s")

    @property
    def target(self):
        return f"127.0.0.1:{self.grpc_port}"

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                raise


@pytest.fixture
def server(tmp_path):
    s = Server(tmp_path)
    yield s
    s.stop()


BRIDGE_SLICES = 4


@pytest.fixture
def bridge_server(tmp_path):
    """The server with the ERTI and MRD bridges on free loopback ports."""
    ports = {name: _free_port() for name in ("images", "transforms", "mrd")}
    stack = f'orientation = "axial"\nslices = {BRIDGE_SLICES}\nthickness_mm = 3.0\nspacing_mm = 3.5\n'
    text = (
        f'[erti]\nenabled = true\nimages = "127.0.0.1:{ports["images"]}"\n'
        f'transforms = "127.0.0.1:{ports["transforms"]}"\n[erti.stack]\n{stack}'
        f'[mrd]\nenabled = true\nlisten = "127.0.0.1:{ports["mrd"]}"\n[mrd.stack]\n{stack}'
    )
    s = Server(tmp_path, text)
    s.ports = ports
    # The server binds the bridge ports before the gRPC port it waited for.
    yield s
    s.stop()
