"""The estimator: EKF-SLAM (or FastSLAM 2.0) from slamcore behind a reorder buffer, and its Zenoh node.

:class:`EstimatorLogic` is pure (no Zenoh, no clock): it takes raw input payloads and the current
time, and returns the encoded output messages. The live node, ``zslam replay --in-process`` and
the tests all drive this same class, so their outputs are the same bytes.
"""

import asyncio
import contextlib
import json
import logging
import os
import pathlib
import pickle
import shutil
import threading
import time

import msgspec
import numpy as np

from nodes.reorder import INPUT_STREAMS, ReorderBuffer, StreamSequencer, format_runs, run_length
from nodes.support import DropCounter, decode_or_drop
from schemas import (
    EndOfStream,
    FilterStats,
    Header,
    InputSeq,
    Keys,
    LandmarkEstimate,
    MapEstimate,
    Odometry,
    ParticleFilterStats,
    PoseEstimate,
    RangeBearingScan,
    StateSnapshot,
    decode,
    encode,
)
from schemas.errors import SchemaError, ZslamError
from schemas.scenario import Estimator as EstimatorConfig
from schemas.scenario import estimator_method
from slamcore import EkfSlam, FilterConfig, Observation, UpdateResult
from slamcore.causal import CausalSolve
from slamcore.fastslam import FastSlam2, ParticleConfig, UnknownAssociation
from slamcore.mapping import ManagedMap, MapPolicy
from slamcore.relocalise import MapUpkeep

log = logging.getLogger("zslam.estimator")

GAP_LIMIT = 4096  # messages held behind a missing seq before it is given up as lost


def filter_config(cfg: EstimatorConfig) -> FilterConfig:
    return FilterConfig(
        v_std=cfg.v_std,
        omega_std=cfg.omega_std,
        pose_noise_std=cfg.pose_noise_std,
        range_std=cfg.range_std,
        bearing_std=cfg.bearing_std,
        gate_prob=cfg.gate_prob,
        joseph=cfg.joseph,
        initial_pose_std=cfg.initial_pose_std,
        first_estimate_jacobians=estimator_method(cfg) in ("fej", "oc"),
        observability_constrained=estimator_method(cfg) == "oc",
        constrain_when_first_estimate_off=cfg.constrain_when_first_estimate_off,
        turn_bias_std=cfg.turn_bias_std,
        turn_bias_walk=cfg.turn_bias_walk,
        invariant=estimator_method(cfg) == "riekf",
        odometry_noise_windows=tuple(tuple(w) for w in cfg.odometry_noise_windows),
        max_spread_to_range=cfg.max_spread_to_range or None,
    )


def map_management(cfg: EstimatorConfig) -> dict:
    """The settings of unknown-id association and map management that the EKF's MapPolicy and
    FastSLAM's UnknownAssociation share, from a config."""
    return dict(min_range=cfg.min_range, max_range=cfg.max_range, fov=cfg.fov,
                gate_prob=cfg.gate_prob if cfg.gate_prob is not None else 0.999,
                new_landmark_gate_prob=cfg.new_landmark_gate_prob, promote_after=cfg.promote_after,
                delete_after=cfg.delete_after, max_landmarks=cfg.limits.max_landmarks)


def particle_filter(cfg: EstimatorConfig, initial_pose) -> FastSlam2:
    """The FastSLAM 2.0 filter a config describes (``method = "fastslam2"``)."""
    unknown = None if cfg.association == "known" else UnknownAssociation(**map_management(cfg))
    return FastSlam2(filter_config(cfg), ParticleConfig(cfg.particles, cfg.seed, cfg.resample_threshold),
                     initial_pose, unknown)


