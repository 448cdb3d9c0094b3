# A plain zenoh-python client (nothing from zslam) printing live pose estimates.
import json
import sys

import zenoh

endpoint = sys.argv[1] if len(sys.argv) > 1 else "tcp/127.0.0.1:7447"
ns, count = (sys.argv[2] if len(sys.argv) > 2 else "zslam"), int(sys.argv[3] if len(sys.argv) > 3 else 10)
conf = zenoh.Config.from_json5(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint], "timeout_ms": 20000},
                                           "scouting": {"multicast": {"enabled": False}}}))
with zenoh.open(conf) as session, session.declare_subscriber(f"{ns}/estimate/pose") as sub:
    for _n, sample in zip(range(count), sub):
        est = json.loads(sample.payload.to_bytes())
        print(f"t={est['stamp_ns'] / 1e9:.1f}s x={est['x']:.3f} y={est['y']:.3f} theta={est['theta']:.3f}", flush=True)
