"""Independent anchors built in GTSAM (the ``bench`` extra) on the same inputs the smoother uses.

iSAM2's causal estimate, each pose as estimated at its own time, is the best an online estimator
can do with these factors: a prior on the first pose (the scenario's initial pose and sigmas);
between consecutive keyframes (the first pose and every pose with a sighting) one
BetweenFactorPose2 of the odometry composed in between with the filter's noise, exactly
propagated (``slamcore.models.compose_odometry``); one BearingRangeFactor2D per sighting with its
own sigmas, under a Huber kernel (k = 1.345), so that outliers are down-weighted causally, as no
gate that sees the future could. Poses between keyframes are the last keyframe's estimate
composed with the odometry since, as an online system would publish them.

GTSAM's batch Levenberg-Marquardt solves the smoother's own problem: its keyframes
(``slamcore.smoother.keyframe_nodes``), its composed odometry factors with its noise
(``slamcore.smoother.keyframe_odometry``) and its wide landmark priors, so that the two solvers'
answers and costs can be compared on one objective. GTSAM's BetweenFactorPose2 takes the odometry
residual as the SE(2) logarithm of the relative pose error; the smoother takes it in the start
pose's frame (its covariance is propagated for that residual). The two agree to first order and
differ where a keyframe factor's residual is large (slips between sightings), so their minima
differ too. With ``frame_residual`` the between factors are GTSAM CustomFactors with the
smoother's residual (written here anew): then the objective is the smoother's and only the solvers
differ.
"""

import copy

import numpy as np

from slamcore.models import compose_odometry, inverse_observation, motion
from slamcore.smoother import LANDMARK_PRIOR_STD, Sightings, keyframe_nodes, keyframe_odometry

HUBER_K = 1.345
MAX_ITERATIONS = 1000  # batch LM's limit: high enough that the anchor converges on every run
COVARIANCE_FLOOR = 1e-6  # m^2, rad^2 on the diagonal: a robot standing still has an exact lateral
# position, which iSAM2's Cholesky refuses as indeterminate; 1 mm / 1 mrad per keyframe changes no figure


def without_outliers(problem, outliers: np.ndarray):
    """A copy of a :class:`zslam.smooth.SmoothingProblem` with only the sightings the smoother
    kept (``outliers``: its :attr:`SmoothedRun.outliers`)."""
    kept = copy.copy(problem)
    keep = ~outliers
    kept.sightings = Sightings(*(getattr(problem.sightings, f)[keep] for f in Sightings.__dataclass_fields__))
    return kept


