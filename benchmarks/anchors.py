"""Independent anchors built in GTSAM (the ``bench`` extra) on the same inputs the smoother uses:
iSAM2's causal estimate, each pose as estimated at its own time, the best an online estimator can
do with these factors.

Factors: a prior on the first pose (the scenario's initial pose and sigmas); between consecutive
keyframes (the first pose and every pose with a sighting) one BetweenFactorPose2 of the odometry
composed in between with its exactly propagated covariance (``slamcore.models.compose_odometry``);
one BearingRangeFactor2D per sighting with its own sigmas, under a Huber kernel (k = 1.345), so
that outliers are down-weighted causally, as no gate that sees the future could. Poses between
keyframes are the last keyframe's estimate composed with the odometry since, as an online system
would publish them.
"""

import numpy as np

from slamcore.models import compose_odometry, inverse_observation, motion

HUBER_K = 1.345
COVARIANCE_FLOOR = 1e-6  # m^2, rad^2 on the diagonal: a robot standing still has an exact lateral
# position, which iSAM2's Cholesky refuses as indeterminate; 1 mm / 1 mrad per keyframe changes no figure


def isam2_causal(problem, huber: bool = True) -> np.ndarray:
    """Poses (nodes x 3) of a :class:`zslam.smooth.SmoothingProblem` as iSAM2 estimated each
    at its own time."""
    import gtsam

    c, s = problem.controls, problem.sightings
    n_nodes = len(c.v) + 1
    X = lambda i: gtsam.symbol("x", int(i))
    L = lambda j: gtsam.symbol("l", int(j))
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    order = np.argsort(s.node, kind="stable")
    nodes = s.node[order]
    keyframes = [0, *sorted(set(nodes.tolist()) - {0})]
    pose_noise = problem.cfg.pose_noise_std
    out = np.empty((n_nodes, 3))
    est = np.array(problem.initial_pose, dtype=float)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*est),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.array(problem.cfg.initial_pose_std))))
    values.insert(X(0), gtsam.Pose2(*est))
    known: set[int] = set()
    prev = 0
    for kf in keyframes:
        if kf > 0:
            sl = slice(prev, kf)
            inc, cov = compose_odometry(c.v[sl], c.omega[sl], c.dt[sl], c.v_std[sl], c.omega_std[sl], pose_noise)
            cov = cov + COVARIANCE_FLOOR * np.eye(3)
            graph.add(gtsam.BetweenFactorPose2(X(prev), X(kf), gtsam.Pose2(*inc),
                                               gtsam.noiseModel.Gaussian.Covariance(cov)))
            p = est.copy()
            for k in range(prev, kf):  # causal: what is published before the keyframe's update
                out[k] = p
                p = motion(p, c.v[k], c.omega[k], c.dt[k])
            values.insert(X(kf), gtsam.Pose2(*p))
            est = p
        lo, hi = np.searchsorted(nodes, kf, "left"), np.searchsorted(nodes, kf, "right")
        for i in order[lo:hi]:
            lid = int(s.landmark_id[i])
            base = gtsam.noiseModel.Diagonal.Sigmas(np.array([s.bearing_std[i], s.range_std[i]]))
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K), base) \
                if huber else base
            graph.add(gtsam.BearingRangeFactor2D(X(kf), L(lid), gtsam.Rot2(float(s.bearing[i])),
                                                 float(s.range[i]), noise))
            if lid not in known:
                known.add(lid)
                m, _, _ = inverse_observation(est, (s.range[i], s.bearing[i]))
                values.insert(L(lid), gtsam.Point2(*m))
        isam.update(graph, values)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        p2 = isam.calculateEstimatePose2(X(kf))
        est = np.array([p2.x(), p2.y(), p2.theta()])
        out[kf] = est
        prev = kf
    p = est.copy()
    for k in range(prev, n_nodes - 1):
        out[k] = p
        p = motion(p, c.v[k], c.omega[k], c.dt[k])
    out[n_nodes - 1] = p
    return out
