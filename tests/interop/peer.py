"""The zenoh configuration the interop clients open: a peer that connects to the tower's one
endpoint, listens nowhere and does not scout (so it only ever talks to the appliance under test)."""

import json

import zenoh


def peer_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf
