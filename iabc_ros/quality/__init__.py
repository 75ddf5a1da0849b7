"""Quality of a calibration: feature coverage of the data (:mod:`.coverage`), verification
fits of reference artifacts (:mod:`.verify`), the residuals of the calibration points
(:mod:`.residuals`), partial dependence of the error model (:mod:`.pdp`) and the HTML report
(:mod:`.report`). Importing this package does not import matplotlib (the plots do)."""

from .coverage import CoverageConfig, CoverageReport, check_coverage, coverage_report
from .report import write_report
from .residuals import Residuals, load_residuals, write_residuals
from .verify import ArtifactResult, ArtifactSpec, parse_artifact, verify_points

__all__ = ["CoverageConfig", "CoverageReport", "check_coverage", "coverage_report", "write_report",
           "Residuals", "load_residuals", "write_residuals", "ArtifactResult", "ArtifactSpec",
           "parse_artifact", "verify_points"]