class KeyframeGraph:
    """The factors of a :class:`zslam.smooth.SmoothingProblem` on keyframes, consecutive ones
    joined by their composed odometry: the first pose and every pose with a sighting, the
    odometry with the filter's noise; or (``smoother_factors``) the smoother's keyframes and
    odometry factors."""

    def __init__(self, problem, huber: bool = True, smoother_factors: bool = False, frame_residual: bool = False,
                 keyframes: np.ndarray | None = None):
        import gtsam

        self.gtsam, self.problem, self.huber, self.frame_residual = gtsam, problem, huber, frame_residual
        c, s = problem.controls, problem.sightings
        self.n_nodes = len(c.v) + 1
        self.order = np.argsort(s.node, kind="stable")
        self.nodes = s.node[self.order]
        self.between = None
        if smoother_factors:
            keys = keyframe_nodes(self.n_nodes, s.node) if keyframes is None else np.asarray(keyframes)
            self.keyframes = keys.tolist()
            increments, covs = keyframe_odometry(c, keys, problem.cfg.pose_noise_std)
            self.between = {int(kf): (inc, cov) for kf, inc, cov in zip(keys[1:], increments, covs)}
        else:
            self.keyframes = [0, *sorted(set(self.nodes.tolist()) - {0})]

    @staticmethod
    def X(i):
        import gtsam

        return gtsam.symbol("x", int(i))

    @staticmethod
    def L(j):
        import gtsam

        return gtsam.symbol("l", int(j))

    def prior(self, graph) -> None:
        g, p = self.gtsam, self.problem
        graph.add(g.PriorFactorPose2(self.X(0), g.Pose2(*p.initial_pose),
                                     g.noiseModel.Diagonal.Sigmas(np.array(p.cfg.initial_pose_std))))

    def odometry(self, graph, prev: int, kf: int) -> None:
        """The between factor from keyframe ``prev`` to ``kf``."""
        g, c = self.gtsam, self.problem.controls
        if self.between is not None:  # the smoother's own factor (its noise has its own floor)
            inc, cov = self.between[kf]
        else:
            sl = slice(prev, kf)
            inc, cov = compose_odometry(c.v[sl], c.omega[sl], c.dt[sl], c.v_std[sl], c.omega_std[sl],
                                        self.problem.cfg.pose_noise_std)
            cov = cov + COVARIANCE_FLOOR * np.eye(3)
        if self.frame_residual:
            graph.add(g.CustomFactor(g.noiseModel.Gaussian.Covariance(cov), [self.X(prev), self.X(kf)],
                                     _frame_residual(self.X(prev), self.X(kf), inc)))
            return
        # the covariance is of the end pose in the start's frame; GTSAM's noise is in the tangent
        # space at the measured relative pose z (x_b = x_a z Exp(xi)), whose position part is
        # rotated by z's heading: xi_xy = R(z_theta)^T e_xy to first order
        c_, s_ = np.cos(inc[2]), np.sin(inc[2])
        rot = np.array([[c_, s_, 0.0], [-s_, c_, 0.0], [0.0, 0.0, 1.0]])
        graph.add(g.BetweenFactorPose2(self.X(prev), self.X(kf), g.Pose2(*inc),
                                       g.noiseModel.Gaussian.Covariance(rot @ cov @ rot.T)))

    def sightings_at(self, kf: int):
        """Indices of the sightings from keyframe ``kf``."""
        lo, hi = np.searchsorted(self.nodes, kf, "left"), np.searchsorted(self.nodes, kf, "right")
        return self.order[lo:hi]

    def sighting(self, graph, kf: int, i: int) -> None:
        g, s = self.gtsam, self.problem.sightings
        base = g.noiseModel.Diagonal.Sigmas(np.array([s.bearing_std[i], s.range_std[i]]))
        noise = g.noiseModel.Robust.Create(g.noiseModel.mEstimator.Huber.Create(HUBER_K), base) if self.huber else base
        graph.add(g.BearingRangeFactor2D(self.X(kf), self.L(s.landmark_id[i]), g.Rot2(float(s.bearing[i])),
                                         float(s.range[i]), noise))


def _frame_residual(key_a, key_b, inc):
    """A CustomFactor's error function: pose b against pose a composed with ``inc``, in a's frame,
    e = (R(theta_a)^T (p_b - p_a) - inc_xy, wrap(theta_b - theta_a - inc_theta)), with its
    Jacobians in GTSAM's tangent space (a pose retracts as (p + R(theta) xi_xy, theta + xi_theta)
    to first order)."""

    def error(_, values, jacobians):
        a, b = values.atPose2(key_a), values.atPose2(key_b)
        c, s = np.cos(a.theta()), np.sin(a.theta())
        dx, dy = b.x() - a.x(), b.y() - a.y()
        e = np.array([c * dx + s * dy - inc[0], -s * dx + c * dy - inc[1],
                      np.remainder(b.theta() - a.theta() - inc[2] + np.pi, 2 * np.pi) - np.pi])
        if jacobians is not None:
            d_b = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
            d_a = -d_b
            d_a[0, 2], d_a[1, 2] = -s * dx + c * dy, -c * dx - s * dy
            jacobians[0] = d_a @ _tangent(a.theta())
            jacobians[1] = d_b @ _tangent(b.theta())
        return e

    return error


