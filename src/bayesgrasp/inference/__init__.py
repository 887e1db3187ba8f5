"""bayesgrasp.inference: a posterior is a prior plus a ratio; MAP, HMC, SIR and
the diagnostics all consume that one object.  ``calibration``: reliability, ECE and
recalibration maps of predicted probabilities.
"""

from bayesgrasp.inference.calibration import (
    IsotonicCalibrator,
    Reliability,
    TemperatureCalibrator,
    calibrator_from_dict,
    expected_calibration_error,
)
from bayesgrasp.inference.diagnostics import (
    coverage_band,
    coverage_curve,
    coverage_from_ranks,
    grid_hpd_ranks,
    effective_sample_size,
    expected_coverage,
    hpd_ranks,
    mmd,
)
from bayesgrasp.inference.hmc import GeodesicHMC, HMCResult
from bayesgrasp.inference.map import MAPResult, best_of_prior, find_map
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.inference.sir import SIRResult, sampling_importance_resampling

__all__ = [
    "GeodesicHMC",
    "HMCResult",
    "IsotonicCalibrator",
    "MAPResult",
    "Posterior",
    "Reliability",
    "SIRResult",
    "TemperatureCalibrator",
    "best_of_prior",
    "calibrator_from_dict",
    "coverage_band",
    "coverage_curve",
    "coverage_from_ranks",
    "grid_hpd_ranks",
    "effective_sample_size",
    "expected_calibration_error",
    "expected_coverage",
    "find_map",
    "hpd_ranks",
    "mmd",
    "sampling_importance_resampling",
]