class EstimatorLogic:
    """Inputs in, encoded estimates out; deterministic in the ordered input events."""

    def __init__(self, cfg: EstimatorConfig, keys: Keys, initial_pose=(0.0, 0.0, 0.0),
                 logger: logging.Logger = log, sink=None, prepare_ahead: bool = True):
        """``sink(key, data)``, if given, receives each output the moment it is encoded (the live
        node publishes from it, so a pose goes out before the stats and map of the same input
        are even built); the methods still return every output in order."""
        self.cfg = cfg
        self.sink = sink
        self.keys = keys
        self.log = logger
        self.method = estimator_method(cfg)
        self.particles = particle_filter(cfg, initial_pose) if self.method == "fastslam2" else None
        if self.particles is not None:
            for setting, is_set, why in (
                    ("turn_bias_std", cfg.turn_bias_std is not None, "its particles have no turn-rate bias state"),
                    ("odometry_noise_windows", bool(cfg.odometry_noise_windows),
                     "its particles take the messages' odometry sigmas"),
                    ("max_spread_to_range", cfg.max_spread_to_range > 0, "its particles fuse every sighting"),
                    ("reanchor_on_repair", cfg.reanchor_on_repair, "its particles are not re-anchored")):
                if is_set:
                    self.log.info("estimator.%s is not used by fastslam2: %s", setting, why)
        self.ekf = None if self.particles is not None else EkfSlam(filter_config(cfg), initial_pose)
        self.managed = None if cfg.association == "known" or self.ekf is None else ManagedMap(self.ekf, MapPolicy(
            association=cfg.association, provisional_lifetime=cfg.provisional_lifetime, **map_management(cfg)))
        self.upkeep = (MapUpkeep(cfg.remap_after_rejections, cfg.relocalise_window if self.ekf is not None else 0,
                                 filter_config(cfg))
                       if cfg.association == "known" and cfg.remap_after_rejections > 0 else None)
        self._odometry_sink = self.upkeep.odometry_sink if self.upkeep is not None else None
        self.remapped = self.relocalised = self.reanchored = 0
        # known association, ekf/fej/oc/riekf: after a scan that re-mapped or relocalised, the
        # filter takes the causal batch solve over everything so far (slamcore.causal)
        self.causal = (CausalSolve(initial_pose, cfg.initial_pose_std, cfg.pose_noise_std, cfg.gate_prob)
                       if cfg.reanchor_on_repair and self.upkeep is not None and self.ekf is not None else None)
        if cfg.reanchor_on_repair and self.ekf is not None and self.causal is None:
            self.log.info("estimator.reanchor_on_repair is not used: it needs known association and map upkeep "
                          "(remap_after_rejections > 0)")
        self.buffer = ReorderBuffer(INPUT_STREAMS)
        self.sequencers = {s: StreamSequencer() for s in INPUT_STREAMS}
        self.consumed = {s: 0 for s in INPUT_STREAMS}
        self.dropped = {s: 0 for s in INPUT_STREAMS}
        self.ever_stalled: set[str] = set()
        self.gap_limit = GAP_LIMIT
        self.drops = DropCounter(logger)
        self.input_seq = {"odom": -1, "scan": -1}
        self._seq: dict[str, int] = {}
        self._last: dict[str, tuple[int, int]] = {}  # output key -> (seq, stamp) of last message
        self.stamp_ns = 0
        self.late = 0
        self.processed = 0
        self._map_period_ns = int(round(cfg.map_period * 1e9))
        self._next_map_ns: int | None = None
        self.finished = False
        self._stream_of = {keys.odom: "odom", keys.scan: "scan"}
        self.prepare_ahead = prepare_ahead and self.ekf is not None
        self._prepared = None  # (event, processed count, PreparedPredict, encoded pose)
        self.prepared_used = self.prepared_discarded = 0
        self._landmark_count = 0  # published landmarks: only a scan changes the map
        self.inputs_seen = 0  # payloads offered on the input keys, dropped ones included

    @property
    def filter(self):
        """The filter in use: both kinds take predict and update alike and have pose, pose_cov
        and landmark_ids."""
        return self.ekf if self.ekf is not None else self.particles

    # -- inputs -------------------------------------------------------------------------------
    def on_input(self, key: str, data: bytes) -> list[tuple[str, bytes]]:
        """Handle one raw payload on the odom or scan key; returns the outputs it released.

        What is accepted depends only on the stream's messages in seq order (never on arrival
        order or time), so a live run and a replay of its log accept and refuse the same inputs."""
        stream = self._stream_of.get(key)
        self.inputs_seen += 1
        if stream is None:
            self.drops.drop(key, "not an input key")
            return []
        if self.finished:
            self.drops.drop(key, "after end of stream")
            return []
        # only a valid message takes its seq: junk with a plausible header never displaces the
        # real message of that seq, whichever of the two arrives first; a refused one's seq is
        # passed as dropped once the valid message next after it in seq order is in
        # (StreamSequencer.refuse)
        sequencer = self.sequencers[stream]
        if len(data) > self.cfg.limits.max_message_bytes:  # decoding it would cost its size many times over
            self.drops.drop(key, "message too large", f"{len(data)} bytes > limits.max_message_bytes")
            msg = None  # its header alone is read: one pass over the bytes, no objects built
        else:
            msg = decode_or_drop(Odometry if stream == "odom" else RangeBearingScan, key, data, self.drops)
        if msg is None:
            seq = _header_seq(data)
            if seq is None:
                return []
            sequencer.refuse(seq)
        elif cause := implausible(msg, self.cfg.limits):
            self.drops.drop(key, "implausible input", f"seq {msg.seq}: {cause}")
            sequencer.refuse(msg.seq)
        elif cause := sequencer.offer(msg.seq, msg):
            self.drops.drop(key, cause, f"seq {msg.seq} stamp {msg.stamp_ns}")
            return []
        taken = sequencer.take()
        if len(sequencer) > self.gap_limit:  # a hole that holds up too much: it will not be filled
            held_from = sequencer.next_seq
            taken += sequencer.give_up_gaps(sequencer.lowest_held() - 1)
            self.log.warning("%s: seqs from %d never arrived while %d later ones waited: going on without them",
                             stream, held_from, self.gap_limit)
            taken += sequencer.take()
        out = self._accept(stream, taken)
        if sequencer.complete:
            out += self.end_stream(stream)
        self._prepare_head()
        return out

    def _accept(self, stream: str, taken) -> list[tuple[str, bytes]]:
        """The stream's next messages (in seq order) into the merge buffer; releases what is ready."""
        key = self.keys.odom if stream == "odom" else self.keys.scan
        out = []
        lead_ns = self.cfg.limits.max_stamp_lead * 1e9
        for _, msg in taken:
            last = self.buffer.watermark[stream]
            if last is not None and msg.stamp_ns - last > lead_ns:  # in seq order: the same live and in replay
                self.dropped[stream] += 1
                self.drops.drop(key, "stamp too far ahead of its stream",
                                f"seq {msg.seq} stamp {msg.stamp_ns} after {last}")
                continue
            cause, late = self.buffer.push(stream, msg.stamp_ns, msg.seq, msg)
            if cause:
                self.dropped[stream] += 1
                self.drops.drop(key, cause, f"seq {msg.seq} stamp {msg.stamp_ns}")
            elif late is not None:
                self.late += 1
                self.log.warning("late %s seq %d (stream was stalled): consumed out of order", stream, msg.seq)
                out += self._process(late)
        for ev in self.buffer.pop_ready():
            out += self._process(ev)
        return out

    def _prepare_head(self) -> None:
        """Compute ahead the odometry step that waits at the head of the buffer (usually for the
        scan of the same stamp), so that the scan's estimate goes out sooner once it arrives.
        Used only if nothing was processed in between, so the outputs are the same bytes."""
        head = self.buffer.peek()
        if not self.prepare_ahead or head is None or head.stream != "odom":
            return
        if self._prepared is not None and self._prepared[0] is head:
            return
        msg = head.item
        try:
            step = self.ekf.prepare_predict(msg.v, msg.omega, msg.dt, msg.v_std, msg.omega_std)
        except np.linalg.LinAlgError:
            return  # its turn will count it as not applied
        pose = self._pose_message(msg.stamp_ns, step.pose, step.pose_cov, msg.seq)
        self._prepared = (head, self.processed, step, encode(pose))

    def on_eos(self, key: str, data: bytes) -> list[tuple[str, bytes]]:
        """Handle an EndOfStream of a source: its stream ends once every seq up to ``last_seq``
        is in; the estimator finishes once every input stream ended."""
        msg = decode_or_drop(EndOfStream, key, data, self.drops)
        if msg is None or msg.stream not in INPUT_STREAMS or self.finished:
            return []
        sequencer = self.sequencers[msg.stream]
        if sequencer.last_seq is not None:
            return []  # a repeated marker: the first one counts
        stream_key = self.keys.odom if msg.stream == "odom" else self.keys.scan
        for seq, _ in sequencer.set_end(msg.last_seq):
            self.drops.drop(stream_key, "seq after the stream's end marker", f"seq {seq}")
        if sequencer.complete:
            return self.end_stream(msg.stream)
        return []  # the marker overtook the stream's last messages: end once they are in

    def end_stream(self, stream: str, last_seq: int | None = None) -> list[tuple[str, bytes]]:
        """End ``stream`` now: nothing more will come. Seqs up to ``last_seq`` (or the end
        marker's) that never arrived are declared missing, loudly."""
        if stream not in INPUT_STREAMS or self.finished or self.buffer.ended[stream]:
            return []
        sequencer = self.sequencers[stream]
        if last_seq is not None and sequencer.last_seq is None:
            sequencer.set_end(last_seq)
        before = len(sequencer.missing_runs)
        taken = sequencer.give_up_gaps()
        lost = sequencer.missing_runs[before:]
        if lost:
            self.log.warning("%s: %d seq(s) never arrived: %s", stream, run_length(lost), format_runs(lost))
        out = self._accept(stream, taken)
        self.buffer.end(stream)
        out += [o for ev in self.buffer.pop_ready() for o in self._process(ev)]
        if self.buffer.all_ended():
            out += self.finish()
        return out

    def poll(self, silent_for: dict[str, float]) -> list[tuple[str, bytes]]:
        """Dead-producer detection in a live run. ``silent_for``: per input stream, how long
        (seconds) it has had nothing waiting to be read while this estimator was able to read it.
        A stream whose end marker came but whose last seqs stay silent past ``stall_timeout`` ends
        with them missing; a stream that blocks the buffer that long is declared stalled."""
        out = []
        timeout = self.cfg.stall_timeout
        for stream in INPUT_STREAMS:
            sequencer = self.sequencers[stream]
            if (sequencer.last_seq is not None and not self.buffer.ended[stream]
                    and silent_for.get(stream, 0.0) > timeout):
                out += self.end_stream(stream)
        for s in self.buffer.head_blockers():
            if silent_for.get(s, 0.0) > timeout:
                self.buffer.stall(s)
                self.ever_stalled.add(s)
                self.log.warning("input stream %s silent for %.1f s while the other waits: going on without it "
                                 "(the run is no longer reproducible)", s, timeout)
                out += [o for ev in self.buffer.pop_ready() for o in self._process(ev)]
        return out

    def finish(self) -> list[tuple[str, bytes]]:
        """Release everything buffered, publish the final map and the end-of-stream markers."""
        if self.finished:
            return []
        out = [o for ev in self.buffer.pop_ready(flush=True) for o in self._process(ev)]
        out.append(self._emit(self.keys.estimate_map, self._map_message()))
        eos_key = self.keys.eos("estimator")
        for key in (self.keys.estimate_pose, self.keys.estimate_map, self.keys.estimate_stats):
            last_seq, last_stamp = self._last.get(key, (-1, -1))
            stream = self.keys.suffix(key)
            out.append(self._emit(eos_key, EndOfStream(stamp_ns=self.stamp_ns, seq=self._seq.get(eos_key, 0),
                                                        stream=stream, last_seq=last_seq,
                                                        last_stamp_ns=last_stamp)))
        self.finished = True
        return out

    def accounting(self) -> dict:
        """Per input stream: its end marker's last seq, how many seqs were consumed by the filter,
        dropped with a cause, declared missing (the first few named), and held unreleased."""
        out = {}
        for s, sq in self.sequencers.items():
            out[s] = {"last_seq": sq.last_seq, "consumed": self.consumed[s],
                      "dropped": self.dropped[s] + sq.refused_passed,
                      "missing": sq.missing_count, "missing_runs": [list(r) for r in sq.missing_runs[:20]],
                      "held": len(sq),
                      "ended": self.buffer.ended[s]}
        return out

    def problems(self) -> list[str]:
        """What makes this run incomplete or not reproducible, one phrase each (empty: complete)."""
        out = []
        for s, a in self.accounting().items():
            sq = self.sequencers[s]
            if a["missing"]:
                out.append(f"{s}: {a['missing']} input seq(s) never arrived: {format_runs(sq.missing_runs)}")
            if a["last_seq"] is None:
                out.append(f"{s}: no end-of-stream marker (stream cut short)")
            elif a["held"] or sq.next_seq <= a["last_seq"]:
                out.append(f"{s}: ended before seq {a['last_seq']} (at {sq.next_seq})")
        if self.ever_stalled:
            out.append(f"input stream(s) stalled: {', '.join(sorted(self.ever_stalled))} "
                       f"({self.late} consumed late, out of order)")
        return out

    # -- checkpoints ----------------------------------------------------------------------------
    def checkpoint(self) -> bytes:
        """The whole state, exactly: restored (:meth:`restore`) and fed the inputs it has not
        taken (:meth:`has_input`), it gives the outputs this one would have given, byte for byte.
        Pickled, so it is for the node's own checkpoint file only, never for bytes from the bus."""
        return pickle.dumps(self, protocol=pickle.HIGHEST_PROTOCOL)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "sink": None}

    @staticmethod
    def restore(data: bytes, sink=None) -> "EstimatorLogic":
        """The logic a :meth:`checkpoint` holds, publishing to ``sink``."""
        logic = pickle.loads(data)
        if not isinstance(logic, EstimatorLogic):
            raise ValueError("not an estimator checkpoint")
        logic.sink = sink
        return logic

    def has_input(self, stream: str, seq: int) -> bool:
        """Whether ``stream``'s seq was taken, given up or is held (offered again: a duplicate)."""
        return self.sequencers[stream].has(seq)

    def emitted(self, key: str) -> int:
        """How many messages went out on ``key`` (the next one's seq)."""
        return self._seq.get(key, 0)

    # -- processing ---------------------------------------------------------------------------
    def _emit(self, key: str, msg, data: bytes | None = None) -> tuple[str, bytes]:
        """Publish ``msg`` (``data``: its encoding, if already made)."""
        self._seq[key] = self._seq.get(key, 0) + 1
        self._last[key] = (msg.seq, msg.stamp_ns)
        if data is None:
            data = encode(msg)
        if self.sink is not None:
            self.sink(key, data)
        return key, data

    def _next_seq(self, key: str) -> int:
        return self._seq.get(key, 0)

    def _process(self, ev) -> list[tuple[str, bytes]]:
        msg = ev.item
        prepared, self._prepared = self._prepared, None
        if prepared is not None and (prepared[0] is not ev or prepared[1] != self.processed):
            prepared = None
            self.prepared_discarded += 1
        self.stamp_ns = max(self.stamp_ns, msg.stamp_ns)
        self.processed += 1
        self.consumed[ev.stream] += 1
        out = []
        if ev.stream == "odom":
            self.input_seq["odom"] = msg.seq
            if prepared is not None:
                self.prepared_used += 1
                _, _, step, data = prepared
                self.ekf.apply_predict(step)
                self._record_odometry(msg)
                if self._odometry_sink is not None:
                    self._odometry_sink((msg.v, self.ekf.turn_rate(msg.omega), msg.dt, msg.v_std, msg.omega_std))
                pose = self._pose_message(msg.stamp_ns, step.pose, step.pose_cov)
            else:
                try:
                    # the turn rate the filter applies (before the predict: the bias it turns with)
                    omega = self.ekf.turn_rate(msg.omega) if self.ekf is not None else msg.omega
                    self.filter.predict(msg.v, msg.omega, msg.dt, msg.v_std, msg.omega_std)
                    self._record_odometry(msg)
                    if self._odometry_sink is not None:
                        self._odometry_sink((msg.v, omega, msg.dt, msg.v_std, msg.omega_std))
                except np.linalg.LinAlgError as err:
                    self.drops.drop(self.keys.odom, "not applied: the prediction is not finite",
                                    f"seq {msg.seq} stamp {msg.stamp_ns}: {err}")
                pose, data = self._pose_message(msg.stamp_ns), None
            out.append(self._emit(self.keys.estimate_pose, pose, data))
        else:
            res, assoc, ignored = self._update(msg)
            self._landmark_count = len(self._published_ids())
            self.input_seq["scan"] = msg.seq
            # the pose goes out first: it is what latency-sensitive subscribers wait for
            out.append(self._emit(self.keys.estimate_pose, self._pose_message(msg.stamp_ns)))
            key = self.keys.estimate_stats
            fields = dict(stamp_ns=msg.stamp_ns, seq=self._next_seq(key), nis=res.nis, dof=res.dof,
                          accepted=len(res.accepted), rejected=len(res.rejected),
                          new_landmarks=len(res.new_landmarks), late=self.late,
                          stalled=self.buffer.stalled_streams(), ignored=ignored, associations=assoc)
            pf = self.particles
            stats = (FilterStats(**fields) if pf is None else
                     ParticleFilterStats(**fields, particles=pf.particles, ess=pf.last_ess, resampled=pf.resampled,
                                         resamples=pf.resamples))
            out.append(self._emit(key, stats))
        if self._next_map_ns is None:
            self._next_map_ns = msg.stamp_ns
        if msg.stamp_ns >= self._next_map_ns:
            out.append(self._emit(self.keys.estimate_map, self._map_message()))
            self._next_map_ns = msg.stamp_ns + self._map_period_ns
        return out

    def _update(self, msg):
        """The scan update, or, if the filter has become numerically unusable (a covariance that
        is no longer positive definite), a counted and logged drop of the scan's sightings."""
        try:
            return self._fuse(msg)
        except np.linalg.LinAlgError as err:
            self.drops.drop(self.keys.scan, "not fused: the filter's covariance is not positive definite",
                            f"seq {msg.seq} stamp {msg.stamp_ns}: {err}")
            ids = [o.landmark_id for o in msg.observations]
            return UpdateResult(np.zeros(0), np.zeros((0, 0)), 0.0, 0, rejected=ids), [None] * len(ids), 0

    def _fuse(self, msg):
        """Fuse a scan: ids from the message (known) or from association (nn, jcbb)."""
        cfg = self.cfg
        if cfg.association != "known":
            r_std = msg.range_std if msg.range_std is not None else cfg.range_std
            b_std = msg.bearing_std if msg.bearing_std is not None else cfg.bearing_std
            z = [(o.range, o.bearing) for o in msg.observations]
            owner = self.particles if self.particles is not None else self.managed
            before = owner.refused
            out = (self.particles.update_unknown(z, r_std, b_std) if self.particles is not None
                   else self.managed.update(z, r_std, b_std))
            for _ in range(owner.refused - before):
                self.drops.drop(self.keys.scan, "landmark limit reached",
                                f"seq {msg.seq}: no new landmark (limits.max_landmarks = {cfg.limits.max_landmarks})")
            return out
        obs, assoc = [], []
        room = cfg.limits.max_landmarks - len(self.filter.landmark_ids)
        fresh: set[int] = set()
        for o in msg.observations:
            assoc.append(o.landmark_id)
            if o.landmark_id is None:
                self.drops.drop(self.keys.scan, "observation without landmark id (association: known)")
                continue
            if not self.filter.has_landmark(o.landmark_id) and o.landmark_id not in fresh:
                if len(fresh) >= room:
                    assoc[-1] = None
                    self.drops.drop(self.keys.scan, "landmark limit reached",
                                    f"seq {msg.seq}: landmark {o.landmark_id} not mapped "
                                    f"(limits.max_landmarks = {cfg.limits.max_landmarks})")
                    continue
                fresh.add(o.landmark_id)
            obs.append(Observation(o.range, o.bearing, o.landmark_id, o.range_std, o.bearing_std))
        res = self.filter.update(obs, msg.range_std, msg.bearing_std)
        if self.upkeep is not None:
            r_std = cfg.range_std if msg.range_std is None else msg.range_std
            b_std = cfg.bearing_std if msg.bearing_std is None else msg.bearing_std
            variances = (r_std * r_std, b_std * b_std)
            repairs = self.remapped + self.relocalised
            self._keep_map(msg, obs, res, *variances)
            if self.causal is not None:
                self._reanchor(msg, obs, res, *variances, self.remapped + self.relocalised > repairs)
        rejected = set(res.rejected)
        return res, [None if a in rejected else a for a in assoc], 0

    def _keep_map(self, msg, obs, res, r_var: float, b_var: float) -> None:
        """Known association: re-map landmarks rejected scan after scan, or relocalise a lost robot."""
        done = self.upkeep.after_scan(self.filter, obs, res, r_var, b_var)
        after = self.upkeep.streaks.after
        for lid in done.remapped:
            self.remapped += 1
            self.log.info("landmark %d: sightings rejected %d scans in a row, re-mapped from its next one "
                          "(scan seq %d)", lid, after, msg.seq)
        if done.fix is not None:
            self.relocalised += 1
            x, y, th = done.fix.pose.tolist()
            self.log.info("robot lost (its pose disagreed with every landmark of its last scans): relocalised at "
                          "(%.3f, %.3f, %.3f) from %d landmarks, chi2 %.1f on %d dof (scan seq %d)",
                          x, y, th, done.fix.landmarks, done.fix.chi2, done.fix.dof, msg.seq)
            for lid in done.carried:
                self.log.info("landmark %d: mapped from the lost pose, moved with the robot (scan seq %d)",
                              lid, msg.seq)
        if done.waiting:
            self.log.debug("landmarks %s rejected %d scans in a row while the robot looks lost: kept (scan seq %d)",
                           done.waiting, after, msg.seq)

    def _record_odometry(self, msg) -> None:
        if self.causal is not None:
            cfg = self.cfg
            self.causal.odometry(msg.v, msg.omega, msg.dt, cfg.v_std if msg.v_std is None else msg.v_std,
                                 cfg.omega_std if msg.omega_std is None else msg.omega_std, self.ekf.pose)

    def _reanchor(self, msg, obs, res, r_var: float, b_var: float, repaired: bool) -> None:
        """Record the scan for the causal solve; after a repair, re-anchor the filter on it."""
        self.causal.scan(obs, r_var, b_var, res.accepted + res.new_landmarks)
        if not repaired:
            return
        try:
            solved = self.causal.solve_into(self.ekf)
        except (np.linalg.LinAlgError, ValueError) as err:
            self.log.warning("causal solve failed, the filter goes on without it (scan seq %d): %s", msg.seq, err)
            return
        if solved is not None:
            self.reanchored += 1
            self.log.info("re-anchored on the causal solve of %d poses and %d landmarks (%d iterations; scan seq %d)",
                          len(solved.poses), len(solved.landmark_ids), solved.iterations, msg.seq)

    def _published_ids(self) -> list[int]:
        return self.managed.landmark_ids if self.managed is not None else self.filter.landmark_ids

    def _pose_message(self, stamp_ns: int, pose=None, pose_cov=None, odom_seq: int | None = None) -> PoseEstimate:
        """The estimate now, or with the given pose, covariance and odometry seq."""
        x, y, th = (self.filter.pose if pose is None else pose).tolist()
        cov = self.filter.pose_cov if pose_cov is None else pose_cov
        return PoseEstimate(
            stamp_ns=stamp_ns, seq=self._next_seq(self.keys.estimate_pose), x=x, y=y, theta=th,
            covariance=cov.ravel().tolist(), landmark_count=self._landmark_count,
            input_seq=InputSeq(odom=self.input_seq["odom"] if odom_seq is None else odom_seq,
                               scan=self.input_seq["scan"]))

    def _map_message(self) -> MapEstimate:
        if self.particles is not None:  # its map rule: slamcore.fastslam.FastSlam2.landmarks
            ids, means, covs = self.particles.landmarks()
            pts, covs = means.tolist(), covs[:, [0, 0, 1], [0, 1, 1]].tolist()
        else:
            ids, pts, covs = self.ekf.landmark_ids, self.ekf.landmark_means.tolist(), \
                self.ekf.map_covariances().tolist()
        published = set(self._published_ids())
        lms = [LandmarkEstimate(id=lid, x=p[0], y=p[1], covariance=c)
               for lid, p, c in zip(ids, pts, covs) if lid in published]
        return MapEstimate(stamp_ns=self.stamp_ns, seq=self._next_seq(self.keys.estimate_map), landmarks=lms)

    def snapshot(self) -> StateSnapshot:
        """The full mean and covariance now (the answer to an ``estimate/state`` query)."""
        key = self.keys.estimate_state
        self._seq[key] = self._seq.get(key, 0) + 1
        if self.particles is not None:
            mean, cov, ids = self.particles.state()
        else:
            (mean, cov), ids = self.ekf.slam_state(), self.ekf.landmark_ids
        return StateSnapshot(stamp_ns=self.stamp_ns, seq=self._seq[key] - 1,
                             mean=mean.tolist(), covariance=cov.ravel().tolist(), landmark_ids=ids)


