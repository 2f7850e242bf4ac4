"""The terms of the method's posterior, in pure numpy: CRP, Dirichlet-multinomial class evidence,
Gaussian location evidence and the odometry drift that bounds relative uncertainty."""

from __future__ import annotations

import numpy as np
from scipy.special import gammaincinv, gammaln


class _Chi2:
    """The chi-square quantiles the gates use: scipy.stats.chi2.ppf's own formula (2 P^-1(df/2, q), bit for bit)
    without importing scipy.stats, which costs a process about half a second of its start."""

    @staticmethod
    def ppf(q: float, df: int) -> float:
        return float(2.0 * gammaincinv(0.5 * df, q))


chi2 = _Chi2()


def log_mvbeta(a: np.ndarray) -> np.ndarray:
    """log of the multivariate beta function, row by row."""
    a = np.atleast_2d(a)
    return np.asarray(gammaln(a).sum(axis=1) - gammaln(a.sum(axis=1)))


def class_join(alpha: np.ndarray, obj_counts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """log p(labels of a group | the labels already on each object), Dirichlet-multinomial (rows of obj_counts)."""
    obj_counts = np.atleast_2d(obj_counts)
    return np.asarray(log_mvbeta(alpha + obj_counts + counts) - log_mvbeta(alpha + obj_counts))


def class_new(alpha: np.ndarray, counts: np.ndarray) -> float:
    """log p(labels of a group | a new object): the Dirichlet prior alone."""
    return float(class_join(alpha, np.zeros_like(alpha), counts)[0])


def crp_join(n_obj: np.ndarray) -> np.ndarray:
    """CRP over passes: log p(a tracklet joins an object of n_obj tracklets), shared terms dropped.

    A customer is a tracklet (one pass over an object), not a detection: an object's weight is
    how often it was seen, not how long each look lasted, so a long look at one chair does not
    pull every later chair onto it."""
    return np.asarray(np.log(np.asarray(n_obj, float)))


def crp_new(beta: float) -> float:
    """CRP over passes: log p(a tracklet opens a new object), the same shared terms dropped."""
    return float(np.log(beta))


def crp_merge(na: int, nb: int, beta: float) -> float:
    """CRP over passes: log ratio of one object of na + nb tracklets over two of na and nb."""
    return float(gammaln(na + nb) - gammaln(na) - gammaln(nb) - np.log(beta))


def log_gauss(r: np.ndarray, S: np.ndarray) -> np.ndarray:
    """log N(r; 0, S) for stacks r (..., d) and S (..., d, d)."""
    d = r.shape[-1]
    sign, logdet = np.linalg.slogdet(S)
    m2 = np.einsum("...i,...ij,...j->...", r, np.linalg.inv(S), r)
    return np.asarray(-0.5 * (m2 + logdet + d * np.log(2.0 * np.pi)))


def mahalanobis2(r: np.ndarray, S: np.ndarray) -> np.ndarray:
    return np.asarray(np.einsum("...i,...ij,...j->...", r, np.linalg.inv(S), r))


class Drift:
    """First-order odometry drift between two frames of a trajectory, in O(1) per query.

    A heading error e_k at step k moves every later position by e_k x (p_t - p_k), so the
    position variance accumulated from frame a to frame b is
    n sigma_xy^2 + sigma_theta^2 sum_{k=a}^{b-1} |p_b - p_k|^2 (isotropic), and the sum comes
    from prefix sums of p_k and |p_k|^2."""

    def __init__(self, positions: np.ndarray, sigma_xy: float, sigma_theta: float) -> None:
        p = np.asarray(positions, float)
        self.p = p
        self.s1 = np.vstack([np.zeros(p.shape[1]), np.cumsum(p, axis=0)])
        self.s2 = np.concatenate([[0.0], np.cumsum((p**2).sum(axis=1))])
        self.vxy = sigma_xy**2
        self.vth = sigma_theta**2

    def variance(self, a: np.ndarray | int, b: np.ndarray | int) -> np.ndarray:
        """Isotropic position variance of frame b relative to frame a (order does not matter)."""
        a, b = np.minimum(a, b), np.maximum(a, b)
        n = (b - a).astype(float) if isinstance(b, np.ndarray) else float(b - a)
        pb = self.p[b]
        s1 = self.s1[b] - self.s1[a]
        s2 = self.s2[b] - self.s2[a]
        lever = n * (pb**2).sum(axis=-1) - 2.0 * (pb * s1).sum(axis=-1) + s2
        return np.asarray(n * self.vxy + self.vth * np.maximum(lever, 0.0))

    def point_variance(self, a: np.ndarray, b: int, o2: float) -> np.ndarray:
        """Isotropic variance of a point at distance sqrt(o2) from frame b, rigidly attached to it, relative to
        frames a (an array), from the odometry between them alone: n = |b - a| steps of translation noise, and the
        heading error of each step moves the point by e x (w - p_j), p_j the pose it pivots on, one of frames
        min(a, b)..max(a, b) (both ends counted: forward and backward chains), with |w - p_j|^2 <= 2 |p_b - p_j|^2
        + 2 o2."""
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        n = (hi - lo).astype(float)
        pb = self.p[b]
        s1, s2 = self.s1[hi + 1] - self.s1[lo], self.s2[hi + 1] - self.s2[lo]
        lever = (n + 1.0) * float(pb @ pb) - 2.0 * (s1 @ pb) + s2
        return np.asarray(n * self.vxy + 2.0 * self.vth * (np.maximum(lever, 0.0) + (n + 1.0) * o2) * (n > 0))


def merge_prior_odds(passes_a: int, passes_b: int, counts_a: np.ndarray, counts_b: np.ndarray, alpha: np.ndarray,
                     beta: float) -> tuple[float, float]:
    """The terms of `merge_log_odds` that do not depend on where the objects are: the CRP over passes and the
    Dirichlet-multinomial label evidence."""
    cls = (log_mvbeta(alpha + counts_a + counts_b) - log_mvbeta(alpha + counts_a) - log_mvbeta(alpha + counts_b)
           + log_mvbeta(alpha))[0]
    return crp_merge(passes_a, passes_b, beta), float(cls)


def merge_log_odds(r: np.ndarray, S: np.ndarray, passes_a: int, passes_b: int, counts_a: np.ndarray,
                   counts_b: np.ndarray, alpha: np.ndarray, beta: float, log_p0: float) -> float:
    """Log posterior ratio of one object over two (Laplace on their relative position r, covariance S):
    log N(r; 0, S) - log p0 + CRP over passes + Dirichlet-multinomial label evidence."""
    crp, cls = merge_prior_odds(passes_a, passes_b, counts_a, counts_b, alpha, beta)
    return float(log_gauss(r, S)) - log_p0 + crp + cls
