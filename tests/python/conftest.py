"""Starts vips-server on a free loopback port for the Python client tests."""

import os
import socket
import subprocess
import sys
import tempfile
import time

import pytest

sys.path.insert(0, os.environ["VIPS_PY_GEN"])

import grpc  # noqa: E402
import health_pb2  # noqa: E402
import health_pb2_grpc  # noqa: E402


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, proc, addr, workdir):
        self.proc = proc
        self.addr = addr
        self.workdir = workdir

    def channel(self):
        return grpc.insecure_channel(
            self.addr,
            options=[
                ("grpc.max_receive_message_length", 64 * 1024 * 1024),
                ("grpc.max_send_message_length", 64 * 1024 * 1024),
            ],
        )

    def health(self, channel, timeout=5.0):
        stub = health_pb2_grpc.HealthStub(channel)
        return stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=timeout).status


@pytest.fixture(scope="session")
def server():
    workdir = tempfile.mkdtemp(prefix="vips-py-")
    port = free_port()
    addr = f"127.0.0.1:{port}"
    log = open(os.path.join(workdir, "server.log"), "wb")
    proc = subprocess.Popen(
        [
            os.environ["VIPS_SERVER_BIN"],
            "--listen", addr,
            "--metrics-listen", "off",
            "--cache-dir", os.path.join(workdir, "rigs"),
            "--max-in-flight", "16",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    srv = Server(proc, addr, workdir)
    deadline = time.time() + 120
    status = None
    with srv.channel() as ch:
        while time.time() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"vips-server exited with {proc.returncode}; see {log.name}")
            try:
                status = srv.health(ch, timeout=1.0)
                if status == health_pb2.HealthCheckResponse.SERVING:
                    break
            except grpc.RpcError:
                pass
            time.sleep(0.2)
        else:
            proc.kill()
            raise RuntimeError(f"vips-server did not become SERVING (last status {status})")
    yield srv
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


@pytest.fixture(scope="session")
def example_glb(server):
    path = os.path.join(server.workdir, "biped.glb")
    subprocess.run(
        [os.environ["VIPS_CLI_BIN"], "example-rig", "--creature", "biped", "--out", path],
        check=True,
    )
    with open(path, "rb") as f:
        return f.read()