def _header_seq(data: bytes) -> int | None:
    """The seq of a message that failed to decode, if its header is readable."""
    try:
        return decode(Header, data).seq
    except SchemaError:
        return None


def implausible(msg, limits) -> str | None:
    """Why an odometry or scan message is physically impossible under ``limits`` (None: it is
    not). Decided by the message alone, so live and replay refuse the same ones."""
    if isinstance(msg, Odometry):
        if abs(msg.v) > limits.max_speed or (msg.v_std or 0.0) > limits.max_speed:
            return f"speed {msg.v} (std {msg.v_std}) beyond limits.max_speed {limits.max_speed}"
        if abs(msg.omega) > limits.max_turn_rate or (msg.omega_std or 0.0) > limits.max_turn_rate:
            return f"turn rate {msg.omega} (std {msg.omega_std}) beyond limits.max_turn_rate {limits.max_turn_rate}"
        if msg.dt > limits.max_dt:
            return f"dt {msg.dt} beyond limits.max_dt {limits.max_dt}"
        return _below_floor(("v_std", msg.v_std), ("omega_std", msg.omega_std), floor=limits.min_std)
    if len(msg.observations) > limits.max_observations:
        return f"{len(msg.observations)} observations beyond limits.max_observations {limits.max_observations}"
    lo, hi = limits.landmark_ids
    max_range, max_bearing = limits.max_range, limits.max_bearing
    cause = _sensor_sigma_cause(msg.range_std, msg.bearing_std, limits)
    if cause:
        return cause
    for o in msg.observations:  # one pass: the first cause in the message's order
        if o.range_std is not None or o.bearing_std is not None:
            cause = _sensor_sigma_cause(o.range_std, o.bearing_std, limits)
            if cause:
                return cause
        if o.range > max_range:
            return f"range {o.range} beyond limits.max_range {max_range}"
        if abs(o.bearing) > max_bearing:
            return f"bearing {o.bearing} beyond limits.max_bearing {max_bearing}"
        if o.landmark_id is not None and not lo <= o.landmark_id <= hi:
            return f"landmark id {o.landmark_id} outside limits.landmark_ids [{lo}, {hi}]"
    return None


