"""A ROS 2 subscriber of endo-edge's rmw_zenoh topics that endo-edge did not write.

Written against rmw_zenoh's conventions only, with the official zenoh Python package and
rosbags (its Jazzy type store: message definitions and RIHS01 type hashes): it subscribes to
every key of the ROS domain (`<domain>/**`) and to the graph's liveliness tokens
(`@ros2_lv/<domain>/**`), and for every sample checks

- the key: `<domain>/<topic>/<DDS type name>/<type hash>`, the hash equal to the one rosbags
  computes for that type;
- the payload: a CDR little-endian encapsulation header, decoded by rosbags as that type;
- the attachment: zenoh-ext serialization of (sequence number i64, source timestamp i64,
  GID [u8; 16]), sequence numbers rising per publisher (gaps counted), the timestamp close to now, the
  GID equal to the XXH3-128 of the publisher's liveliness token (as rmw_zenoh derives it);
- that a liveliness token announces the publisher of every key, under a node token.

It stops when the node's liveliness token is withdrawn (`--until-gone`), or once markers have
been quiet for a while (then it also asks for the graph as a late joiner would), or at the
timeout, and prints one JSON object. Samples are only stored on arrival (with the arrival time)
and decoded afterwards, so the latencies (header stamp → arrival) are the transport's.

    python ros2_client.py --connect tcp/127.0.0.1:7447 [--domain 0] [--until-gone | --quiet 3] [--timeout 60]
"""

import argparse
import json
import struct
import sys
import threading
import time

import xxhash
import zenoh

from peer import peer_config
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_JAZZY)


def ros_type(dds: str) -> str:
    """`pkg::msg::dds_::Name_` → `pkg/msg/Name`."""
    parts = dds.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        raise ValueError(f"not a DDS type name: {dds}")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def varint(b: bytes, i: int):
    v, shift = 0, 0
    while True:
        c = b[i]
        i += 1
        v |= (c & 0x7F) << shift
        if c < 0x80:
            return v, i
        shift += 7


