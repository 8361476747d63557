"""Public import path of the estimator: ``from drift_observer.estimator import ...``.

The implementation lives in :mod:`drift_observer.core.estimator` (the streaming filter) and
:mod:`drift_observer.core.steady_state` (the closed-form gain and covariance of eq. 6).
"""

from .core.estimator import (
    BatchOutput,
    DriftObserver,
    filter_batch,
    innovation_variance,
    steady_state_covariance,
    steady_state_gain,
    tau_to_steps,
    validate_a,
    validate_noise_ratio,
)

__all__ = [
    "BatchOutput",
    "DriftObserver",
    "filter_batch",
    "innovation_variance",
    "steady_state_covariance",
    "steady_state_gain",
    "tau_to_steps",
    "validate_a",
    "validate_noise_ratio",
]