def _sensor_sigma_cause(range_std, bearing_std, limits) -> str | None:
    """Why a scan's or a sighting's declared sigmas are impossible (None: they are not)."""
    if range_std is not None and range_std > limits.max_range:
        return f"range_std {range_std} beyond limits.max_range {limits.max_range}"
    if bearing_std is not None and bearing_std > limits.max_bearing:
        return f"bearing_std {bearing_std} beyond limits.max_bearing {limits.max_bearing}"
    return _below_floor(("range_std", range_std), ("bearing_std", bearing_std), floor=limits.min_std)


def _below_floor(*declared, floor: float) -> str | None:
    """The first of the (name, sigma) pairs a message declares whose sigma is below ``floor``:
    its square would underflow the filters' arithmetic (a log of zero, a singular covariance)."""
    for name, value in declared:
        if value is not None and value < floor:
            return f"{name} {value} below limits.min_std {floor}"
    return None


POLL_PERIOD = 0.2  # seconds between the event loop's checks for dead producers


async def run(ctx, cfg: EstimatorConfig, initial_pose=(0.0, 0.0, 0.0), diag_period: float = 1.0,
              slow_ms: float = 0.0, resume: bool = False, checkpoints: "CheckpointStore | None" = None) -> int:
    """The estimator node: inputs from Zenoh into :class:`EstimatorLogic`, estimates back out.

    odom and scan arrive through Zenoh FIFO channels, each read by a thread of this node that
    runs the logic under a lock and publishes the estimate at once: a hop through the event loop
    would add about 0.3 ms to every scan's latency, and no Zenoh callback blocks or calls Zenoh.
    The event loop owns the rest (end-of-stream markers, stall polling, diagnostics,
    ``estimate/state`` queries, stopping), under the same lock. Each input taken is
    acknowledged on ``ack/estimator`` (flow control: sources stay a window ahead). ``slow_ms``
    (a test option) sleeps that long per input, to prove a slow estimator changes nothing.
    ``checkpoints``: where the logic's state is saved every so many inputs. With ``resume`` it
    takes over from an estimator that died: subscribed to the inputs, it restores the newest
    checkpoint whose estimates the recorder holds (or starts afresh), feeds the logic the inputs
    the recorder holds from there on (``recorder/inputs``) and acknowledges them, publishing only
    the estimates the recorder lacks; the logic is deterministic, so it arrives at the state the
    dead one had, and live inputs it has seen already are duplicates. Inputs sent before it
    subscribed that reach the recorder only after its answer show up as a hole in the seqs (or a
    stream that stays silent): those it asks the recorder for again.
    """
    import zenoh

    from nodes.runtime import TIMEOUT, Acker

    keys = ctx.keys
    eos_key = keys.eos("estimator")
    step_us: list[float] = []
    final_diag_sent = False
    query_counts = {"answered": 0, "refused_queue_full": 0, "refused_rate": 0}  # of estimate/state
    lock = threading.Lock()
    failure: list[BaseException] = []

    recorded_through: dict[str, int] = {}  # resume: the last seq the recorder holds per estimate key

    def publish(key: str, data: bytes) -> None:
        nonlocal final_diag_sent
        if recorded_through and key in recorded_through:
            if decode(Header, data).seq <= recorded_through[key]:
                return  # the recorder has it from the estimator before this one
        if key == eos_key and not final_diag_sent:  # diagnostics go out before the end markers
            ctx.pubs.put_bytes(keys.diag("estimator"), _diag(logic, step_us, final=True, queries=query_counts))
            final_diag_sent = True
        (pose_pubs if key == keys.estimate_pose else ctx.pubs).put_bytes(key, data)

    logic = EstimatorLogic(cfg, keys, initial_pose, sink=publish)
    if slow_ms:
        log.warning("slowed down by %.1f ms per input (test option)", slow_ms)
    acker = Acker(ctx.session, keys, "estimator")
    # per input stream: since when its reader has found nothing to read (None while it has work)
    idle_since: dict[str, float | None] = {s: None for s in INPUT_STREAMS}

    def read_inputs(sub, key: str) -> None:
        """One input stream, on its own thread, until the subscriber is undeclared."""
        stream = keys.suffix(key)
        handler = sub.handler
        try:
            while True:
                try:
                    sample = handler.try_recv()
                    if sample is None:
                        acker.idle()  # the sources learn that everything sent so far was taken
                        idle_since[stream] = time.monotonic()
                        sample = handler.recv()  # blocks in Zenoh with the GIL released
                        idle_since[stream] = None
                except zenoh.ZError:  # the subscriber was undeclared: the node is stopping
                    return
                data = sample.payload.to_bytes()
                with lock:
                    if failure:
                        return
                    t0 = time.perf_counter()
                    logic.on_input(key, data)  # after the end it counts the input as dropped
                    if slow_ms:
                        time.sleep(slow_ms / 1e3)
                    step_us.append((time.perf_counter() - t0) * 1e6)
                    if logic.finished:
                        ctx.inbox.notify()
                    state = checkpoints.take(logic) if checkpoints else None
                acker.received(key)
                if state is not None:
                    checkpoints.save(*state)
        except Exception as exc:  # a bug, not bad input (that is counted): stop the node with it
            failure.append(exc)
            ctx.inbox.notify()

    last_poll = time.monotonic()

    def silences(now: float) -> dict[str, float]:
        """How long each input stream has been silent while this node was awake to see it: a poll
        that comes late (the node was paused, loaded, or busy under the lock) restarts the count,
        so the estimator's own lost time is never blamed on its inputs."""
        nonlocal last_poll
        late = now - last_poll > 3 * POLL_PERIOD
        last_poll = now
        out = {}
        for s, since in idle_since.items():
            if since is None:
                out[s] = 0.0
            else:
                if late:
                    idle_since[s] = since = now
                out[s] = now - since
        return out

    limits = cfg.limits
    queries: asyncio.Queue = asyncio.Queue()
    loop = asyncio.get_running_loop()

    def refuse(query, why: str) -> None:
        query_counts[why] += 1
        if query_counts[why] in (1, 10, 100, 1000) or query_counts[why] % 10000 == 0:
            log.warning("estimate/state query refused (%s), %d so far", why.replace("_", " "), query_counts[why])
        with contextlib.suppress(Exception):
            query.reply_err(why.encode())
        query.drop()

    def enqueue(query) -> None:
        if queries.qsize() >= limits.max_pending_queries:
            refuse(query, "refused_queue_full")
        else:
            queries.put_nowait(query)

    def on_query(query) -> None:
        try:
            loop.call_soon_threadsafe(enqueue, query)
        except RuntimeError:  # loop closed during shutdown
            query.drop()

    async def answer_queries() -> None:
        spacing = 1.0 / limits.max_queries_per_s
        next_ok = 0.0
        while True:
            query = await queries.get()
            now = time.monotonic()
            if now < next_ok:
                refuse(query, "refused_rate")
                continue
            next_ok = max(next_ok, now - 1.0) + spacing  # a bucket one second deep
            try:
                with lock:
                    data = encode(logic.snapshot())
                query.reply(keys.estimate_state, data,
                            encoding=zenoh.Encoding.APPLICATION_JSON.with_schema("StateSnapshot"))
                query_counts["answered"] += 1
            finally:
                query.drop()

    # the pose, small and what latency-sensitive subscribers wait for, may take a low-latency link
    pose_pubs = await asyncio.to_thread(ctx.small_message_publishers)
    pose_pubs.get(keys.estimate_pose, "PoseEstimate")
    others = ctx.pubs.declare({keys.estimate_map: "MapEstimate", keys.estimate_stats: "FilterStats",
                               eos_key: "EndOfStream", keys.diag("estimator"): None})
    inputs = [(ctx.session.declare_subscriber(k, zenoh.handlers.FifoChannel(limits.input_queue)), k)
              for k in (keys.odom, keys.scan)]
    readers = [threading.Thread(target=read_inputs, args=(sub, k), name=f"estimator {keys.suffix(k)}", daemon=True)
               for sub, k in inputs]
    ctx.subscribe(keys.ns + "/eos/*")
    if resume:
        logic = await asyncio.to_thread(_resume, ctx.session, keys, logic, checkpoints, acker, lock,
                                        recorded_through)
    for t in readers:
        t.start()
    queryable = ctx.session.declare_queryable(keys.estimate_state, on_query)
    await pose_pubs.wait_matching([keys.estimate_pose], timeout=5.0, required=False)
    await ctx.pubs.wait_matching(others, timeout=5.0, required=False)
    ctx.ready()
    answering = asyncio.ensure_future(answer_queries())
    next_diag = time.monotonic() + diag_period
    # resume: a request for inputs the recorder got late; one that brought nothing doubles the
    # wait before the next (a paced run's quiet stretches do not keep the recorder reading)
    refill, next_refill, refill_wait = None, 0.0, REFILL_AFTER
    try:
        while True:
            item = await ctx.inbox.next(timeout=POLL_PERIOD)
            if item is None:  # stopped
                break
            with lock:
                if logic.finished or failure:
                    break
                if item is not TIMEOUT:
                    logic.on_eos(*item)
                    if logic.finished:
                        break
                now = time.monotonic()
                silent = silences(now)
                logic.poll(silent)
                if resume and refill is None and now >= next_refill and _lacking(logic, silent):
                    refill = asyncio.ensure_future(asyncio.to_thread(_refill, ctx.session, keys, logic, acker, lock))
                if refill is not None and refill.done():
                    if refill.exception() is not None:
                        log.warning("asking the recorder for inputs again failed: %s", refill.exception())
                    fed = refill.exception() is None and refill.result() > 0
                    refill_wait = REFILL_AFTER if fed else min(2 * refill_wait, 30.0)
                    refill, next_refill = None, time.monotonic() + refill_wait
                if now >= next_diag:
                    next_diag = now + diag_period
                    ctx.pubs.put_bytes(keys.diag("estimator"), _diag(logic, step_us, queries=query_counts))
                    step_us.clear()
        # no more inputs: undeclaring ends the readers (it waits for one in progress: not on the loop)
        for sub, _ in inputs:
            await asyncio.to_thread(sub.undeclare)
        for t in readers:
            await asyncio.to_thread(t.join)
        if failure:
            raise failure[0]
        with lock:
            logic.finish()  # stopped early: release what arrived, then the end markers
        if logic.drops.total:
            log.info("dropped inputs: %s", dict(logic.drops.counts))
        for problem in logic.problems():
            log.warning("incomplete: %s", problem)
        return 0
    finally:
        answering.cancel()
        if refill is not None:
            await asyncio.wait([refill])
        queryable.undeclare()
        acker.undeclare()


