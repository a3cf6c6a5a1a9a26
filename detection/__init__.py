"""detection: state estimation, bad-data tests, FDI attacks, the voting detector, the audit.

Built on :mod:`gridopt`'s measurement model; never imports :mod:`fedrl`.

* :class:`Meter` — a measurement set with its noise model.
* :class:`DCStateEstimator`, :class:`ACStateEstimator` — WLS; :func:`chi2_test`,
  :func:`largest_normalized_residual` — bad-data tests.
* :class:`KalmanTracker` — filterpy Kalman filter and its innovation test.
* :class:`SparseAttack`, :class:`StealthyAttack`, :class:`LoadLevelAttack`,
  :class:`BurstProcess`, :class:`Knowledge`.
* :class:`MultiStatDetector` — the paper's four-statistic vote (+ chi-squared and Kalman).
* :func:`detection_metrics` — recall, burst recall, precision, FPR, F1, ``eta_q``.
* :func:`run_audit` — the residual audit (principal angles, ncx2, Monte Carlo).
"""

from detection.attacks import (
                               BurstProcess,
                               BurstState,
                               ConfigHistory,
                               Knowledge,
                               LoadLevelAttack,
                               SparseAttack,
                               StealthyAttack,
)
from detection.audit import detection_probability, principal_angles_deg, run_audit
from detection.detector import DetectorConfig, DetectorOutput, MultiStatDetector
from detection.errors import CalibrationError, DetectionError, MeasurementError, UnobservableError
from detection.estimation import (
                               ACStateEstimator,
                               DCStateEstimator,
                               Estimate,
                               chi2_test,
                               chi2_threshold,
                               largest_normalized_residual,
                               lnr_threshold,
)
from detection.kalman import KalmanStep, KalmanTracker
from detection.meter import Meter
from detection.metrics import detection_metrics

__all__ = ["ACStateEstimator", "BurstProcess", "BurstState", "CalibrationError",
           "ConfigHistory", "DCStateEstimator", "DetectionError", "DetectorConfig",
           "DetectorOutput", "Estimate", "KalmanStep", "KalmanTracker", "Knowledge",
           "LoadLevelAttack", "MeasurementError", "Meter", "MultiStatDetector", "SparseAttack",
           "StealthyAttack",
           "UnobservableError", "chi2_test", "chi2_threshold", "detection_metrics",
           "detection_probability", "largest_normalized_residual", "lnr_threshold",
           "principal_angles_deg",
           "run_audit"]
