"""The error-model file: a skops archive, never a pickle, loaded only with an allow-list.

:func:`save_model` writes a fitted estimator with ``skops.io.dump`` and checks that loading
would accept it; :func:`load_model` checks the file's sha256 against the calibration's
record *before* reading it, lists the types it would create (``skops.io.get_untrusted_types``)
and refuses the file if any is outside :data:`SKOPS_TRUSTED_TYPES`. A file that is not a skops
archive (e.g. a pickle) is refused without being unpickled.

Files written before the package was split into subpackages name our estimators by their
old module paths (``iabc_ros.automl.RayConstrainedRegressor``, ...). They are read through
:data:`LEGACY_CLASS_PATHS`: the archive's schema is rewritten in memory to the current paths
(after the sha256 check of the file as it is on disk), so those calibrations keep loading.
skops and scikit-learn are imported only here and only when a model is saved or loaded.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

from ..core.errors import CalibrationFileError
from ..core.fsutil import fsync_file, sha256_file

__all__ = ["SKOPS_TRUSTED_TYPES", "LEGACY_CLASS_PATHS", "save_model", "load_model"]

#: Fully-qualified names of the non-default types a fitted candidate may contain, as
#: ``skops.io.get_untrusted_types`` reports them: exactly what :func:`load_model` accepts.
SKOPS_TRUSTED_TYPES: tuple[str, ...] = (
    "iabc_ros.calibration.estimators.RayConstrainedRegressor",
    "iabc_ros.calibration.estimators.TrendBoostRegressor",
    "sklearn._loss.link.IdentityLink",
    "sklearn._loss.link.Interval",
    "sklearn._loss.loss.HalfSquaredError",
    "sklearn.ensemble._hist_gradient_boosting.binning._BinMapper",
    "sklearn.ensemble._hist_gradient_boosting.predictor.TreePredictor",
    "sklearn.neural_network._stochastic_optimizers.AdamOptimizer",
    "sklearn.svm._classes.LinearSVR",
)

#: module paths of our estimators in model files written by earlier versions -> today's
LEGACY_CLASS_PATHS: dict[str, str] = {
    "iabc_ros.automl.RayConstrainedRegressor":
        "iabc_ros.calibration.estimators.RayConstrainedRegressor",
    "iabc_ros.calibration.automl.RayConstrainedRegressor":
        "iabc_ros.calibration.estimators.RayConstrainedRegressor",
    "iabc_ros.estimators.TrendBoostRegressor":
        "iabc_ros.calibration.estimators.TrendBoostRegressor",
}


def save_model(model: Any, path: str | os.PathLike) -> str:
    """Write ``model`` as a skops archive at ``path`` (fsync'ed); returns its sha256.

    Raises:
        CalibrationFileError: skops cannot serialise it, or the file holds types that
            :func:`load_model` would refuse.
    """
    import skops.io as sio  # deferred: skops imports all of scikit-learn (seconds)

    path = Path(path)
    try:
        sio.dump(model, path)
    except Exception as e:  # noqa: BLE001
        raise CalibrationFileError(f"cannot serialise the error model with skops: "
                                   f"{type(e).__name__}: {e}") from e
    fsync_file(path)
    bad = sorted(set(sio.get_untrusted_types(file=path)) - set(SKOPS_TRUSTED_TYPES))
    if bad:
        raise CalibrationFileError("the error model contains types load_calibration would "
                                   f"refuse: {', '.join(bad)}")
    return sha256_file(path)


def _migrated(data: bytes) -> bytes:
    """The archive with the legacy class paths of :data:`LEGACY_CLASS_PATHS` rewritten (the
    input itself when it has none, or when it is not a zip: skops then says what is wrong)."""
    try:
        zin = zipfile.ZipFile(io.BytesIO(data))
        schema = zin.read("schema.json").decode("utf-8")
    except (zipfile.BadZipFile, KeyError, UnicodeDecodeError):
        return data
    olds = {old.rsplit(".", 1)[0] for old in LEGACY_CLASS_PATHS}
    if not any(f'"{m}"' in schema for m in olds):
        return data

    def fix(node: Any) -> Any:
        if isinstance(node, dict):
            mod, cls = node.get("__module__"), node.get("__class__")
            if isinstance(mod, str) and isinstance(cls, str):
                new = LEGACY_CLASS_PATHS.get(f"{mod}.{cls}")
                if new is not None:
                    node = {**node, "__module__": new.rsplit(".", 1)[0]}
            return {k: fix(v) for k, v in node.items()}
        if isinstance(node, list):
            return [fix(v) for v in node]
        return node

    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            payload = zin.read(item.filename)
            if item.filename == "schema.json":
                payload = json.dumps(fix(json.loads(schema))).encode("utf-8")
            zout.writestr(item, payload)
    return out.getvalue()


def load_model(path: str | os.PathLike, sha256: str) -> Any:
    """The estimator in the skops archive ``path``, whose sha256 must be ``sha256``.

    Raises:
        CalibrationFileError: missing file, sha256 mismatch, not a skops archive, untrusted
            types, or no ``predict``; the file is never unpickled or executed.
    """
    mpath = Path(path)
    if not mpath.is_file():
        raise CalibrationFileError(f"model file missing: {mpath}")
    actual = sha256_file(mpath)
    if actual != sha256.lower():
        raise CalibrationFileError(f"model file was modified (sha256 {actual[:12]}... does not "
                                   f"match calibration.yaml {sha256.lower()[:12]}...): {mpath}")
    import skops.io as sio  # deferred: skops imports all of scikit-learn (seconds)

    data = _migrated(mpath.read_bytes())
    try:
        untrusted = sio.get_untrusted_types(data=data)
    except Exception as e:  # noqa: BLE001 - a pickle or garbage: refuse without unpickling
        raise CalibrationFileError(f"model file is not a valid skops archive "
                                   f"({type(e).__name__}): {mpath}") from None
    bad = sorted(set(untrusted) - set(SKOPS_TRUSTED_TYPES))
    if bad:
        raise CalibrationFileError(f"model file contains untrusted types ({', '.join(bad)}); "
                                   f"refusing to load {mpath}")
    try:
        model = sio.loads(data, trusted=list(untrusted))
    except Exception as e:  # noqa: BLE001
        raise CalibrationFileError(f"model file cannot be loaded ({type(e).__name__}: {e})"
                                   .splitlines()[0]) from None
    if not hasattr(model, "predict"):
        raise CalibrationFileError(f"model file does not hold an estimator "
                                   f"({type(model).__name__}): {mpath}")
    return model
