"""The simulated robot: true pose and noisy odometry every tick, the true landmarks at start."""

import asyncio
import logging
import time

from nodes import world
from nodes.runtime import FlowControl
from schemas import EndOfStream, Keys, LandmarkLayout, LandmarkPoint, Odometry, Pose2D
from schemas.scenario import Scenario

log = logging.getLogger("zslam.sim")


class SimLogic:
    """Pure: ``start()`` then ``tick()`` until ``done``; each returns (key, message) pairs."""

    def __init__(self, scenario: Scenario, keys: Keys):
        self.scenario = scenario
        self.keys = keys
        self.robot = world.robot(scenario)
        self.ids, self.landmarks = world.landmarks(scenario)
        self.dt_ns = world.tick_ns(scenario)
        self.ticks = world.tick_count(scenario)
        self.k = 0
        self.odom_seq = 0

    @property
    def done(self) -> bool:
        return self.k >= self.ticks

    def _pose(self) -> Pose2D:
        x, y, th = (float(v) for v in self.robot.pose)
        return Pose2D(stamp_ns=self.k * self.dt_ns, seq=self.k, x=x, y=y, theta=th)

    def start(self) -> list:
        layout = LandmarkLayout(stamp_ns=0, seq=0, landmarks=[
            LandmarkPoint(id=i, x=float(p[0]), y=float(p[1])) for i, p in zip(self.ids, self.landmarks)])
        return [(self.keys.truth_landmarks, layout), (self.keys.truth_pose, self._pose())]

    def tick(self) -> list:
        dt = self.dt_ns / 1e9
        v, omega = self.robot.step(self.k * dt, dt)
        self.k += 1
        noise = self.scenario.odometry
        odom = Odometry(stamp_ns=self.k * self.dt_ns, seq=self.odom_seq, v=float(v), omega=float(omega), dt=dt,
                        v_std=noise.v_std if noise.declare_noise else None,
                        omega_std=noise.omega_std if noise.declare_noise else None)
        self.odom_seq += 1
        return [(self.keys.truth_pose, self._pose()), (self.keys.odom, odom)]

    def end(self, sent: dict[str, tuple[int, int]] | None = None) -> list:
        """The end markers; ``sent``: key -> (seq, stamp) of the last message actually published
        (a run stopped mid-tick did not publish all of the tick). Default: everything ticked."""
        last = self.k * self.dt_ns
        if sent is None:
            sent = {self.keys.truth_pose: (self.k, last)}
            if self.odom_seq:
                sent[self.keys.odom] = (self.odom_seq - 1, last)
        eos = self.keys.eos("sim")
        out = []
        for i, (stream, key) in enumerate((("truth/pose", self.keys.truth_pose), ("odom", self.keys.odom))):
            seq, stamp = sent.get(key, (-1, -1))
            out.append((eos, EndOfStream(stamp_ns=max(stamp, 0), seq=i, stream=stream, last_seq=seq,
                                         last_stamp_ns=stamp)))
        return out


async def run(ctx, scenario: Scenario, rate: float, wait_for=(), flow: dict[str, list[str]] | None = None,
              flow_grace: float = 0.0) -> int:
    """Publish the scenario's run; ``rate`` is sim time per real time (0: as fast as possible).
    ``wait_for``: nodes whose liveliness to wait for before starting. ``flow``: consumers and the
    keys they acknowledge; the sim stays a window ahead of each and sends its end markers only
    once they have taken everything."""
    keys, pubs, stop = ctx.keys, ctx.pubs, ctx.stop
    logic = SimLogic(scenario, keys)
    ctx.ready()
    await ctx.wait_for_nodes(wait_for)
    await pubs.wait_matching(pubs.declare({keys.truth_landmarks: "LandmarkLayout", keys.truth_pose: "Pose2D",
                                           keys.odom: "Odometry", keys.eos("sim"): "EndOfStream"}))
    fc = FlowControl(ctx.session, keys, flow or {}, grace=flow_grace)
    sent: dict[str, tuple[int, int]] = {}  # key -> (seq, stamp) of the last message published

    async def publish(key, msg) -> bool:
        if not await fc.before_put(key, stop):
            return False
        pubs.put(key, msg)
        sent[key] = (msg.seq, msg.stamp_ns)
        return True

    try:
        for key, msg in logic.start():
            await publish(key, msg)
        t0 = time.monotonic()
        dt = logic.dt_ns / 1e9
        while not logic.done and not stop.is_set():
            for key, msg in logic.tick():
                if not await publish(key, msg):
                    break
            if rate > 0:
                delay = t0 + logic.k * dt / rate - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
            elif logic.k % 50 == 0:
                await asyncio.sleep(0)
        if not logic.done:
            log.info("stopped at tick %d of %d", logic.k, logic.ticks)
        await fc.drained(stop)
    finally:
        fc.close()
    for key, msg in logic.end(sent):
        pubs.put(key, msg)
    return 0
