"""The simulated range-bearing sensor: scans from the true pose and the scenario's landmarks."""

import logging

from nodes import world
from nodes.runtime import Acker, FlowControl
from nodes.support import DropCounter, decode_or_drop
from schemas import EndOfStream, Keys, Pose2D, RangeBearing, RangeBearingScan, TruthAssociations
from schemas.scenario import Scenario
from slamcore.simulation import simulate_scan

log = logging.getLogger("zslam.sensor")


class SensorLogic:
    """Pure: ``on_pose`` returns the scan (and its true associations) due at that pose."""

    def __init__(self, scenario: Scenario, keys: Keys):
        self.scenario = scenario
        self.keys = keys
        self.ids, self.landmarks = world.landmarks(scenario)
        self.model = world.sensor_model(scenario)
        self.rng = world.sensor_rng(scenario)
        self.seq = 0
        self.last_pose_seq = -1
        self.last_stamp = -1

    def on_pose(self, pose: Pose2D) -> list:
        if pose.seq <= self.last_pose_seq:
            return []
        self.last_pose_seq = pose.seq
        if pose.seq % self.scenario.sensor.every_ticks:
            return []
        s = self.scenario.sensor
        raw = simulate_scan(self.model, (pose.x, pose.y, pose.theta), self.landmarks, self.ids, self.rng)
        scan = RangeBearingScan(
            stamp_ns=pose.stamp_ns, seq=self.seq,
            observations=[RangeBearing(range=r, bearing=b, landmark_id=None if s.unknown_ids else lid)
                          for r, b, lid, _ in raw],
            range_std=s.range_std if s.declare_noise else None,
            bearing_std=s.bearing_std if s.declare_noise else None)
        truth = TruthAssociations(stamp_ns=pose.stamp_ns, seq=self.seq, scan_seq=self.seq,
                                  landmark_ids=[true_id for _, _, _, true_id in raw])
        self.seq += 1
        self.last_stamp = pose.stamp_ns
        return [(self.keys.scan, scan), (self.keys.truth_associations, truth)]

    def end(self, sent: tuple[int, int] | None = None) -> list:
        """The end marker; ``sent``: (seq, stamp) of the last scan actually published (default:
        the last one made)."""
        seq, stamp = sent if sent is not None else (self.seq - 1, self.last_stamp)
        return [(self.keys.eos("sensor"), EndOfStream(stamp_ns=max(stamp, 0), seq=0, stream="scan",
                                                      last_seq=seq, last_stamp_ns=stamp))]


async def run(ctx, scenario: Scenario, flow: dict[str, list[str]] | None = None, flow_grace: float = 0.0) -> int:
    """Scans from the sim's true poses, acknowledged on ``ack/sensor``; ``flow`` as for the sim."""
    keys = ctx.keys
    logic = SensorLogic(scenario, keys)
    drops = DropCounter(log)
    acker = Acker(ctx.session, keys, "sensor")
    ctx.subscribe(keys.truth_pose)
    ctx.subscribe(keys.eos("sim"))
    await ctx.pubs.wait_matching(ctx.pubs.declare({
        keys.scan: "RangeBearingScan", keys.truth_associations: "TruthAssociations",
        keys.eos("sensor"): "EndOfStream"}), required=False)
    fc = FlowControl(ctx.session, keys, flow or {}, grace=flow_grace)
    ctx.ready()
    last_pose = None
    sent = (-1, -1)  # (seq, stamp) of the last scan published
    try:
        while True:
            item = await ctx.inbox.next()
            if item is None:
                break
            key, data = item
            if key == keys.truth_pose:
                pose = decode_or_drop(Pose2D, key, data, drops)
                if pose is not None:
                    for k, msg in logic.on_pose(pose):
                        if not await fc.before_put(k, ctx.stop):
                            break
                        ctx.pubs.put(k, msg)
                        if k == keys.scan:
                            sent = (msg.seq, msg.stamp_ns)
                acker.received(key, drained=not len(ctx.inbox))
            else:
                eos = decode_or_drop(EndOfStream, key, data, drops)
                if eos is not None and eos.stream == "truth/pose":
                    last_pose = eos.last_seq
            if last_pose is not None and logic.last_pose_seq >= last_pose:
                break
        await fc.drained(ctx.stop)
    finally:
        fc.close()
        acker.undeclare()
    for k, msg in logic.end(sent):
        ctx.pubs.put(k, msg)
    return 0