def _tangent(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def isam2_causal(problem, huber: bool = True) -> np.ndarray:
    """Poses (nodes x 3) of a :class:`zslam.smooth.SmoothingProblem` as iSAM2 estimated each
    at its own time."""
    kg = KeyframeGraph(problem, huber)
    g, c, s = kg.gtsam, problem.controls, problem.sightings
    params = g.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    params.relinearizeSkip = 1
    isam = g.ISAM2(params)
    out = np.empty((kg.n_nodes, 3))
    est = np.array(problem.initial_pose, dtype=float)
    graph, values = g.NonlinearFactorGraph(), g.Values()
    kg.prior(graph)
    values.insert(kg.X(0), g.Pose2(*est))
    known: set[int] = set()
    prev = 0
    for kf in kg.keyframes:
        if kf > 0:
            kg.odometry(graph, prev, kf)
            p = est.copy()
            for k in range(prev, kf):  # causal: what is published before the keyframe's update
                out[k] = p
                p = motion(p, c.v[k], c.omega[k], c.dt[k])
            values.insert(kg.X(kf), g.Pose2(*p))
            est = p
        for i in kg.sightings_at(kf):
            kg.sighting(graph, kf, i)
            lid = int(s.landmark_id[i])
            if lid not in known:
                known.add(lid)
                m, _, _ = inverse_observation(est, (s.range[i], s.bearing[i]))
                values.insert(kg.L(lid), g.Point2(*m))
        isam.update(graph, values)
        graph, values = g.NonlinearFactorGraph(), g.Values()
        p2 = isam.calculateEstimatePose2(kg.X(kf))
        est = np.array([p2.x(), p2.y(), p2.theta()])
        out[kf] = est
        prev = kf
    p = est.copy()
    for k in range(prev, kg.n_nodes - 1):
        out[k] = p
        p = motion(p, c.v[k], c.omega[k], c.dt[k])
    out[kg.n_nodes - 1] = p
    return out


def batch_lm(problem, init_poses: np.ndarray, init_landmarks: dict, huber: bool = True,
             diagonal_damping: bool = False, also_at: tuple | None = None, frame_residual: bool = False,
             keyframes: np.ndarray | None = None):
    """GTSAM's Levenberg-Marquardt on the smoother's keyframe problem from the given start (poses
    per node, landmarks by id; each landmark also has the smoother's wide prior there):
    (keyframe nodes, their poses, landmarks by id, iterations, errors). ``errors`` holds GTSAM's
    objective (half the sum of squared normalised residuals) at its solution, and at ``also_at``
    = (poses per node, landmarks by id) if given: another solver's answer on the same objective,
    so that where the two end in different minima it says which is the lower. By default with GTSAM's own
    damping (lambda I), its fastest on MRCLAM 6 (robot 4: 5 iterations, 36 with Marquardt's); with
    ``diagonal_damping``, damping in proportion to each variable's information (Marquardt's, as
    the smoother's), which converges where lambda I stalls: a robot standing still (odometry a
    micrometre tight) beside poses a metre loose. On MRCLAM 9 robot 3, lambda I had not converged
    after 100 iterations (map 0.052 m against the smoother's 0.036 m); Marquardt's converges in 117
    to the smoother's answer (map 0.0358 m, poses 5 mm RMS apart). ``frame_residual``: the
    odometry residual the smoother's (:class:`KeyframeGraph`); ``keyframes``: the smoother's key
    nodes where ``problem`` lacks some of its sightings (:func:`without_outliers`)."""
    kg = KeyframeGraph(problem, huber, smoother_factors=True, frame_residual=frame_residual, keyframes=keyframes)
    g = kg.gtsam
    graph, values = g.NonlinearFactorGraph(), g.Values()
    kg.prior(graph)
    prev = 0
    for kf in kg.keyframes:
        if kf > 0:
            kg.odometry(graph, prev, kf)
        values.insert(kg.X(kf), g.Pose2(*init_poses[kf]))
        for i in kg.sightings_at(kf):
            kg.sighting(graph, kf, i)
        prev = kf
    wide = g.noiseModel.Isotropic.Sigma(2, LANDMARK_PRIOR_STD)
    for lid, xy in init_landmarks.items():
        values.insert(kg.L(lid), g.Point2(*xy))
        graph.add(g.PriorFactorPoint2(kg.L(lid), g.Point2(*xy), wide))
    params = g.LevenbergMarquardtParams()
    params.setMaxIterations(MAX_ITERATIONS)
    params.setRelativeErrorTol(1e-9)  # run to convergence: the anchor must not stop early
    params.setAbsoluteErrorTol(1e-9)
    params.setDiagonalDamping(diagonal_damping)
    opt = g.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    errors = {"final": graph.error(result), "also_at": None}
    if also_at is not None:
        other = g.Values()
        for kf in kg.keyframes:
            other.insert(kg.X(kf), g.Pose2(*also_at[0][kf]))
        for lid in init_landmarks:
            other.insert(kg.L(lid), g.Point2(*also_at[1][lid]))
        errors["also_at"] = graph.error(other)
    poses = np.array([[(p := result.atPose2(kg.X(kf))).x(), p.y(), p.theta()] for kf in kg.keyframes])
    return (np.array(kg.keyframes), poses, {lid: tuple(result.atPoint2(kg.L(lid))) for lid in init_landmarks},
            opt.iterations(), errors)
