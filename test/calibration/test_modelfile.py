"""The error-model file (iabc_ros.calibration.modelfile): skops only, an allow-list, the sha256
bound to the calibration, and model files written by earlier versions of the package."""

from __future__ import annotations

import io
import json
import pickle
import zipfile

import numpy as np
import pytest
from sklearn.ensemble import HistGradientBoostingRegressor

from iabc_ros.calibration.estimators import RayConstrainedRegressor, TrendBoostRegressor
from iabc_ros.calibration.modelfile import LEGACY_CLASS_PATHS, load_model, save_model
from iabc_ros.core.errors import CalibrationFileError
from iabc_ros.core.fsutil import sha256_file


def _fitted():
    rng = np.random.default_rng(0)
    X = rng.uniform([-8, 72, -1, -1], [8, 88, 1, 1], (400, 4))
    dz = 1e-3 * X[:, 2] ** 2 + 2e-4 * X[:, 0]
    Y = np.column_stack([-X[:, 0] / X[:, 1] * dz, dz])
    m = RayConstrainedRegressor(TrendBoostRegressor(degree=2, max_iter=10, random_state=1))
    return m.fit(X, Y), X


def _rewrite_modules(data: bytes, mapping: dict[str, str]) -> bytes:
    """The archive with classes moved: mapping "module.Class" -> "other_module" (what an
    older version of the package wrote)."""
    def fix(node):
        if isinstance(node, dict):
            key = f"{node.get('__module__')}.{node.get('__class__')}"
            if key in mapping:
                node = {**node, "__module__": mapping[key]}
            return {k: fix(v) for k, v in node.items()}
        return [fix(v) for v in node] if isinstance(node, list) else node

    zin = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zout:
        for item in zin.infolist():
            payload = zin.read(item.filename)
            if item.filename == "schema.json":
                payload = json.dumps(fix(json.loads(payload))).encode()
            zout.writestr(item, payload)
    return out.getvalue()


def test_round_trip_predicts_the_same(tmp_path):
    m, X = _fitted()
    sha = save_model(m, tmp_path / "m.skops")
    assert sha == sha256_file(tmp_path / "m.skops")
    back = load_model(tmp_path / "m.skops", sha)
    assert np.array_equal(back.predict(X), m.predict(X))


def test_a_model_file_of_an_earlier_layout_loads(tmp_path):
    """Before the package had subpackages our estimators lived in iabc_ros.automl and
    iabc_ros.estimators; such files must keep loading (and predict the same)."""
    m, X = _fitted()
    save_model(m, tmp_path / "new.skops")
    old_paths = {"iabc_ros.calibration.estimators.RayConstrainedRegressor": "iabc_ros.automl",
                 "iabc_ros.calibration.estimators.TrendBoostRegressor": "iabc_ros.estimators"}
    data = _rewrite_modules((tmp_path / "new.skops").read_bytes(), old_paths)
    assert b"iabc_ros.automl" in zipfile.ZipFile(io.BytesIO(data)).read("schema.json")
    (tmp_path / "old.skops").write_bytes(data)
    back = load_model(tmp_path / "old.skops", sha256_file(tmp_path / "old.skops"))
    assert type(back) is RayConstrainedRegressor
    assert np.array_equal(back.predict(X), m.predict(X))
    assert all(v.startswith("iabc_ros.calibration.") for v in LEGACY_CLASS_PATHS.values())


def test_refusals(tmp_path):
    m, _ = _fitted()
    sha = save_model(m, tmp_path / "m.skops")
    with pytest.raises(CalibrationFileError, match="was modified"):
        load_model(tmp_path / "m.skops", "0" * 64)
    with pytest.raises(CalibrationFileError, match="missing"):
        load_model(tmp_path / "none.skops", sha)
    (tmp_path / "p.skops").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(CalibrationFileError, match="not a valid skops archive"):
        load_model(tmp_path / "p.skops", sha256_file(tmp_path / "p.skops"))
    # a type outside the allow-list (a legacy path we never had) is refused, not imported
    data = _rewrite_modules((tmp_path / "m.skops").read_bytes(),
                            {"iabc_ros.calibration.estimators.RayConstrainedRegressor": "os"})
    (tmp_path / "evil.skops").write_bytes(data)
    with pytest.raises(CalibrationFileError, match="untrusted types"):
        load_model(tmp_path / "evil.skops", sha256_file(tmp_path / "evil.skops"))


def test_a_type_load_would_refuse_is_not_saved(tmp_path):
    class Local(HistGradientBoostingRegressor):
        pass

    rng = np.random.default_rng(1)
    model = Local(max_iter=5).fit(rng.normal(size=(50, 4)), rng.normal(size=50))
    with pytest.raises(CalibrationFileError):
        save_model(model, tmp_path / "m.skops")
