"""Quality of a calibration: feature coverage of the data (:mod:`.coverage`), verification
fits of reference artifacts (:mod:`.verify`), the residuals of the calibration points
(:mod:`.residuals`), partial dependence of the error model (:mod:`.pdp`) and the HTML report
(:mod:`.report`).

The names below are loaded when first used (PEP 562), so that importing one module of the
package (``iabc verify`` needs only :mod:`.verify`) does not import the others."""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    ".coverage": ("CoverageConfig", "CoverageReport", "check_coverage", "coverage_report"),
    ".report": ("write_report",),
    ".residuals": ("Residuals", "load_residuals", "write_residuals"),
    ".verify": ("ArtifactResult", "ArtifactSpec", "parse_artifact", "verify_points"),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}
__all__ = list(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