def parse_attachment(b: bytes):
    seq, ts = struct.unpack_from("<qq", b, 0)
    n, i = varint(b, 16)
    if n != 16 or len(b) != i + 16:
        raise ValueError(f"GID of {n} bytes, attachment of {len(b)}")
    return seq, ts, b[i:]


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def percentiles(v):
    if not v:
        return {"count": 0, "p50_ms": None, "p99_ms": None}
    v = sorted(v)
    return {"count": len(v), "p50_ms": v[len(v) // 2], "p99_ms": v[min(len(v) - 1, int(0.99 * len(v)))]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", required=True)
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--quiet", type=float, default=3.0)
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--until-gone", action="store_true",
                    help="stop when the node's liveliness token is withdrawn (else after --quiet s without markers)")
    args = ap.parse_args()

    conf = peer_config(args.connect)

    lock = threading.Lock()
    topics = {}  # topic -> counters
    errors = []
    last_seq = {}  # gid -> seq
    gids = {}  # key -> gid
    markers = {}  # id -> (action, points)
    marker_msgs = [0]
    last_marker = [None]
    tokens = set()
    samples = []  # a few decoded examples

    def err(msg: str):
        with lock:
            if len(errors) < 20:
                errors.append(msg)

    latency = {"pose": [], "marker": []}  # ms from the header's stamp (capture) to arrival

    received = []  # (arrival ns, key, payload, attachment): decoded after the stream ends, so
    # that decoding (pure Python, slow for large markers) never delays the arrival of the next
    # sample and the latencies are the transport's
    gone = threading.Event()

    def on_sample(sample: zenoh.Sample):
        arrived = time.time_ns()
        att = sample.attachment
        item = (arrived, str(sample.key_expr), bytes(sample.payload.to_bytes()), None if att is None else bytes(att.to_bytes()))
        with lock:
            received.append(item)
            if item[1].split("/")[-2] == "visualization_msgs::msg::dds_::Marker_":
                last_marker[0] = time.monotonic()

    def process(arrived, key, data, att):
        parts = key.split("/")
        try:
            domain, topic, dds, hash_ = int(parts[0]), "/" + "/".join(parts[1:-2]), parts[-2], parts[-1]
            rtype = ros_type(dds)
        except (ValueError, IndexError) as e:
            err(f"{key}: key: {e}")
            return
        t = topics.setdefault(topic, {"type": rtype, "count": 0, "bad_hash": 0, "bad_payload": 0, "bad_attachment": 0})
        t["count"] += 1
        if domain != args.domain:
            err(f"{key}: domain {domain}")
        if hash_ != TS.hash_rihs01(rtype):
            t["bad_hash"] += 1
            err(f"{key}: hash {hash_} is not rosbags' {TS.hash_rihs01(rtype)}")
        try:
            if data[:4] != b"\x00\x01\x00\x00":
                raise ValueError(f"encapsulation {data[:4].hex()}")
            msg = TS.deserialize_cdr(data, rtype)
        except Exception as e:  # noqa: BLE001 - any decoding failure is the finding
            t["bad_payload"] += 1
            err(f"{key}: payload: {e}")
            return
        try:
            if att is None:
                raise ValueError("no attachment")
            seq, ts, gid = parse_attachment(att)
            if abs(ts - arrived) > 60e9:
                raise ValueError(f"source timestamp {ts} not near now")
            with lock:
                prev = last_seq.get(gid, 0)
                last_seq[gid] = max(seq, prev)
                gids[key] = gid
                if seq <= prev:
                    raise ValueError(f"sequence {prev} then {seq}")
                # A gap is a sample the publisher sent and zenoh dropped on the way (allowed
                # for the topics sent with CongestionControl::Drop; counted).
                t["gaps"] = t.get("gaps", 0) + (seq - prev - 1)
        except (ValueError, struct.error, IndexError) as e:
            t["bad_attachment"] += 1
            err(f"{key}: attachment: {e}")
        with lock:
            if rtype == "visualization_msgs/msg/Marker":
                marker_msgs[0] += 1
                if msg.type != 11 or msg.header.frame_id != "endo_world" or len(msg.points) % 3 != 0:
                    err(f"marker {msg.id}: type {msg.type}, frame {msg.header.frame_id}, {len(msg.points)} points")
                if len(msg.colors) != len(msg.points):
                    err(f"marker {msg.id}: {len(msg.colors)} colours for {len(msg.points)} points")
                markers[(msg.ns, msg.id)] = (msg.action, len(msg.points))
                latency["marker"].append((arrived - stamp_ns(msg.header)) / 1e6)
            elif rtype == "geometry_msgs/msg/PoseStamped":
                t.setdefault("frames", set()).add(msg.header.frame_id)
                latency["pose"].append((arrived - stamp_ns(msg.header)) / 1e6)
                q = msg.pose.orientation
                t["unit_quaternion"] = t.get("unit_quaternion", True) and abs(q.x**2 + q.y**2 + q.z**2 + q.w**2 - 1) < 1e-6
            elif rtype == "tf2_msgs/msg/TFMessage":
                for tr in msg.transforms:
                    t.setdefault("frames", set()).add(f"{tr.header.frame_id}->{tr.child_frame_id}")
            elif rtype == "sensor_msgs/msg/CompressedImage":
                ok = msg.format == "jpeg" and bytes(msg.data[:2]) == b"\xff\xd8"
                t["jpeg"] = t.get("jpeg", 0) + int(ok)
            elif rtype == "diagnostic_msgs/msg/DiagnosticArray":
                if msg.status:
                    s = msg.status[0]
                    t["last"] = {"name": s.name, "level": int(s.level), "message": s.message,
                                 "hardware_id": s.hardware_id, "values": len(s.values)}

    withdrawn = set()

    def on_token(sample: zenoh.Sample):
        key = str(sample.key_expr)
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                tokens.add(key)
            else:
                withdrawn.add(key)
                if key.split("/")[5:6] == ["NN"]:
                    gone.set()

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(f"{args.domain}/**", on_sample)
        lsub = session.liveliness().declare_subscriber(f"@ros2_lv/{args.domain}/**", on_token, history=True)
        start = time.monotonic()
        graph = set()
        while time.monotonic() - start < args.timeout:
            time.sleep(0.2)
            with lock:
                lm = last_marker[0]
            if args.until_gone and gone.is_set():
                break
            if not args.until_gone and lm is not None and time.monotonic() - lm > args.quiet:
                # The graph as a late joiner sees it, while the node is up.
                for reply in session.liveliness().get(f"@ros2_lv/{args.domain}/**", timeout=5.0):
                    if reply.ok is not None:
                        graph.add(str(reply.ok.key_expr))
                break
        time.sleep(0.5)  # the rest of the withdrawals
        sub.undeclare()
        lsub.undeclare()

    for item in received:
        process(*item)

    with lock:
        # Every key's publisher is announced, and its GID is the hash of that announcement.
        announced = {}
        nodes = []
        for tok in tokens:
            p = tok.split("/")
            if len(p) >= 9 and p[5] == "NN":
                nodes.append({"namespace": p[7].replace("%", "/"), "name": p[8]})
            if len(p) == 13 and p[5] == "MP":
                topic = p[9].replace("%", "/")
                announced[topic] = {"type": p[10], "hash": p[11], "qos": p[12],
                                    "gid": xxhash.xxh3_128_intdigest(tok.encode()).to_bytes(16, "little")}
        unannounced = []
        gid_mismatch = []
        for key, gid in gids.items():
            parts = key.split("/")
            topic = "/" + "/".join(parts[1:-2])
            a = announced.get(topic)
            if a is None or a["type"] != parts[-2] or a["hash"] != parts[-1]:
                unannounced.append(key)
            elif a["gid"] != gid:
                gid_mismatch.append(key)
        live = {k: v for k, v in markers.items() if v[0] == 0}
        out = {
            "topics": {k: {kk: (sorted(vv) if isinstance(vv, set) else vv) for kk, vv in v.items()} for k, v in topics.items()},
            "errors": errors,
            "nodes": nodes,
            "publishers": {k: {"type": v["type"], "qos": v["qos"]} for k, v in announced.items()},
            "unannounced": unannounced,
            "gid_mismatch": gid_mismatch,
            "marker_msgs": marker_msgs[0],
            "markers_live": len(live),
            "markers_deleted": len(markers) - len(live),
            "triangles_live": sum(n // 3 for _, n in live.values()),
            "tokens": len(tokens),
            "tokens_withdrawn": len(withdrawn & tokens),
            "graph_on_get": len(graph) if not args.until_gone else None,
            "pose_latency": percentiles(latency["pose"]),
            "marker_latency": percentiles(latency["marker"]),
        }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
