"""Receives endo-edge's OpenIGTLink stream with pyigtl (PyPI, the Python OpenIGTLink package
of the SlicerIGT project) and prints a JSON summary: every header parsed and every body's CRC
checked with pyigtl's own functions, TRANSFORM and IMAGE messages decoded by pyigtl's message
classes.

pyigtl's client thread (`OpenIGTLinkClient`) cannot be used against a server that sends
models: its POLYDATA decoder fails on any message (0.3.4: it indexes a `struct.Struct`), and
the client then drops the connection and reconnects. So this script reads the socket itself
and hands each message to pyigtl, skipping POLYDATA bodies after their CRC check.

    python igtl_pyigtl.py HOST PORT SECONDS

Run by tests/tests/igtl.rs.
"""

import json
import socket
import struct
import sys
import time

import numpy as np
import pyigtl
from pyigtl.messages import CRC64, MessageBase

HEADER = MessageBase.IGTL_HEADER_SIZE


def recv_exactly(sock, n):
    data = bytearray()
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            return None
        data += chunk
    return bytes(data)


def main():
    host, port, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    sock = socket.create_connection((host, port), timeout=10)
    end = time.time() + seconds
    counts = {"TRANSFORM": 0, "IMAGE": 0, "POLYDATA": 0, "STATUS": 0, "other": 0}
    crc_errors = 0
    last_matrix = None
    image_shape = None
    image_spacing = None
    orthonormal = True
    latencies = []
    while time.time() < end:
        try:
            header = recv_exactly(sock, HEADER)
        except socket.timeout:
            break
        if header is None:
            break
        fields = MessageBase.parse_header(header)
        (crc,) = struct.unpack("> Q", header[50:58])
        body = recv_exactly(sock, fields["body_size"])
        if body is None:
            break
        if CRC64(body) != crc:
            crc_errors += 1
            continue
        kind = fields["message_type"]
        if kind not in ("TRANSFORM", "IMAGE"):
            counts[kind if kind in counts else "other"] += 1
            continue
        message = MessageBase.create_message(kind)
        message.unpack(fields, body)
        counts[kind] += 1
        if kind == "TRANSFORM":
            last_matrix = message.matrix
            r = np.asarray(message.matrix[0:3, 0:3], dtype=np.float64)
            orthonormal &= bool(np.allclose(r.T @ r, np.eye(3), atol=1e-3))
            latencies.append((time.time() - fields["timestamp"]) * 1000.0)
        else:
            image_shape = list(message.image.shape)
            image_spacing = [float(np.linalg.norm(message.ijk_to_world_matrix[0:3, i])) for i in range(3)]
    sock.close()
    latencies.sort()
    pct = lambda q: latencies[min(len(latencies) - 1, int(q * (len(latencies) - 1) + 0.5))] if latencies else None
    print(json.dumps({
        "pyigtl": pyigtl.__version__ if hasattr(pyigtl, "__version__") else "unknown",
        "counts": counts,
        "crc_errors": crc_errors,
        "orthonormal": orthonormal,
        "last_translation": None if last_matrix is None else [float(v) for v in last_matrix[0:3, 3]],
        "image_shape": image_shape,
        "image_spacing": image_spacing,
        "transform_latency_ms_p50": pct(0.5),
        "transform_latency_ms_p99": pct(0.99),
    }))


if __name__ == "__main__":
    main()