REFILL_AFTER = 1.0  # seconds a resumed estimator's input stream may sit silent before it asks again


class CheckpointStore:
    """The estimator's own checkpoints (:meth:`EstimatorLogic.checkpoint`) in a private
    directory: one every ``every`` inputs, the newest ``keep`` kept, each written whole (a
    temporary file renamed). Only this node's own files are ever read back."""

    def __init__(self, directory, every: int = 1000, keep: int = 3):
        if every < 1:
            raise ZslamError("the checkpoint period must be at least 1 input")
        self.dir = pathlib.Path(directory)
        try:
            self.dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            raise ZslamError(f"cannot create the checkpoint directory {self.dir}: {exc.strerror}") from None
        self.every, self.keep = every, keep
        self._lock = threading.Lock()
        self.failed = False  # a checkpoint could not be taken or written: the run goes on without them

    def take(self, logic: EstimatorLogic) -> tuple[int, bytes] | None:
        """(inputs seen, state) if a checkpoint is due (called under the logic's lock)."""
        if self.failed or logic.inputs_seen % self.every:
            return None
        try:
            return logic.inputs_seen, logic.checkpoint()
        except Exception as exc:  # a checkpoint is an aid, never the end of the run
            self._fail(f"cannot take a checkpoint: {exc}")
            return None

    def save(self, inputs_seen: int, state: bytes) -> None:
        path = self.dir / f"estimator-{inputs_seen:012d}.ckpt"
        with self._lock:
            try:
                tmp = path.with_suffix(".tmp")
                tmp.write_bytes(state)
                os.replace(tmp, path)
                for old in self.newest_first()[self.keep:]:
                    old.unlink(missing_ok=True)
            except OSError as exc:
                self._fail(f"cannot write checkpoint {path}: {exc.strerror}")

    def _fail(self, why: str) -> None:
        self.failed = True
        log.warning("%s; going on without checkpoints (a restart would replay every recorded input)", why)

    def newest_first(self) -> list[pathlib.Path]:
        return sorted(self.dir.glob("estimator-*.ckpt"), reverse=True)

    def remove(self) -> None:
        """Delete the directory and its checkpoints (a temporary one whose owner is gone)."""
        shutil.rmtree(self.dir, ignore_errors=True)
        log.info("removed the checkpoint directory %s: the process that made it is gone", self.dir)


