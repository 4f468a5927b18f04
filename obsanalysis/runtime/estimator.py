"""The estimator interface of the closed loop: the EKF, the UKF or the MHE (``[estimator] kind``).

Every estimator works on the EKF's layout (:mod:`obsanalysis.runtime.sensors`: the
sub-state ``z = x[est]``, the other states ``x_o`` taken as measured, the fused outputs
``y``, the noise model ``Q``, ``R``, ``P0``) and offers what the loop, the NMPC and the
records use:

``update(x_o, y, p) -> (nu, S)``
    fold in the measurement of step ``k``; the innovation ``nu`` (angle rows wrapped) of
    the estimator's prediction and its covariance ``S``;
``predict(x_o, u, p)``
    move the estimate to step ``k + 1`` with the applied input;
``z``, ``P``
    the estimate over ``est`` and its covariance: the EKF's and UKF's filtered covariance,
    the MHE's Gauss-Newton covariance of its last node (:mod:`obsanalysis.runtime.mhe`).
    The NMPC's O3 plans from this ``P`` (and its linearised Riccati recursion), the
    records keep it and the NEES ``e^T P^-1 e`` is computed from it;
``healthy``
    a finite estimate and a positive-definite ``P`` (the loop stops filtering otherwise);
``y_pred`` (UKF), ``status`` and ``record()`` (MHE)
    the sigma-point predicted measurement; the outcome of the last solve and the
    summary of all of them.

``kind = "ekf"`` builds exactly the filter the loop ran before this interface
(:class:`obsanalysis.runtime.ekf.EKF`), so its runs are bit-identical.
"""

from __future__ import annotations

import casadi as ca

from .ekf import EKF, EKFFunctions
from .mhe import MHE, mhe_functions
from .ukf import UKF, ukf_functions


def estimator_functions(settings, ekf: EKFFunctions, F: ca.Function, h: ca.Function,
                        est, Q, position=None, angles=()):
    """The functions of the estimator ``settings.kind`` (an
    :class:`~obsanalysis.settings.EstimatorSettings`), built once per layout: the EKF's
    own ``ekf`` for ``"ekf"``, a UKF's or an MHE's on the same ``F``, ``h``, ``est``,
    ``position`` and ``angles`` otherwise (``Q`` fixes the MHE's noise unknowns)."""
    if settings.kind == "ekf":
        return ekf
    if settings.kind == "ukf":
        return ukf_functions(F, h, est, position, angles, settings.ukf_alpha,
                             settings.ukf_beta, settings.ukf_kappa)
    fns = mhe_functions(F, h, est, Q, position, angles)
    fns.compiled(settings.mhe_window)  # the steady window's C, built here, not in the loop
    return fns


def make_estimator(settings, fns, ekf: EKFFunctions, z0, P0, Q, R):
    """A running estimator of kind ``settings.kind`` from its functions ``fns``
    (:func:`estimator_functions`), the EKF's ``ekf`` (the MHE runs one beside it) and the
    initial estimate ``z0``, ``P0`` and noise ``Q``, ``R``."""
    if settings.kind == "ekf":
        return EKF(fns, z0, P0, Q, R)
    if settings.kind == "ukf":
        return UKF(fns, z0, P0, Q, R)
    return MHE(fns, ekf, z0, P0, Q, R, window=settings.mhe_window,
               solver=settings.mhe_solver, max_iter=settings.mhe_max_iter,
               tol=settings.mhe_tol, time_limit=settings.mhe_time_limit)


def describe(settings, filt) -> dict:
    """The run summary's ``estimator`` entry beside the timings: the kind and its own
    options and outcomes."""
    out = {"kind": settings.kind}
    if settings.kind == "ukf":
        out |= {"alpha": settings.ukf_alpha, "beta": settings.ukf_beta,
                "kappa": settings.ukf_kappa}
    if settings.kind == "mhe":
        out |= filt.record() | {"max_iter": settings.mhe_max_iter,
                                "time_limit": settings.mhe_time_limit,
                                "arrival": "ekf"}
    return out
