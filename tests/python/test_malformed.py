"""Malformed-input corpus: random and mutated bytes to UploadRig (and inline to Sample).

Every answer must be OK or INVALID_ARGUMENT (a client error that names the field); anything else
(INTERNAL, UNKNOWN, UNAVAILABLE, a dropped connection) fails. Health must answer SERVING
throughout and the server process must still be running at the end.
"""

import os
import random
import struct

import grpc

import health_pb2
from vips.v1 import pose_space_pb2 as pb
from vips.v1 import pose_space_pb2_grpc as pb_grpc

CASES = int(os.environ.get("VIPS_CORPUS_CASES", "300"))


def mutations(glb, rng):
    """Yields (label, bytes) test cases derived from a valid GLB."""
    yield "empty-ish", b"\x00"
    yield "magic only", b"glTF"
    yield "header only", glb[:12]
    yield "json text", b'{"asset":{"version":"2.0"},"nodes":[{"children":[0]}],"scenes":[{"nodes":[0]}]}'
    yield "huge length", glb[:8] + struct.pack("<I", 0xFFFFFFFF) + glb[12:]
    yield "bad chunk length", glb[:12] + struct.pack("<I", 0x7FFFFFFF) + glb[16:]
    json_len = struct.unpack("<I", glb[12:16])[0]
    json_chunk = glb[20:20 + json_len]
    for old, new in [(b'"count":', b'"count":99999999'), (b'"byteOffset":', b'"byteOffset":4000000000'),
                     (b'"joints":[', b'"joints":[9999,'), (b'"inverseBindMatrices":', b'"inverseBindMatrices":77'),
                     (b'"children":[', b'"children":[0,'), (b'"skin":', b'"skin":42')]:
        if old in json_chunk:
            mutated = json_chunk.replace(old, new, 1)
            pad = (-len(mutated)) % 4
            mutated += b" " * pad
            body = struct.pack("<II", len(mutated), 0x4E4F534A) + mutated + glb[20 + json_len:]
            yield f"json {new!r}", b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body
    i = 0
    while True:
        i += 1
        kind = rng.randrange(4)
        if kind == 0:
            yield "random", rng.randbytes(rng.randrange(1, 4096))
        elif kind == 1:
            b = bytearray(glb)
            for _ in range(rng.randrange(1, 20)):
                b[rng.randrange(len(b))] = rng.randrange(256)
            yield "flips", bytes(b)
        elif kind == 2:
            yield "truncated", glb[: rng.randrange(1, len(glb))]
        else:
            b = bytearray(glb)
            # Mutate inside the JSON chunk, where structure lives.
            for _ in range(rng.randrange(1, 8)):
                b[20 + rng.randrange(json_len)] = rng.choice(b'0123456789[]{}",:-e.')
            yield "json flips", bytes(b)


def test_malformed_corpus(server, example_glb):
    rng = random.Random(1234)
    counts = {}
    failures = []
    with server.channel() as ch:
        stub = pb_grpc.PoseSpaceStub(ch)
        for n, (label, data) in enumerate(mutations(example_glb, rng)):
            if n >= CASES:
                break
            if n % 10 == 0:
                assert server.health(ch) == health_pb2.HealthCheckResponse.SERVING, f"health failed at case {n}"
            try:
                if n % 25 == 24:
                    stub.Sample(pb.SampleRequest(rig=pb.RigRef(glb=data), count=1, steps=2), timeout=60)
                else:
                    stub.UploadRig(pb.UploadRigRequest(glb=data), timeout=60)
                code = grpc.StatusCode.OK
            except grpc.RpcError as e:
                code = e.code()
                if code == grpc.StatusCode.INVALID_ARGUMENT and not e.details():
                    failures.append((n, label, "INVALID_ARGUMENT without a message"))
            counts[code.name] = counts.get(code.name, 0) + 1
            if code not in (grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT):
                failures.append((n, label, code.name))
        assert server.health(ch) == health_pb2.HealthCheckResponse.SERVING
    assert server.proc.poll() is None, "vips-server died"
    print(f"\nmalformed corpus: {sum(counts.values())} cases, by status {counts}")
    assert not failures, f"{len(failures)} bad answers, first: {failures[:10]}"
