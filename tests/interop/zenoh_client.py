"""A client of endo-edge's zenoh protocol that endo-edge did not write.

Written against docs/zenoh-protocol.md only, with the official zenoh Python package and
trimesh: it subscribes to `endo/*/mesh/**` and `endo/*/pose`, waits until the mesh stream has
been quiet for a while, asks the towers' queryables for `endo/*/mesh/**`, loads every mesh it
holds with trimesh, and prints one JSON object with what it saw.

    python zenoh_client.py --connect tcp/127.0.0.1:7447 [--quiet 3] [--timeout 60]
"""

import argparse
import io
import json
import sys
import threading
import time

import trimesh
import zenoh

from peer import peer_config


def load_glb(data: bytes):
    """Vertices and faces of a GLB, or raises."""
    scene = trimesh.load(io.BytesIO(data), file_type="glb", process=False, force="scene")
    meshes = list(scene.geometry.values())
    if not meshes:
        raise ValueError("no geometry")
    return sum(len(m.vertices) for m in meshes), sum(len(m.faces) for m in meshes)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", required=True, help="zenoh endpoint of the tower")
    ap.add_argument("--quiet", type=float, default=3.0, help="seconds without mesh samples that end the live phase")
    ap.add_argument("--timeout", type=float, default=60.0, help="give up after this many seconds")
    args = ap.parse_args()

    conf = peer_config(args.connect)

    lock = threading.Lock()
    live = {}
    stamps_ok = [0]
    poses = [0]
    last_mesh = [None]

    def on_mesh(sample: zenoh.Sample):
        key = str(sample.key_expr)
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                live[key] = bytes(sample.payload.to_bytes())
                att = sample.attachment
                if att is not None:
                    stamp = json.loads(bytes(att.to_bytes()))
                    if isinstance(stamp.get("seq"), int) and stamp.get("t_capture_unix_ns", 0) > 0:
                        stamps_ok[0] += 1
            else:
                live.pop(key, None)
            last_mesh[0] = time.monotonic()

    def on_pose(sample: zenoh.Sample):
        pose = json.loads(bytes(sample.payload.to_bytes()))
        if pose.get("state") in ("initialised", "tracking", "lost", "not-run"):
            with lock:
                poses[0] += 1

    start = time.monotonic()
    with zenoh.open(conf) as session:
        subs = [
            session.declare_subscriber("endo/*/mesh/**", on_mesh),
            session.declare_subscriber("endo/*/pose", on_pose),
        ]
        while time.monotonic() - start < args.timeout:
            time.sleep(0.1)
            with lock:
                t = last_mesh[0]
            if t is not None and time.monotonic() - t >= args.quiet:
                break
        replies = session.get(
            "endo/*/mesh/**",
            consolidation=zenoh.ConsolidationMode.NONE,
            congestion_control=zenoh.CongestionControl.BLOCK,
            timeout=10.0,
        )
        queried = {}
        for reply in replies:
            if reply.ok is not None:
                queried[str(reply.ok.key_expr)] = bytes(reply.ok.payload.to_bytes())
        del subs

    result = {"live_chunks": len(live), "live_stamped": stamps_ok[0], "poses": poses[0], "queried_chunks": len(queried)}
    for name, chunks in (("live", live), ("queried", queried)):
        vertices = faces = 0
        failed = []
        for key, data in sorted(chunks.items()):
            try:
                v, f = load_glb(data)
                vertices += v
                faces += f
            except Exception as e:  # noqa: BLE001 - every failure is reported, none hidden
                failed.append(f"{key}: {e}")
        result[f"{name}_vertices"] = vertices
        result[f"{name}_faces"] = faces
        result[f"{name}_failed"] = failed
    result["queried_keys"] = sorted(queried)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
