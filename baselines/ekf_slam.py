"""EKF-SLAM over the pose and every landmark (design section 3).

The full-Bayesian baseline: one extended Kalman filter whose state is the
vehicle pose followed by every landmark seen so far (anchors included), with
the full covariance.

State and storage
-----------------
``x = (x, y, phi, l_a, l_b, ...)`` and ``P`` live in preallocated arrays of a
*capacity* that doubles when exceeded (capped at ``3 + 2 L`` for
range-bearing data); only the leading ``n x n`` block is active. Landmark
blocks are addressed through an index table, not by position, so that
range-only pose clones (below) can be removed by swapping the last block in.

Prediction (odometry)
---------------------
``pose' = compose(pose, u)``, ``u ~ N(odometry, odometry_cov)``;
``P_xx' = F P_xx F^T + G Q G^T`` and ``P_xm' = F P_xm`` with
``F, G = compose_jacobians``. Cost O(n).

Update (stacked, known data association)
----------------------------------------
All measurements of one step are processed as ONE stacked update (linearised
at the predicted state), not sequentially. Repeated sightings of one landmark
within a step are first fused exactly into one measurement
(information-weighted mean, see :func:`fuse_duplicates`). Let ``idx`` be the
pose dims and the dims of the landmarks measured (``q = 3 + 2 m`` dims), ``H``
the ``(m d) x q`` Jacobian on those columns, ``C = P[:, idx]`` (n x q):

* ``S = H C[idx] H^T + R``, ``L = chol(S)``, ``W = C H^T L^-T`` (n x md),
  ``x += W L^-1 nu`` with the bearing innovation wrapped to (-pi, pi];
* every entry outside the ``idx x idx`` block: ``P -= W W^T``, applied in place
  in row blocks of ``chunk_rows`` rows through one preallocated buffer
  (no n x n temporary is ever allocated);
* the ``idx x idx`` block: the Joseph form
  ``(I - K H) P_ii (I - K H)^T + K R K^T`` with ``K = K[idx]``.

Why this *is* the Joseph form: with ``A = P H_full^T``,
``(I - K H)P(I - K H)^T + K R K^T = P - K A^T - A K^T + K S K^T``. For the
optimal gain ``K = A S^-1`` the last three terms collapse to ``-A S^-1 A^T =
-W W^T``, so outside ``idx`` both forms agree exactly in exact arithmetic;
inside, rows and columns of ``I - K H_full`` restricted to ``idx`` only touch
``idx``, so the block is computed by the Joseph form itself.
``tests/test_ekf_slam.py`` checks the result against a dense Joseph update to
1e-10. Per-update cost is O(n (md)) for ``W`` plus O(n^2 md) for the rank
update (memory bound: one read and one write of ``P``, ``8 n^2`` bytes each);
``tests/benchmarks/test_bench_ekf_fastslam.py`` measures it.

Symmetry: the pose/landmark blocks written here are symmetrised explicitly;
the BLAS rank update may leave rounding-level (~1e-18 relative) asymmetry,
which is removed by an in-place blockwise symmetrisation every
``symmetrize_every`` steps. Everything returned by :meth:`EKFSLAM.pose` and
:meth:`EKFSLAM.landmarks` is exactly symmetric.

Landmark initialisation (range-bearing)
---------------------------------------
At the first sighting, from the posterior pose of the step:
``l = g(x, z)``, ``P_ll = G_x P_xx G_x^T + G_z R G_z^T``, ``P_l* = G_x P_x*``
(``inverse_range_bearing_jacobians``). Several new landmarks in one step get
their mutual cross-covariances ``G_x,a P_xx G_x,b^T``.

Range-only: delayed initialisation with stochastic pose cloning
---------------------------------------------------------------
One range does not locate a landmark. While a landmark is pending, each range
to it taken at least ``min_spacing`` from the positions already kept for it
clones the current pose into the state (3 dims with the exact
cross-covariances of the pose, so later updates keep the clone's correlations
right). Which ranges are kept and when the landmark is placed is the shared rule of
:mod:`hybrid.ranging` (``config.range_only``, a :class:`~hybrid.ranging.RangingConfig`):
a range joins only if taken at least ``min_spacing`` from the kept positions, and with
at least ``min_ranges`` clones :func:`~hybrid.ranging.fix_from_ranges` trilaterates the
landmark (mirror scan, chi-square gate with the clones' position uncertainty, direction
conditioning). The landmark is then initialised exactly like a range-bearing one, by
linearising the least-squares solution with respect to its inputs (the fix's
Jacobians): ``P_ll = G_c P_cc G_c^T + G_r R G_r^T`` and ``P_l* = G_c P_c*``; then its
clones are removed (marginalised). The ranges are consumed by the initialisation only
(the information redundant ranges carry about the clones is not used: conservative,
never overconfident). A pending landmark keeps at most ``max_ranges`` clones; beyond
that the clone closest to another one is dropped (keeping the set spread out), and
ranges closer than ``min_spacing`` to a kept position are discarded. Both are
counted in :meth:`EKFSLAM.stats`.

Atomicity
---------
:meth:`EKFSLAM.step` first validates the step (``info.check_step``), then
computes everything it will write (predicted pose rows, the gain factor ``W``,
the Joseph block, the new blocks' rows, grown arrays if the capacity is
exceeded) without touching the state, checking finiteness and positive
definiteness of ``S``; only then does it commit with plain array
assignments that cannot fail. A failing step therefore leaves the filter
exactly as it was.

Known anchors
-------------
By default every landmark, anchors included, is unknown (the full-Bayesian
baseline). With ``use_anchor_positions=True`` and ``info.anchor_positions``
given, the anchors enter the state at construction with covariance
``anchor_std**2 I``, uncorrelated with the pose. Either way the anchors are
reported by :meth:`EKFSLAM.anchors` once measured (and, when estimated,
initialised), never by :meth:`EKFSLAM.landmarks`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from hybrid.contract import LandmarkEstimates, Mapper, PoseEstimate
from hybrid.data import DatasetInfo, SensorKind, Step, symmetric_part
from hybrid.errors import EstimationError
from hybrid.models import (
    compose_jacobians,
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
    most_redundant,
    require_config,
)
from hybrid.validation import check_fields, param

__all__ = [
    "EKFSLAMConfig",
    "EKFSLAM",
    "fuse_duplicates",
    "symmetric_rank_downdate",
    "symmetrize_inplace",
]

Array = NDArray[np.float64]
_POSE = np.arange(3)


# ---------------------------------------------------------------------- configs
@dataclass(frozen=True)
class EKFSLAMConfig:
    """Parameters of :class:`EKFSLAM`.

    Attributes
    ----------
    use_anchor_positions : bool
        Put ``info.anchor_positions`` (when given) into the state at start with
        covariance ``anchor_std**2 I``; default False: every landmark unknown.
    anchor_std : float
        Standard deviation of the a-priori anchor positions (length unit), > 0; default
        :data:`hybrid.ranging.ANCHOR_STD`, shared by every method.
    initial_capacity : int
        Landmarks the state is preallocated for; the capacity doubles beyond.
    chunk_rows : int
        Rows per block of the in-place rank update (buffer ``chunk_rows x cap``).
    symmetrize_every : int
        Steps between in-place symmetrisations of the whole covariance (>= 1).
    odometry_cov_scale : float
        Factor (> 0) applied to every step's odometry covariance (process-noise
        tuning for data whose stated covariance is overconfident, such as
        Victoria Park's). Default 1: the data's own covariance.
    range_only : RangingConfig
        The shared range-only initialisation rule (:mod:`hybrid.ranging`).
    """

    use_anchor_positions: bool = False
    anchor_std: float = param(ANCHOR_STD, interval="(0, inf)")
    initial_capacity: int = param(16, integer=True, interval="[1, inf)")
    chunk_rows: int = param(64, integer=True, interval="[1, inf)")
    symmetrize_every: int = param(50, integer=True, interval="[1, inf)")
    odometry_cov_scale: float = param(1.0, interval="(0, inf)")
    range_only: RangingConfig = field(default_factory=RangingConfig)

    def __post_init__(self) -> None:
        check_fields(self)
        require_config(self.range_only)


# ---------------------------------------------------------------------- helpers

def _block_diag(*blocks: Array) -> Array:
    sizes = [b.shape[0] for b in blocks]
    out = np.zeros((sum(sizes), sum(sizes)))
    r = 0
    for b, k in zip(blocks, sizes, strict=True):
        out[r:r + k, r:r + k] = b
        r += k
    return out


def fuse_duplicates(ids: NDArray[np.int64], z: Array, R: Array,
                    sensor: SensorKind) -> tuple[NDArray[np.int64], Array, Array]:
    """Fuse repeated sightings of one landmark within a step into one measurement.

    Measurements of the same landmark from the same pose share the measurement
    function, so ``z_bar = R_bar sum_i R_i^-1 z_i`` with ``R_bar = (sum_i
    R_i^-1)^-1`` is a sufficient statistic (exact, also for a nonlinear
    ``h``). Bearings are unwrapped around the first sighting before averaging.

    Parameters
    ----------
    ids : ndarray of int64, shape (n,)
    z : ndarray, shape (n, d)
    R : ndarray, shape (n, d, d)
    sensor : SensorKind

    Returns
    -------
    ids, z, R
        With unique ids in order of first appearance; unchanged (same arrays)
        when no id repeats.
    """
    ids = np.asarray(ids, dtype=np.int64)
    uniq, first, inverse, counts = np.unique(ids, return_index=True, return_inverse=True,
                                             return_counts=True)
    if len(uniq) == len(ids):
        return ids, np.asarray(z, dtype=float), np.asarray(R, dtype=float)
    order = np.argsort(first, kind="stable")  # unique ids in order of first appearance
    z0 = np.asarray(z, dtype=float)
    z = z0.copy()
    R = np.asarray(R, dtype=float)
    if sensor is SensorKind.RANGE_BEARING:
        ref = z[first[inverse], 1]
        z[:, 1] = ref + wrap_angle(z[:, 1] - ref)
    Y = np.linalg.inv(R)
    y = np.einsum("nij,nj->ni", Y, z)
    Ys = np.zeros((len(uniq),) + R.shape[1:])
    ys = np.zeros((len(uniq), z.shape[1]))
    np.add.at(Ys, inverse, Y)
    np.add.at(ys, inverse, y)
    Rf = symmetric_part(np.linalg.inv(Ys))
    zf = np.einsum("nij,nj->ni", Rf, ys)
    if sensor is SensorKind.RANGE_BEARING:
        zf[:, 1] = wrap_angle(zf[:, 1])
    single = counts == 1  # keep single sightings bit-identical
    zf[single] = z0[first[single]]
    Rf[single] = R[first[single]]
    return uniq[order], zf[order], Rf[order]


def symmetric_rank_downdate(P: Array, n: int, Wt: Array, buf: Array) -> None:
    """In place ``P[:n, :n] -= Wt^T Wt`` in row blocks, without an n x n temporary.

    Parameters
    ----------
    P : ndarray, shape (cap, cap)
        Modified in place (only the leading ``n x n`` block).
    n : int
    Wt : ndarray, shape (k, n)
    buf : ndarray, shape (chunk, >= n)
        Work buffer; its row count sets the block size.
    """
    chunk = buf.shape[0]
    W = np.ascontiguousarray(Wt.T)
    for r0 in range(0, n, chunk):
        r1 = min(n, r0 + chunk)
        out = buf[: r1 - r0, :n]
        np.matmul(W[r0:r1], Wt, out=out)
        P[r0:r1, :n] -= out


def symmetrize_inplace(P: Array, n: int, chunk: int = 64) -> None:
    """In place ``P[:n, :n] = (P + P^T) / 2`` in blocks (temporaries of ``chunk x n``)."""
    for r0 in range(0, n, chunk):
        r1 = min(n, r0 + chunk)
        avg = 0.5 * (P[r0:r1, r0:n] + P[r0:n, r0:r1].T)
        P[r0:r1, r0:n] = avg
        P[r0:n, r0:r1] = avg.T


class _NewBlock:
    """A block appended to the state as a linear function of existing dims."""

    __slots__ = ("kind", "key", "sources", "A", "mean", "noise", "extra")

    def __init__(self, kind, key, sources, A, mean, noise, extra=None):
        self.kind = kind          # "landmark" or "clone"
        self.key = key            # landmark index (position in info.landmark_ids)
        self.sources = sources    # dims of the posterior state it depends on
        self.A = A                # (b, len(sources))
        self.mean = mean          # (b,)
        self.noise = noise        # (b, b)
        self.extra = extra        # clone: (range, var)


# ---------------------------------------------------------------------- the filter
class EKFSLAM(Mapper):
    """EKF-SLAM over the pose and every landmark, full covariance (see module docs).

    Parameters
    ----------
    info : DatasetInfo
    config : EKFSLAMConfig, optional
    rng : numpy.random.Generator, optional
        Unused (the filter is deterministic); accepted for the contract.
    """

    name = "ekf_slam"
    config_class = EKFSLAMConfig

    def __init__(self, info: DatasetInfo, config: EKFSLAMConfig | None = None, *,
                 rng: np.random.Generator | None = None) -> None:
        super().__init__(info, config, rng=rng)
        config = self.config
        self._sensor = SensorKind(info.sensor)
        self._L = int(len(info.landmark_ids))
        cap = 3 + 2 * max(1, min(self._L, config.initial_capacity))
        self._alloc(cap)
        self._n = 3
        self._x[:3] = np.asarray(info.initial_pose, dtype=float)
        self._x[2] = wrap_angle(self._x[2])
        self._P[:3, :3] = symmetric_part(np.asarray(info.initial_cov, dtype=float))
        self._slot_of = np.full(self._L, -1, dtype=np.int64)   # landmark index -> slot
        self._slot_key = np.full(self._L, -1, dtype=np.int64)  # slot -> landmark index
        self._slot_dims = np.zeros((self._L, 2), dtype=np.int64)
        self._n_slots = 0
        # range-only bookkeeping: pending landmark index -> list of [clone id, range, var]
        self._pending: dict[int, list[list]] = {}
        self._clone_dims: dict[int, NDArray[np.int64]] = {}
        self._next_clone = 0
        self._steps = 0
        self._counts = {"updates": 0, "initialised": 0, "grown": 0, "clones": 0,
                        "ranges_discarded": 0, "clones_dropped": 0}
        if config.use_anchor_positions and info.anchor_positions is not None \
                and len(info.anchor_ids):
            self._add_known_anchors()

    # ------------------------------------------------------------------ storage
    def _alloc(self, cap: int) -> None:
        self._cap = int(cap)
        self._x = np.zeros(cap)
        self._P = np.zeros((cap, cap))
        self._owner = np.full(cap, np.iinfo(np.int64).min, dtype=np.int64)
        self._buf = np.empty((self.config.chunk_rows, cap))

    def _grown(self, need: int) -> tuple:
        """Arrays of a larger capacity holding the active state (no mutation)."""
        cap = max(need, 2 * self._cap)
        if self._sensor is SensorKind.RANGE_BEARING:
            cap = max(need, min(cap, 3 + 2 * self._L))
        n = self._n
        x = np.zeros(cap)
        x[:n] = self._x[:n]
        P = np.zeros((cap, cap))
        P[:n, :n] = self._P[:n, :n]
        owner = np.full(cap, np.iinfo(np.int64).min, dtype=np.int64)
        owner[:n] = self._owner[:n]
        buf = np.empty((self.config.chunk_rows, cap))
        return cap, x, P, owner, buf

    def _add_known_anchors(self) -> None:
        info = self.info
        keys = np.searchsorted(info.landmark_ids, info.anchor_ids)
        k = len(keys)
        need = 3 + 2 * k
        if need > self._cap:
            self._alloc(need)
            self._x[:3] = np.asarray(info.initial_pose, dtype=float)
            self._x[2] = wrap_angle(self._x[2])
            self._P[:3, :3] = symmetric_part(np.asarray(info.initial_cov, dtype=float))
        dims = 3 + np.arange(2 * k).reshape(k, 2)
        self._x[dims] = np.asarray(info.anchor_positions, dtype=float)
        var = self.config.anchor_std ** 2
        self._P[dims[:, 0], dims[:, 0]] = var
        self._P[dims[:, 1], dims[:, 1]] = var
        slots = np.arange(k)
        self._slot_of[keys] = slots
        self._slot_key[slots] = keys
        self._slot_dims[slots] = dims
        self._owner[dims[:, 0]] = 2 * slots
        self._owner[dims[:, 1]] = 2 * slots + 1
        self._n_slots = k
        self._n = need

    # ------------------------------------------------------------------ contract
    def _update(self, step: Step) -> None:
        """Predict with the step's odometry, then update with its measurements.

        Raises
        ------
        EstimationError
            A numerical failure (non-PD innovation covariance, zero range to an
            estimate); the state is left unchanged.
        """
        ids, z, R = fuse_duplicates(np.asarray(step.landmark_ids, dtype=np.int64),
                                    np.asarray(step.z, dtype=float),
                                    np.asarray(step.z_cov, dtype=float), self._sensor)
        keys = np.searchsorted(self.info.landmark_ids, ids)
        plan = self._plan(step.index, np.asarray(step.odometry, dtype=float),
                          self.config.odometry_cov_scale
                          * symmetric_part(np.asarray(step.odometry_cov, dtype=float)), keys, z, R)
        self._commit(plan)

    def pose(self) -> PoseEstimate:
        """Pose mean, shape (3,), and covariance, shape (3, 3)."""
        return PoseEstimate(self._x[:3].copy(), symmetric_part(self._P[:3, :3]))

    def landmarks(self) -> LandmarkEstimates:
        """Means and marginal 2 x 2 covariances of every landmark in the state but the
        anchors, sorted by id.

        Range-only landmarks still pending (not yet initialisable) are not
        reported; ``stats()["pending"]`` counts them.
        """
        return self._slot_estimates(anchors=False)

    def anchors(self) -> LandmarkEstimates:
        """The anchors placed so far (in the state and measured at least once): means and
        marginal 2 x 2 covariances, sorted by id."""
        return self._slot_estimates(anchors=True)

    def _slot_estimates(self, anchors: bool) -> LandmarkEstimates:
        k = self._n_slots
        keys = self._slot_key[:k]
        ids = np.asarray(self.info.landmark_ids, dtype=np.int64)[keys]
        sel = np.isin(ids, self.anchors_measured()) if anchors else ~self.is_anchor(ids)
        order = np.flatnonzero(sel)[np.argsort(keys[sel], kind="stable")]
        dims = self._slot_dims[:k][order]
        mean = self._x[dims].reshape(-1, 2)
        cov = symmetric_part(self._P[dims[:, :, None], dims[:, None, :]]).reshape(-1, 2, 2)
        return LandmarkEstimates(ids=ids[order], mean=mean, cov=cov)

    def stats(self) -> dict[str, float]:
        """Counters: state dimension, capacity, landmarks, pending, updates, clones, growths."""
        out = {k: float(v) for k, v in self._counts.items()}
        out.update(state_dim=float(self._n), capacity=float(self._cap),
                   landmarks=float(self._n_slots), pending=float(len(self._pending)))
        return out

    # ------------------------------------------------------------------ inspection
    @property
    def state_dim(self) -> int:
        """Active state dimension n (pose, landmarks and range-only clones)."""
        return int(self._n)

    def state_mean(self) -> Array:
        """Copy of the active state mean, shape (n,)."""
        return self._x[: self._n].copy()

    def full_covariance(self) -> Array:
        """Copy of the active covariance, shape (n, n) (allocates n x n)."""
        return self._P[: self._n, : self._n].copy()

    def landmark_dims(self, landmark_id: int) -> NDArray[np.int64] | None:
        """State dims of a landmark, shape (2,), or None when it is not in the state."""
        key = int(np.searchsorted(self.info.landmark_ids, landmark_id))
        if key >= self._L or self.info.landmark_ids[key] != landmark_id:
            return None
        s = self._slot_of[key]
        return None if s < 0 else self._slot_dims[s].copy()

    # ------------------------------------------------------------------ planning
    def _plan(self, t: int, u: Array, Q: Array, keys: NDArray[np.int64], z: Array,
              R: Array) -> dict:
        """Compute everything the step writes, without mutating the filter."""
        n, x, P = self._n, self._x, self._P
        d = self._sensor.dim
        # -- prediction (compose with body-frame increment)
        xp, F, G = compose_jacobians(x[:3], u)
        Pxx = symmetric_part(F @ P[:3, :3] @ F.T + G @ Q @ G.T)
        Pxr = F @ P[:3, 3:n]
        Prow = np.empty((3, n))
        Prow[:, :3] = Pxx
        Prow[:, 3:] = Pxr

        def pred_rows(D: NDArray[np.int64]) -> Array:
            out = P[D, :n]
            out[:, :3] = Prow[:, D].T
            pose = D < 3
            if pose.any():
                out[pose] = Prow[D[pose]]
            return out

        slots = self._slot_of[keys] if len(keys) else np.zeros(0, dtype=np.int64)
        known = np.flatnonzero(slots >= 0)
        upd = None
        xpost = xp.copy()
        if known.size:
            m = known.size
            dims = self._slot_dims[slots[known]]                       # (m, 2)
            idx = np.concatenate([_POSE, dims.ravel()])
            q = idx.size
            Ct = pred_rows(idx)                                          # (q, n)
            Cii = symmetric_part(Ct[:, idx])
            lm = x[dims]
            jac = range_bearing_jacobians if d == 2 else range_only_jacobians
            try:
                zh, Hx, Hl = jac(xp, lm)
            except ValueError as exc:
                raise EstimationError(f"cannot linearise the measurement: {exc}", step=t,
                                      key=int(self.info.landmark_ids[keys[known[0]]])) from None
            H: Array = np.zeros((m, d, q))
            H[:, :, :3] = Hx
            cols = 3 + 2 * np.arange(m)[:, None] + np.arange(2)         # (m, 2)
            H[np.arange(m)[:, None, None], np.arange(d)[None, :, None], cols[:, None, :]] = Hl
            H = H.reshape(m * d, q)
            Rb = _block_diag(*R[known])
            nu = z[known] - zh
            if d == 2:
                nu[:, 1] = wrap_angle(nu[:, 1])
            nu = nu.ravel()
            PHt_idx = Cii @ H.T                                          # (q, md)
            S = symmetric_part(H @ PHt_idx + Rb)
            try:
                Lc = np.linalg.cholesky(S)
            except np.linalg.LinAlgError:
                raise EstimationError("innovation covariance is not positive definite",
                                      step=t) from None
            Linv = np.linalg.inv(Lc)                                     # S^-1 = Linv^T Linv
            PHt = Ct.T @ H.T                                             # (n, md)
            Wt = Linv @ PHt.T                                            # (md, n)
            dx = Wt.T @ (Linv @ nu)
            K = (PHt_idx @ Linv.T) @ Linv                                # (q, md)
            M = np.eye(q) - K @ H
            J = symmetric_part(M @ Cii @ M.T + K @ Rb @ K.T)                       # Joseph block
            if not (np.all(np.isfinite(Wt)) and np.all(np.isfinite(dx))
                    and np.all(np.isfinite(J))):
                raise EstimationError("non-finite Kalman update", step=t)
            pos_in_idx = np.full(n, -1, dtype=np.int64)
            pos_in_idx[idx] = np.arange(q)
            xpost = xp + dx[:3]
            xpost[2] = wrap_angle(xpost[2])
            upd = dict(idx=idx, Wt=Wt, dx=dx, J=J)

            def post_rows(D: NDArray[np.int64]) -> Array:
                out = pred_rows(D) - Wt[:, D].T @ Wt
                pi = pos_in_idx[D]
                sel = pi >= 0
                if sel.any():
                    out[np.ix_(sel, idx)] = J[pi[sel]]
                return out

            def post_mean(D: NDArray[np.int64]) -> Array:
                out = x[D] + dx[D]
                out[D < 3] = xpost[D[D < 3]]
                return out
        else:
            post_rows = pred_rows

            def post_mean(D: NDArray[np.int64]) -> Array:
                out = x[D].copy()
                out[D < 3] = xpost[D[D < 3]]
                return out

        # -- new blocks
        blocks: list[_NewBlock] = []
        remove: list[NDArray[np.int64]] = []
        pending_ops: list[tuple] = []
        unknown = np.flatnonzero(slots < 0)
        if unknown.size and d == 2:
            lm, Gx, Gz = inverse_range_bearing_jacobians(xpost, z[unknown])
            noise = symmetric_part(Gz @ R[unknown] @ np.swapaxes(Gz, 1, 2))
            for j, i in enumerate(unknown):
                blocks.append(_NewBlock("landmark", int(keys[i]), _POSE, Gx[j], lm[j], noise[j]))
        elif unknown.size:
            self._plan_range_only(t, keys, z, R, unknown, xpost, post_rows, post_mean,
                                  blocks, remove, pending_ops)

        new = None
        added = 0  # rows the new blocks add to the state
        if blocks:
            src = np.unique(np.concatenate([b.sources for b in blocks]))
            where = np.full(n, -1, dtype=np.int64)
            where[src] = np.arange(src.size)
            sizes = [b.A.shape[0] for b in blocks]
            B = int(sum(sizes))
            added = B
            A = np.zeros((B, src.size))
            r0 = 0
            for b, s in zip(blocks, sizes, strict=True):
                A[r0:r0 + s, where[b.sources]] = b.A
                r0 += s
            rows_src = post_rows(src)                                    # (|src|, n)
            new_rows = A @ rows_src                                      # (B, n)
            new_block = symmetric_part(A @ symmetric_part(rows_src[:, src]) @ A.T
                             + _block_diag(*[b.noise for b in blocks]))
            new_mean = np.concatenate([b.mean for b in blocks])
            if not (np.all(np.isfinite(new_rows)) and np.all(np.isfinite(new_block))
                    and np.all(np.isfinite(new_mean))):
                raise EstimationError("non-finite landmark initialisation", step=t)
            new = dict(blocks=blocks, sizes=sizes, rows=new_rows, block=new_block,
                       mean=new_mean, B=B)
        need = n + added
        grown = self._grown(need) if need > self._cap else None
        return dict(t=t, xp=xp, Pxx=Pxx, Pxr=Pxr, upd=upd, new=new, grown=grown,
                    remove=remove, pending_ops=pending_ops)

    def _plan_range_only(self, t, keys, z, R, unknown, xpost, post_rows, post_mean,
                         blocks, remove, pending_ops) -> None:
        """Clone / initialise decisions for pending range-only landmarks (no mutation)."""
        cfg = self.config.range_only
        for i in unknown:
            key = int(keys[i])
            r, v = float(z[i, 0]), float(R[i, 0, 0])
            clones = self._pending.get(key, [])
            cdims = [self._clone_dims[c[0]] for c in clones]
            cpos = np.array([post_mean(cd[:2]) for cd in cdims]).reshape(-1, 2)
            here = xpost[:2]
            if not admit(cpos, here, cfg):
                pending_ops.append(("discard", key, None))
                continue
            pos = np.vstack([cpos, here])
            ranges = np.array([c[1] for c in clones] + [r])
            var = np.array([c[2] for c in clones] + [v])
            sources = np.concatenate(cdims + [_POSE]) if cdims else _POSE.copy()
            m = pos.shape[0]
            if m >= cfg.min_ranges:
                rows = post_rows(sources)
                Pcc = symmetric_part(rows[:, sources])
                k3 = 3 * np.arange(m)
                pos_cov = Pcc[k3[:, None, None] + np.arange(2)[:, None],
                              k3[:, None, None] + np.arange(2)[None, :]]
                fix = fix_from_ranges(pos, ranges, var, cfg, position_cov=pos_cov)
                if fix.accepted:
                    # l = g(c, r) linearised: P_ll = G_c P_cc G_c^T + G_r R G_r^T
                    G_r = fix.d_ranges
                    noise = symmetric_part((G_r * var) @ G_r.T)
                    blocks.append(_NewBlock("landmark", key, sources, fix.d_poses(),
                                            fix.position, noise))
                    remove.extend(cdims)
                    pending_ops.append(("initialised", key, None))
                    continue
            if m > cfg.max_ranges:
                j = most_redundant(pos)
                if j == m - 1:
                    pending_ops.append(("discard", key, None))
                    continue
                remove.append(cdims[j])
                pending_ops.append(("drop", key, clones[j][0]))
            blocks.append(_NewBlock("clone", key, _POSE, np.eye(3), xpost.copy(),
                                    np.zeros((3, 3)), extra=(r, v)))

    # ------------------------------------------------------------------ commit
    def _commit(self, plan: dict) -> None:
        """Apply a plan with plain assignments (nothing here can fail on valid plans)."""
        if plan["grown"] is not None:
            self._cap, self._x, self._P, self._owner, self._buf = plan["grown"]
            self._counts["grown"] += 1
        n, x, P = self._n, self._x, self._P
        x[:3] = plan["xp"]
        P[:3, :3] = plan["Pxx"]
        P[:3, 3:n] = plan["Pxr"]
        P[3:n, :3] = plan["Pxr"].T
        upd = plan["upd"]
        if upd is not None:
            idx = upd["idx"]
            x[:n] += upd["dx"]
            x[2] = wrap_angle(x[2])
            symmetric_rank_downdate(P, n, upd["Wt"], self._buf)
            P[np.ix_(idx, idx)] = upd["J"]
            self._counts["updates"] += 1
        new = plan["new"]
        if new is not None:
            B = new["B"]
            x[n:n + B] = new["mean"]
            P[n:n + B, :n] = new["rows"]
            P[:n, n:n + B] = new["rows"].T
            P[n:n + B, n:n + B] = new["block"]
            r0 = n
            for b, s in zip(new["blocks"], new["sizes"], strict=True):
                dims = np.arange(r0, r0 + s)
                if b.kind == "landmark":
                    slot = self._n_slots
                    self._n_slots += 1
                    self._slot_of[b.key] = slot
                    self._slot_key[slot] = b.key
                    self._slot_dims[slot] = dims
                    self._owner[dims] = 2 * slot + np.arange(2)
                    self._counts["initialised"] += 1
                else:
                    cid = self._next_clone
                    self._next_clone += 1
                    self._clone_dims[cid] = dims
                    self._owner[dims] = -(3 * cid + np.arange(3)) - 1
                    self._pending.setdefault(b.key, []).append([cid, b.extra[0], b.extra[1]])
                    self._counts["clones"] += 1
                r0 += s
            self._n = n + B
        for op, key, arg in plan["pending_ops"]:
            if op == "discard":
                self._counts["ranges_discarded"] += 1
            elif op == "initialised":
                for c in self._pending.pop(key, []):
                    self._clone_dims.pop(c[0], None)
            elif op == "drop":
                lst = self._pending[key]
                lst[:] = [c for c in lst if c[0] != arg]
                self._clone_dims.pop(arg, None)
                self._counts["clones_dropped"] += 1
        if plan["remove"]:
            self._remove_dims(np.concatenate(plan["remove"]))
        self._steps += 1
        if self._steps % self.config.symmetrize_every == 0:
            symmetrize_inplace(self._P, self._n, self.config.chunk_rows)

    def _remove_dims(self, holes: NDArray[np.int64]) -> None:
        """Delete state dims by moving the last live dims into the holes (O(n k))."""
        n = self._n
        holes = np.sort(holes)
        k = holes.size
        keep_n = n - k
        is_hole = np.zeros(n, dtype=bool)
        is_hole[holes] = True
        tail = np.flatnonzero(~is_hole[keep_n:]) + keep_n
        targets = holes[holes < keep_n]
        x, P = self._x, self._P
        if targets.size:
            x[targets] = x[tail]
            P[targets, :n] = P[tail, :n]
            P[:n, targets] = P[:n, tail]
            owners = self._owner[tail]
            self._owner[targets] = owners
            for dim, code in zip(targets, owners, strict=True):
                if code >= 0:
                    self._slot_dims[code // 2, code % 2] = dim
                else:
                    c = -int(code) - 1
                    self._clone_dims[c // 3][c % 3] = dim
        P[keep_n:n, :n] = 0.0
        P[:n, keep_n:n] = 0.0
        x[keep_n:n] = 0.0
        self._n = keep_n