def _resume(session, keys, fresh: EstimatorLogic, checkpoints: CheckpointStore | None, acker, lock,
            recorded_through: dict[str, int]) -> EstimatorLogic:
    """The logic that takes over: the newest checkpoint all of whose estimates the recorder
    holds (else ``fresh``), caught up on the inputs the recorder holds beyond it. Fills
    ``recorded_through`` with the last seq the recorder holds per estimate key first, so that
    only the estimates it lacks are published."""
    estimate_keys = (keys.estimate_pose, keys.estimate_map, keys.estimate_stats)
    for path in checkpoints.newest_first() if checkpoints else []:
        try:
            logic = EstimatorLogic.restore(path.read_bytes(), fresh.sink)
            if logic.cfg != fresh.cfg or logic.keys.ns != keys.ns:
                raise ValueError("made with another configuration")
        except Exception as exc:  # unreadable, or not this run's: an older one, or none
            log.warning("checkpoint %s not used: %s", path.name, exc)
            continue
        inputs, counts, last_seq = _recorded_inputs(session, keys, _next_seqs(logic))
        if all(logic.emitted(k) - 1 <= last_seq.get(k, -1) for k in estimate_keys):
            origin = f"the checkpoint after {logic.inputs_seen} inputs"
            break
        log.info("checkpoint %s is ahead of what the recorder holds: trying an older one", path.name)
    else:
        logic, origin = fresh, "the start"
        inputs, counts, last_seq = _recorded_inputs(session, keys, {})
    recorded_through.update(last_seq)
    with lock:
        fed = _feed_new(logic, keys, inputs)
    for key, n in counts.items():  # the sources' windows count every message the recorder took
        acker.received(key, count=n)
    acker.send()
    log.warning("resumed from %s: caught up on %d recorded inputs", origin, fed)
    return logic


