"""FastSLAM 1.0: a Rao-Blackwellised particle filter (design section 3).

Each of ``N`` particles carries a pose hypothesis and, per landmark, a 2-D
Gaussian (a 2 x 2 EKF) conditioned on that particle's path. Storage is
vectorised over particles and landmarks: poses ``(N, 3)``, landmark means
``(N, L_cap, 2)`` and covariances ``(N, L_cap, 2, 2)`` whose landmark capacity
doubles when exceeded; the slot of a landmark is shared by all particles
(known data association), so every update is one batched numpy expression
over ``(particles, measurements of the step)``; there is no Python loop over
particles or landmarks.

Per step
--------
1. Proposal: ``u_i ~ N(odometry, odometry_cov)`` per particle, ``pose_i <-
   compose(pose_i, u_i)``. The covariance may be singular (e.g. a rank-one
   velocity-noise model): it is factored by a symmetric eigendecomposition with
   negative rounding-level eigenvalues clipped to zero, ``Q = V diag(lam) V^T``,
   ``u = odometry + V sqrt(lam) eps``, exact for any PSD matrix (no jitter).
2. Known landmarks (all measurements of the step at once, repeated sightings
   fused first, :func:`baselines.ekf_slam.fuse_duplicates`): per particle and
   measurement, ``S = H Sigma H^T + R``, the bearing innovation wrapped, the
   mean updated with ``K = Sigma H^T S^-1`` and the covariance with the Joseph
   form; the log importance weight gains ``log N(nu; 0, S)``.
3. New landmarks (range-bearing): ``mu = g(pose_i, z)``, ``Sigma = G_z R G_z^T``
   per particle; the weight is unchanged (the same for every particle under a
   flat prior).
4. Weights are kept as logarithms and normalised with log-sum-exp; when the
   effective sample size ``1 / sum w^2`` falls below ``resample_threshold * N``
   the particles are resampled systematically (one uniform draw). Resampling
   indexes every particle array with the ancestor indices (numpy fancy
   indexing copies), so no two particles ever share mutable memory.

Range-only data: delayed initialisation per particle
---------------------------------------------------
Under the shared rule of :mod:`hybrid.ranging`, a pending landmark collects ranges taken at
least ``min_spacing`` apart (judged on the weighted mean position), keeping for
each range every particle's position at that time (an ``(N, m, 2)`` array that
follows the particles through resampling). When
:func:`hybrid.ranging.fix_from_ranges` accepts the geometry on the
weighted-mean positions (no mirror ambiguity, chi-square gate, direction
conditioning), each particle's landmark is trilaterated from *its own*
positions by Gauss-Newton, started at the mean solution: ``mu_i`` and
``Sigma_i = (J_i^T W J_i)^-1``, the Laplace approximation of the landmark
posterior given that particle's path. The buffered ranges then enter the
weights through the same approximation of their marginal likelihood under a
flat prior, ``log w_i += -RSS_i / 2 - log det(J_i^T W J_i) / 2``. Landmarks still
pending are not reported (``stats()["pending"]`` counts them).

Estimates
---------
Pose: weighted mean (circular mean for the heading) and weighted covariance
(heading deviations wrapped about the circular mean). Landmarks: the mixture
moments, mean ``sum w_i mu_i`` and covariance ``sum w_i (Sigma_i + (mu_i -
mu)(mu_i - mu)^T)``.

Randomness comes only from the ``rng`` handed to the constructor. A step that
fails (bad input, numerical failure) restores the generator's state and
leaves the filter unchanged: everything is computed first and committed with
plain assignments at the end.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.special import logsumexp

from baselines.ekf_slam import fuse_duplicates
from hybrid.contract import LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import DatasetInfo, SensorKind, Step, symmetric_part
from hybrid.errors import EstimationError
from hybrid.models import (
    compose,
    inverse_range_bearing_jacobians,
    range_bearing_jacobians,
    range_only_jacobians,
    wrap_angle,
)
from hybrid.ranging import (
    ANCHOR_STD,
    RangingConfig,
    admit,
    fix_from_ranges,
    gauss_newton,
    most_redundant,
    require_config,
)
from hybrid.validation import check_fields, param

__all__ = ["FastSLAMConfig", "FastSLAM", "systematic_resample", "psd_factor"]

Array = NDArray[np.float64]
_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class FastSLAMConfig:
    """Parameters of :class:`FastSLAM`.

    Attributes
    ----------
    n_particles : int
        Number of particles N (>= 1).
    resample_threshold : float
        Resample when the effective sample size is below this fraction of N,
        in (0, 1]; 1 resamples at every step with unequal weights.
    use_anchor_positions : bool
        Start every particle with ``info.anchor_positions`` (when given) and
        covariance ``anchor_std**2 I``; default False: every landmark unknown.
    anchor_std : float
        Standard deviation of the a-priori anchor positions (> 0); default
        :data:`hybrid.ranging.ANCHOR_STD`, shared by every method.
    initial_capacity : int
        Landmark slots preallocated; doubles when exceeded.
    odometry_cov_scale : float
        Factor (> 0) applied to the odometry covariance in the proposal. FastSLAM
        1.0 samples from the motion model only, so a dataset whose stated
        odometry covariance is overconfident starves it of hypotheses near the
        truth (Victoria Park's file states a per-step heading std far below the
        drift of its dead reckoning from the batch solution); scaling the
        covariance widens the proposal to cover it. Default 1: the data's own
        covariance.
    range_only : RangingConfig
        The shared range-only initialisation rule (:mod:`hybrid.ranging`).
    """

    n_particles: int = param(100, integer=True, interval="[1, inf)")
    resample_threshold: float = param(0.5, interval="(0, 1]")
    odometry_cov_scale: float = param(1.0, interval="(0, inf)")
    use_anchor_positions: bool = False
    anchor_std: float = param(ANCHOR_STD, interval="(0, inf)")
    initial_capacity: int = param(16, integer=True, interval="[1, inf)")
    range_only: RangingConfig = field(default_factory=RangingConfig)

    def __post_init__(self) -> None:
        check_fields(self)
        require_config(self.range_only)


def psd_factor(cov: Array) -> Array:
    """A factor ``F`` with ``F F^T = cov`` for a symmetric PSD (possibly singular) matrix.

    Symmetric eigendecomposition with eigenvalues below zero (rounding) clipped to 0.

    Parameters
    ----------
    cov : ndarray, shape (n, n)

    Returns
    -------
    ndarray, shape (n, n)
    """
    c = np.asarray(cov, dtype=float)
    lam, V = np.linalg.eigh(0.5 * (c + c.T))
    return V * np.sqrt(np.clip(lam, 0.0, None))


def systematic_resample(weights: Array, rng: np.random.Generator) -> NDArray[np.int64]:
    """Ancestor indices by systematic resampling (one uniform draw).

    Parameters
    ----------
    weights : ndarray, shape (N,)
        Normalised, non-negative.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray of int64, shape (N,)
        Sorted ancestor indices; particle ``i`` is copied ``floor(N w_i)`` or
        ``ceil(N w_i)`` times.
    """
    w = np.asarray(weights, dtype=float)
    N = w.size
    positions = (rng.random() + np.arange(N)) / N
    c = np.cumsum(w)
    c[-1] = 1.0
    return np.minimum(np.searchsorted(c, positions, side="right"), N - 1).astype(np.int64)




def _inv_logdet_small(S: Array) -> tuple[Array, Array]:
    """Closed-form inverse and log-determinant of stacked SPD 1 x 1 or 2 x 2 matrices.

    Batched LAPACK calls on millions of tiny matrices are dominated by per-matrix
    overhead; these are exact for the sizes used here.
    """
    if S.shape[-1] == 1:
        return 1.0 / S, np.log(S[..., 0, 0])
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    inv = np.empty_like(S)
    inv[..., 0, 0] = d / det
    inv[..., 0, 1] = -b / det
    inv[..., 1, 0] = -c / det
    inv[..., 1, 1] = a / det
    with np.errstate(invalid="ignore", divide="ignore"):
        return inv, np.log(det)


class FastSLAM(Mapper):
    """FastSLAM 1.0 with N particles, vectorised over particles (see module docs).

    Parameters
    ----------
    info : DatasetInfo
    config : FastSLAMConfig, optional
    rng : numpy.random.Generator, optional
        The only source of randomness (initial particles, proposals, resampling).
    """

    name = "fastslam"
    config_class = FastSLAMConfig

    def __init__(self, info: DatasetInfo, config: FastSLAMConfig | None = None, *,
                 rng: np.random.Generator | None = None) -> None:
        super().__init__(info, config, rng=rng)
        config = self.config
        self._sensor = SensorKind(info.sensor)
        self._L = int(len(info.landmark_ids))
        N = self._N = int(config.n_particles)
        F0 = psd_factor(info.initial_cov)
        poses = np.asarray(info.initial_pose, dtype=float) + self.rng.standard_normal((N, 3)) @ F0.T
        poses[:, 2] = wrap_angle(poses[:, 2])
        self._poses = poses
        cap = max(1, min(self._L, config.initial_capacity))
        self._mu = np.zeros((N, cap, 2))
        self._Sig = np.zeros((N, cap, 2, 2))
        self._logw = np.full(N, -np.log(N))
        self._slot_of = np.full(self._L, -1, dtype=np.int64)
        self._slot_key = np.full(self._L, -1, dtype=np.int64)
        self._n_slots = 0
        # range-only: key -> dict(pos (N, m, 2), mpos (m, 2), r (m,), v (m,))
        self._pending: dict[int, dict] = {}
        self._counts = {"resamples": 0, "initialised": 0, "ranges_discarded": 0,
                        "ranges_dropped": 0, "grown": 0}
        self._ess = float(N)
        self._min_ess = float(N)
        if config.use_anchor_positions and info.anchor_positions is not None \
                and len(info.anchor_ids):
            keys = np.searchsorted(info.landmark_ids, info.anchor_ids)
            k = len(keys)
            if k > cap:
                self._mu = np.zeros((N, k, 2))
                self._Sig = np.zeros((N, k, 2, 2))
            self._mu[:, :k] = np.asarray(info.anchor_positions, dtype=float)
            self._Sig[:, :k] = config.anchor_std ** 2 * np.eye(2)
            self._slot_of[keys] = np.arange(k)
            self._slot_key[:k] = keys
            self._n_slots = k

    # ------------------------------------------------------------------ contract
    def _update(self, step: Step) -> None:
        """Sample the motion, weight by the measurements, resample on low ESS.

        Raises
        ------
        EstimationError
            Numerical failure (e.g. all weights vanish); state and rng unchanged.
        """
        ids, z, R = fuse_duplicates(np.asarray(step.landmark_ids, dtype=np.int64),
                                    np.asarray(step.z, dtype=float),
                                    np.asarray(step.z_cov, dtype=float), self._sensor)
        keys = np.searchsorted(self.info.landmark_ids, ids)
        rng_state = self.rng.bit_generator.state
        try:
            plan = self._plan(step.index, np.asarray(step.odometry, dtype=float),
                              np.asarray(step.odometry_cov, dtype=float), keys, z, R)
        except BaseException:
            self.rng.bit_generator.state = rng_state
            raise
        self._commit(plan)

    def pose(self) -> PoseEstimate:
        """Weighted mean pose (circular mean heading), shape (3,), and covariance (3, 3)."""
        w = self.weights()
        p = self._poses
        mean = self.pose_mean()
        d = p - mean
        d[:, 2] = wrap_angle(d[:, 2])
        cov = symmetric_part((d * w[:, None]).T @ d)
        return PoseEstimate(mean, cov)

    def landmarks(self) -> LandmarkEstimates:
        """Mixture mean and covariance of every initialised landmark but the anchors,
        sorted by id."""
        return self._mixture(*self._landmark_order(anchors=False))

    def anchors(self) -> LandmarkEstimates:
        """Mixture mean and covariance of the anchors placed so far (initialised and
        measured at least once), sorted by id."""
        return self._mixture(*self._landmark_order(anchors=True))

    def _mixture(self, ids: NDArray[np.int64], order: NDArray[np.intp]) -> LandmarkEstimates:
        w = self.weights()
        mu = self._mu[:, order]
        Sig = self._Sig[:, order]
        mean = np.einsum("n,nsk->sk", w, mu)
        d = mu - mean
        cov = np.einsum("n,nskl->skl", w, Sig) + np.einsum("n,nsk,nsl->skl", w, d, d)
        return LandmarkEstimates(ids=ids, mean=mean, cov=symmetric_part(cov))

    def _landmark_order(self, anchors: bool) -> tuple[NDArray[np.int64], NDArray[np.intp]]:
        """Ids of the initialised landmarks (``anchors``: the anchors placed so far; else
        the others), sorted, and the slots that hold them in that order."""
        keys = self._slot_key[:self._n_slots]
        ids = np.asarray(self.info.landmark_ids, dtype=np.int64)[keys]
        sel = np.isin(ids, self.anchors_measured()) if anchors else ~self.is_anchor(ids)
        order = np.flatnonzero(sel)[np.argsort(keys[sel], kind="stable")]
        return ids[order], order

    def landmark_means(self) -> LandmarkEstimates:
        """Mixture mean of every initialised landmark but the anchors, sorted by id (no
        covariances)."""
        ids, order = self._landmark_order(anchors=False)
        mean = np.einsum("n,nsk->sk", self.weights(), self._mu[:, order])
        return LandmarkEstimates(ids=ids, mean=mean, cov=None)

    def pose_mean(self) -> Array:
        """Weighted mean pose (circular mean heading), shape (3,)."""
        w = self.weights()
        p = self._poses
        mean = np.empty(3)
        mean[:2] = w @ p[:, :2]
        mean[2] = wrap_angle(np.arctan2(w @ np.sin(p[:, 2]), w @ np.cos(p[:, 2])))
        return mean

    def stats(self) -> dict[str, float]:
        """Resampling count, last and smallest ESS, initialised / pending landmarks."""
        out = {k: float(v) for k, v in self._counts.items()}
        out.update(ess=self._ess, min_ess=self._min_ess, landmarks=float(self._n_slots),
                   pending=float(len(self._pending)), particles=float(self._N))
        return out

    # ------------------------------------------------------------------ inspection
    def weights(self) -> Array:
        """Normalised particle weights, shape (N,)."""
        w = np.exp(self._logw - self._logw.max())  # the max shift keeps exp in range
        return w / w.sum()

    def particle_poses(self) -> Array:
        """Copy of the particle poses, shape (N, 3)."""
        return self._poses.copy()

    def particle_landmarks(self, landmark_id: int) -> tuple[Array, Array] | None:
        """Copies of every particle's mean (N, 2) and covariance (N, 2, 2) of a landmark."""
        key = int(np.searchsorted(self.info.landmark_ids, landmark_id))
        if key >= self._L or self.info.landmark_ids[key] != landmark_id:
            return None
        s = self._slot_of[key]
        if s < 0:
            return None
        return self._mu[:, s].copy(), self._Sig[:, s].copy()

    # ------------------------------------------------------------------ planning
    def _plan(self, t: int, u: Array, Q: Array, keys: NDArray[np.int64], z: Array,
              R: Array) -> dict:
        N, d = self._N, self._sensor.dim
        Fq = psd_factor(Q * self.config.odometry_cov_scale)
        poses = compose(self._poses, u + self.rng.standard_normal((N, 3)) @ Fq.T)
        slots = self._slot_of[keys] if len(keys) else np.zeros(0, dtype=np.int64)
        known = np.flatnonzero(slots >= 0)
        loglik = np.zeros(N)
        upd = None
        if known.size:
            s = slots[known]
            mu = self._mu[:, s]                                          # (N, m, 2)
            Sig = self._Sig[:, s]                                        # (N, m, 2, 2)
            jac = range_bearing_jacobians if d == 2 else range_only_jacobians
            try:
                zh, _, Hl = jac(poses[:, None, :], mu)                   # (N,m,d), (N,m,d,2)
            except ValueError as exc:
                raise EstimationError(f"cannot linearise the measurement: {exc}", step=t,
                                      key=int(self.info.landmark_ids[keys[known[0]]])) from None
            nu = z[known][None] - zh
            if d == 2:
                nu[..., 1] = wrap_angle(nu[..., 1])
            Rk = R[known][None]
            HS = Hl @ Sig                                                # (N, m, d, 2)
            S = symmetric_part(HS @ np.swapaxes(Hl, -1, -2) + Rk)
            Sinv, logdet = _inv_logdet_small(S)
            K = np.swapaxes(HS, -1, -2) @ Sinv                           # (N, m, 2, d)
            mu_new = mu + (K @ nu[..., None])[..., 0]
            IKH = np.eye(2) - K @ Hl
            Sig_new = symmetric_part(IKH @ Sig @ np.swapaxes(IKH, -1, -2)
                           + K @ Rk @ np.swapaxes(K, -1, -2))            # Joseph form
            maha = np.einsum("nmi,nmij,nmj->nm", nu, Sinv, nu)
            loglik = -0.5 * np.sum(maha + logdet + d * _LOG_2PI, axis=1)
            if not (np.all(np.isfinite(mu_new)) and np.all(np.isfinite(Sig_new))):
                raise EstimationError("non-finite landmark update", step=t)
            upd = (s, mu_new, Sig_new)

        new_mu, new_Sig, new_keys = [], [], []
        pending_new: dict[int, dict | None] = {}
        unknown = np.flatnonzero(slots < 0)
        if unknown.size and d == 2:
            lm, _, Gz = inverse_range_bearing_jacobians(poses[:, None, :], z[unknown][None])
            Sg = symmetric_part(Gz @ R[unknown][None] @ np.swapaxes(Gz, -1, -2))
            for j, i in enumerate(unknown):
                new_mu.append(lm[:, j])
                new_Sig.append(Sg[:, j])
                new_keys.append(int(keys[i]))
        elif unknown.size:
            lw = self._logw + loglik
            w = np.exp(lw - logsumexp(lw))
            loglik = loglik + self._plan_range_only(keys, z, R, unknown, poses, w / w.sum(),
                                                    new_mu, new_Sig, new_keys, pending_new)

        logw = self._logw + loglik
        lse = logsumexp(logw)
        if not np.isfinite(lse):
            raise EstimationError("every particle weight vanished", step=t)
        logw = logw - lse
        w = np.exp(logw)
        w = w / w.sum()
        ess = float(1.0 / np.sum(w * w))
        idx = None
        if ess < self.config.resample_threshold * N:
            idx = systematic_resample(w, self.rng)
        need = self._n_slots + len(new_keys)
        grown = None
        if need > self._mu.shape[1]:
            cap = max(need, min(2 * self._mu.shape[1], self._L))
            k = self._n_slots
            mu_g = np.zeros((N, cap, 2))
            Sig_g = np.zeros((N, cap, 2, 2))
            mu_g[:, :k] = self._mu[:, :k]
            Sig_g[:, :k] = self._Sig[:, :k]
            grown = (mu_g, Sig_g)
        return dict(poses=poses, upd=upd, new=(new_mu, new_Sig, new_keys),
                    pending=pending_new, logw=logw, ess=ess, idx=idx, grown=grown)

    def _plan_range_only(self, keys, z, R, unknown, poses, w, new_mu, new_Sig, new_keys,
                         pending_new) -> Array:
        """Buffer / initialise pending range-only landmarks; returns log-weight increments."""
        cfg = self.config.range_only
        N = self._N
        extra = np.zeros(N)
        here = w @ poses[:, :2]
        for i in unknown:
            key = int(keys[i])
            r, v = float(z[i, 0]), float(R[i, 0, 0])
            old = self._pending.get(key)
            if old is not None and not admit(old["mpos"], here, cfg):
                pending_new.setdefault(key, old)
                self._counts_delta(pending_new, "ranges_discarded")
                continue
            if old is None:
                pos = poses[:, None, :2].copy()
                mpos, rr, vv = here[None].copy(), np.array([r]), np.array([v])
            else:
                pos = np.concatenate([old["pos"], poses[:, None, :2]], axis=1)
                mpos = np.vstack([old["mpos"], here])
                rr, vv = np.append(old["r"], r), np.append(old["v"], v)
            m = rr.size
            if m >= cfg.min_ranges:
                dp = pos - mpos
                pos_cov = np.einsum("n,nmi,nmj->mij", w, dp, dp)
                fix = fix_from_ranges(mpos, rr, vv, cfg, position_cov=pos_cov)
                if fix.accepted:
                    l0 = np.broadcast_to(fix.position, (N, 2))
                    L, _, E, INFO = gauss_newton(pos, rr, vv, l0, cfg.iterations)
                    _, logdet = np.linalg.slogdet(INFO)
                    Sg = symmetric_part(np.linalg.inv(INFO))
                    if np.all(np.isfinite(L)) and np.all(np.isfinite(Sg)):
                        new_mu.append(L)
                        new_Sig.append(Sg)
                        new_keys.append(key)
                        extra += -0.5 * np.sum(E ** 2 / vv, axis=1) - 0.5 * logdet
                        pending_new[key] = None
                        continue
            if m > cfg.max_ranges:
                j = most_redundant(mpos)
                self._counts_delta(pending_new, "ranges_dropped")
                keep = np.arange(m) != j
                pos, mpos, rr, vv = pos[:, keep], mpos[keep], rr[keep], vv[keep]
            pending_new[key] = dict(pos=pos, mpos=mpos, r=rr, v=vv)
        return extra

    @staticmethod
    def _counts_delta(pending_new: dict, name: str) -> None:
        deltas = pending_new.setdefault("__counts__", {})
        deltas[name] = deltas.get(name, 0) + 1

    # ------------------------------------------------------------------ commit
    def _commit(self, plan: dict) -> None:
        if plan["grown"] is not None:
            self._mu, self._Sig = plan["grown"]
            self._counts["grown"] += 1
        self._poses = plan["poses"]
        if plan["upd"] is not None:
            s, mu_new, Sig_new = plan["upd"]
            self._mu[:, s] = mu_new
            self._Sig[:, s] = Sig_new
        new_mu, new_Sig, new_keys = plan["new"]
        for mu, Sig, key in zip(new_mu, new_Sig, new_keys, strict=True):
            slot = self._n_slots
            self._mu[:, slot] = mu
            self._Sig[:, slot] = Sig
            self._slot_of[key] = slot
            self._slot_key[slot] = key
            self._n_slots += 1
            self._counts["initialised"] += 1
        for key, entry in plan["pending"].items():
            if key == "__counts__":
                for name, dv in entry.items():
                    self._counts[name] += dv
            elif entry is None:
                self._pending.pop(key, None)
            else:
                self._pending[key] = entry
        self._logw = plan["logw"]
        self._ess = plan["ess"]
        self._min_ess = min(self._min_ess, plan["ess"])
        idx = plan["idx"]
        if idx is not None:
            self._poses = self._poses[idx]
            self._mu = self._mu[idx]
            self._Sig = self._Sig[idx]
            self._logw = np.full(self._N, -np.log(self._N))
            for entry in self._pending.values():
                entry["pos"] = entry["pos"][idx]
            self._counts["resamples"] += 1