def _refill(session, keys, logic: EstimatorLogic, acker, lock) -> int:
    """Ask the recorder again for the inputs from where each stream stands, and feed those the
    logic lacks (acknowledging each); returns how many."""
    with lock:
        start = _next_seqs(logic)
    inputs, _, _ = _recorded_inputs(session, keys, start)
    with lock:
        fed = _feed_new(logic, keys, inputs, acker)
    if fed:
        log.warning("took %d inputs from the recorder that did not come live", fed)
    return fed


def _lacking(logic: EstimatorLogic, silent: dict[str, float]) -> bool:
    """Whether a stream not yet ended holds seqs behind a hole, or has been silent a while."""
    return not logic.finished and any(
        not logic.buffer.ended[s]
        and (logic.sequencers[s].lowest_held() is not None or silent.get(s, 0.0) > REFILL_AFTER)
        for s in INPUT_STREAMS)


def _next_seqs(logic: EstimatorLogic) -> dict[str, int]:
    return {s: q.next_seq for s, q in logic.sequencers.items()}


def _feed_new(logic: EstimatorLogic, keys, inputs, acker=None) -> int:
    """Feed the (key, text) inputs the logic has not taken or held; returns how many."""
    fed = 0
    for key, text in inputs:
        data = text.encode()
        try:
            seen = logic.has_input(keys.suffix(key), decode(Header, data).seq)
        except SchemaError:
            seen = False  # the logic counts it as the drop it is
        if not seen:
            logic.on_input(key, data)
            fed += 1
            if acker is not None:
                acker.received(key)
    return fed


def _recorded_inputs(session, keys, start: dict[str, int]):
    """The recorder's answer on ``recorder/inputs`` for the inputs from seqs ``start``: (key,
    text) pairs in the order recorded, the count recorded per input key, and the last seq it
    holds per estimate key."""
    import zenoh

    parts, last_seq, counts, expected = {}, {}, {}, None
    # every part: the default consolidation would keep only the latest reply on the key
    for reply in session.get(keys.recorder_inputs, payload=json.dumps({"from": start}).encode(), timeout=120.0,
                             consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            why = reply.err.payload.to_bytes().decode(errors="replace")
            raise ZslamError(f"cannot resume: the recorder says {why}")
        body = json.loads(reply.ok.payload.to_bytes())
        parts[body["part"]] = body["inputs"]
        last_seq.update(body.get("last_seq", {}))
        counts.update(body.get("counts", {}))
        expected = body["parts"]
    if not parts or sorted(parts) != list(range(expected)):
        raise ZslamError("cannot resume: no complete answer from the recorder on recorder/inputs")
    return [pair for part in range(expected) for pair in parts[part]], counts, last_seq


def _diag(logic: EstimatorLogic, step_us: list[float], final: bool = False, queries: dict | None = None) -> bytes:
    """Non-deterministic figures for ``diag/estimator`` (never compared). The ``final`` one, sent
    with the end markers, has the estimator's last account of its inputs: consumers wait for it
    (messages on different keys are not ordered with each other)."""
    return msgspec.json.encode({
        "final": final,
        "wall_time": time.time(),
        "processed": logic.processed,
        "buffered": len(logic.buffer),
        "step_us_p50": float(np.median(step_us)) if step_us else None,
        "step_us_max": max(step_us) if step_us else None,
        "drops": logic.drops.counts,
        "inputs": logic.accounting(),
        "problems": logic.problems(),
        "stalled": logic.buffer.stalled_streams(),
        "late": logic.late,
        "prepared_steps_used": logic.prepared_used,
        "prepared_steps_discarded": logic.prepared_discarded,
        "landmarks_remapped": logic.remapped,
        "relocalised": logic.relocalised,
        "reanchored": logic.reanchored,
        "turn_bias_rad_s": (logic.ekf.turn_bias if logic.ekf is not None and logic.ekf.config.turn_bias_std is not None
                            else None),
        "odometry_fallbacks": logic.ekf.fallbacks if logic.ekf is not None else 0,
        "sightings_too_close": logic.ekf.too_close if logic.ekf is not None else 0,
        "state_queries": queries or {},
    })
