"""The calibration directory: ``calibration.yaml`` + skops error model + leaderboard.

Layout (DESIGN section 3)::

    <dir>/calibration.yaml     schema_version 1, every length in metres (SI)
    <dir>/error_model.skops    the Kernel-2 estimator (absent for a hand-eye-only calibration)
    <dir>/error_table.npz      optional: the model tabulated on a 4-D grid (plain arrays,
                               :mod:`iabc_ros.calibration.modeltable`), the fast compensation path
    <dir>/leaderboard.csv      the AutoML leaderboard (optional)

:class:`Calibration` holds **library units** (mm, rad) and is what the CLI, the nodes and
the compensation use; the mm <-> m conversion happens here, once, in
:func:`save_calibration` / :func:`load_calibration`.

Safety of the model file: it is written with ``skops.io.dump`` and never with pickle or
joblib. :func:`load_calibration` (1) checks the file's sha256 against the YAML *before*
reading it, (2) lists the types it would create with ``skops.io.get_untrusted_types`` and
refuses the file if any of them is outside :data:`iabc_ros.calibration.modelfile.SKOPS_TRUSTED_TYPES`,
and only then (3) loads it with exactly those trusted types. A pickle (or anything that is
not a skops archive) is refused without being unpickled. The optional model table
(``error_model.table`` in the YAML: file, sha256, shape) is bound the same way: a table
whose sha256 does not match is refused; it is read with ``np.load(allow_pickle=False)``.
Directories written before the table existed (no ``error_model.table``) load as before:
``Calibration.model_table`` is None and compensation uses the model itself (or builds the
table in memory, :func:`iabc_ros.app.pipeline.compensate_cell_points`).

Writes are atomic: everything goes into a temporary directory next to ``out_dir``, is
fsync'ed and renamed into place; with ``overwrite=True`` an existing directory is moved
aside first and removed only after the rename succeeded. A failure leaves the previous
state (no directory, or the old one) and no temporary files.
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .. import __version__
from ..core.errors import CalibrationError, CalibrationFileError
from ..core.fsutil import fsync_dir, sha256_file
from ..core.geometry import (
    euler_xyz_to_matrix,
    matrix_to_quaternion_xyzw,
    quaternion_xyzw_to_matrix,
)
from ..core.types import HandEye
from ..core import yamlio
from .features import FEATURE_NAMES, FEATURE_UNITS, TARGET_NAMES
from .leaderboard import write_leaderboard_csv
from .modelfile import load_model as load_model_file
from .modelfile import save_model
from .modeltable import ModelTable, TableError
from .support import FeatureSupport

__all__ = [
    "SCHEMA_VERSION",
    "CALIBRATION_YAML",
    "MODEL_FILE",
    "TABLE_FILE",
    "SUPPORT_FILE",
    "LEADERBOARD_FILE",
    "IterationRecord",
    "SourceInfo",
    "ErrorModelInfo",
    "Calibration",
    "save_calibration",
    "load_calibration",
    "feature_ranges",
    "bag_metadata_sha256",
    "sha256_file",
    "FEATURE_NAMES",
    "FEATURE_UNITS",
    "TARGET_NAMES",
]

#: Highest schema version this code reads (and the one it writes).
SCHEMA_VERSION = 1
CALIBRATION_YAML = "calibration.yaml"
MODEL_FILE = "error_model.skops"
TABLE_FILE = "error_table.npz"
SUPPORT_FILE = "feature_support.npz"
#: TF frames recorded in calibration.yaml (the nodes' base_frame, tool_frame, sensor_frame,
#: workpiece_frame parameters); files without a ``frames`` section get these.
#: ``tf_hand_eye``: the hand-eye published under the TF names tool -> sensor — the
#: traditional (iteration-0) one, valid for uncompensated points (iabc_ros.nodes.frames)
DEFAULT_FRAMES = {"base": "base", "tool": "tool", "sensor": "lds", "workpiece": "workpiece",
                  "tf_hand_eye": "traditional"}
LEADERBOARD_FILE = "leaderboard.csv"

_MM = 1e-3  # mm -> m


# --------------------------------------------------------------------------------------
# Data classes (library units)
# --------------------------------------------------------------------------------------
@dataclass
class IterationRecord:
    """One row of the iteration table (library units).

    Attributes:
        iteration: 0 = Kernel 1 alone (the traditional method), then 1, 2, ...
        rmse: sphere-fit RMSE of the calibration data after this iteration, mm.
        hand_eye: the hand-eye of this iteration.
        model_name: Kernel-2 winner of this iteration (None for iteration 0).
        cv_rmse: its mean CV score, mm.
        n_points: points used.
        time_s: wall time of the iteration.
        note: free text.
        extra: further unit-free JSON-able values (written verbatim).
    """

    iteration: int
    rmse: float
    hand_eye: HandEye
    model_name: "str | None" = None
    cv_rmse: "float | None" = None
    n_points: "int | None" = None
    time_s: "float | None" = None
    note: str = ""
    extra: dict = field(default_factory=dict)


@dataclass
class SourceInfo:
    """What the calibration was computed from (no lengths here)."""

    bags: list = field(default_factory=list)
    bag_metadata_sha256: list = field(default_factory=list)  # per bag; None where unavailable
    profile_topic: str = "/lds/profile"
    encoder_topic: str = "/axes/joint_states"
    axis_names: list = field(default_factory=lambda: ["x", "y", "z"])
    n_profiles: "int | None" = None
    n_points: "int | None" = None
    extra: dict = field(default_factory=dict)


@dataclass
class ErrorModelInfo:
    """Description of the error model (library units).

    Attributes:
        kind: candidate family (e.g. 'hgbm_ray', 'hgbm').
        name: candidate name (leaderboard row).
        trained_ranges: {feature: (min, max)} of the training data, x_s/d_sz mm, alpha/beta rad.
        policy: what compensation does outside ``trained_ranges`` / ``max_angle`` (a name
            defined by :mod:`iabc_ros.compensation.compensate`).
        max_angle: |alpha|, |beta| limit (rad) beyond which the model is not trusted
            (None = only the trained ranges apply).
        file, sha256, format: the model file (set by :func:`save_calibration`).
        params: the candidate's JSON-able parameters.
        support_policy: what compensation does outside the model's feature support
            (:mod:`iabc_ros.calibration.support`; 'profile' by default).
    """

    kind: str
    name: str = ""
    trained_ranges: dict = field(default_factory=dict)
    policy: str = "clip"
    max_angle: "float | None" = 0.7
    file: str = MODEL_FILE
    sha256: str = ""
    format: str = "skops"
    params: dict = field(default_factory=dict)
    support_policy: str = "profile"


@dataclass
class Calibration:
    """A complete calibration in library units (mm, rad).

    ``hand_eye`` / ``traditional`` are ``tool_T_lds`` (P_T = t + Rx(a) Ry(b) Rz(c) P_S);
    the ``*_std`` HandEye objects hold standard errors (translation mm, angles rad).
    ``model`` is the fitted estimator (``predict((N, 4) mm/rad) -> (N, 2) mm``) or None;
    ``model_table`` its tabulation (:class:`iabc_ros.calibration.modeltable.ModelTable`, same
    ``predict``) or None (hand-eye only, or a directory written without a table).
    """

    hand_eye: HandEye
    traditional: HandEye
    sphere_radius: float
    sphere_center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    emitter_z: float = 80.0
    hand_eye_std: "HandEye | None" = None
    traditional_std: "HandEye | None" = None
    rmse_traditional: "float | None" = None
    rmse_final: "float | None" = None
    iterations: list = field(default_factory=list)
    time_offset_s: float = 0.0
    source: SourceInfo = field(default_factory=SourceInfo)
    error_model: "ErrorModelInfo | None" = None
    model: Any = None
    model_table: Any = None
    leaderboard_file: "str | None" = None
    created: "str | None" = None
    software_version: "str | None" = None
    path: "str | None" = None
    #: TF frame names of the cell (``base``, ``tool``, ``sensor``, ``workpiece``)
    frames: dict = field(default_factory=lambda: dict(DEFAULT_FRAMES))
    #: where the model has data (:class:`iabc_ros.calibration.support.FeatureSupport`), or
    #: None (a calibration written before the support existed: no check)
    support: Any = None
    #: loads ``model`` on first use (``load_calibration(load_model="lazy")``), else None
    model_loader: Any = field(default=None, repr=False, compare=False)

    def get_model(self) -> Any:
        """The error model object, loaded now if the calibration was read lazily (the
        sha256 was checked when it was read; the skops allow-list is checked here)."""
        if self.model is None and self.model_loader is not None:
            self.model = self.model_loader()
            self.model_loader = None
        return self.model

    def __post_init__(self) -> None:
        self.sphere_center = np.asarray(self.sphere_center, dtype=np.float64).reshape(3)
        self.sphere_radius = float(self.sphere_radius)
        self.emitter_z = float(self.emitter_z)

    @property
    def has_error_model(self) -> bool:
        return self.error_model is not None

    @property
    def rmse_ratio(self) -> "float | None":
        if self.rmse_final is None or not self.rmse_traditional:
            return None
        return float(self.rmse_final) / float(self.rmse_traditional)

    def hand_eye_for(self, traditional: bool = False) -> HandEye:
        """The hand-eye to use: the final one, or iteration 0 (``--traditional``)."""
        return self.traditional if traditional else self.hand_eye


# --------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------
def bag_metadata_sha256(bag_path: "str | os.PathLike") -> "str | None":
    """sha256 of a rosbag2 directory's ``metadata.yaml`` (cheap); None when there is none."""
    p = Path(bag_path)
    m = p / "metadata.yaml" if p.is_dir() else None
    if m is not None and m.is_file():
        return sha256_file(m)
    return None


def feature_ranges(X: np.ndarray) -> dict:
    """{feature: (min, max)} of an (N, 4) feature array (library units)."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 4 or X.shape[0] == 0:
        raise ValueError("feature_ranges: X must be (N>0, 4)")
    return {n: (float(X[:, i].min()), float(X[:, i].max())) for i, n in enumerate(FEATURE_NAMES)}


def _f(v) -> "float | None":
    return None if v is None else float(v)


def _m(v) -> "float | None":
    """mm -> m (scalar)."""
    return None if v is None else float(v) / 1000.0


def _mv(v) -> list:
    return [float(x) / 1000.0 for x in np.asarray(v, dtype=np.float64).reshape(-1)]


def _hand_eye_yaml(he: HandEye, std: "HandEye | None") -> dict:
    R = euler_xyz_to_matrix(he.angles)
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = he.translation / 1000.0
    return {
        "translation_m": _mv(he.translation),
        "euler_xyz_rad": [float(a) for a in he.angles],
        "quaternion_xyzw": [float(q) for q in matrix_to_quaternion_xyzw(R)],
        "matrix": [[float(x) for x in row] for row in M],
        "std_errors": None if std is None else {
            "translation_m": _mv(std.translation),
            "euler_xyz_rad": [float(a) for a in std.angles],
        },
    }


# --------------------------------------------------------------------------------------
# Save
# --------------------------------------------------------------------------------------
def _to_yaml_dict(calib: Calibration, created: str, model_info: "dict | None",
                  leaderboard_file: "str | None") -> dict:
    src = calib.source or SourceInfo()
    iters = []
    for it in calib.iterations:
        iters.append({
            "iteration": int(it.iteration),
            "rmse_m": _m(it.rmse),
            "hand_eye": {"translation_m": _mv(it.hand_eye.translation),
                         "euler_xyz_rad": [float(a) for a in it.hand_eye.angles]},
            "model": it.model_name,
            "cv_rmse_m": _m(it.cv_rmse),
            "n_points": None if it.n_points is None else int(it.n_points),
            "time_s": _f(it.time_s),
            "note": str(it.note or ""),
            **({"extra": dict(it.extra)} if it.extra else {}),
        })
    return {
        "schema_version": SCHEMA_VERSION,
        "created": created,
        "software": {"name": "iabc_ros", "version": __version__},
        "source": {
            "bags": [str(b) for b in src.bags],
            "bag_metadata_sha256": list(src.bag_metadata_sha256),
            "profile_topic": src.profile_topic,
            "encoder_topic": src.encoder_topic,
            "axis_names": list(src.axis_names),
            "n_profiles": src.n_profiles,
            "n_points": src.n_points,
            **({"extra": dict(src.extra)} if src.extra else {}),
        },
        "sensor": {"emitter_z_m": _m(calib.emitter_z)},
        "frames": {k: str(calib.frames.get(k, v)) for k, v in DEFAULT_FRAMES.items()},
        "artifact": {"type": "sphere", "radius_m": _m(calib.sphere_radius),
                     "center_m": _mv(calib.sphere_center)},
        "hand_eye": {
            "transform": "tool_T_lds",
            "convention": "P_tool = t + Rx(a) Ry(b) Rz(c) P_lds (euler_xyz_rad = [a, b, c])",
            "final": _hand_eye_yaml(calib.hand_eye, calib.hand_eye_std),
            "traditional": _hand_eye_yaml(calib.traditional, calib.traditional_std),
        },
        "time_offset_s": float(calib.time_offset_s),
        "iterations": iters,
        "rmse": {"traditional_m": _m(calib.rmse_traditional), "final_m": _m(calib.rmse_final),
                 "ratio": calib.rmse_ratio},
        "error_model": model_info,
        "leaderboard": leaderboard_file,
    }


def _model_yaml(info: ErrorModelInfo, sha: str) -> dict:
    ranges = {}
    for name, unit in zip(FEATURE_NAMES, FEATURE_UNITS):
        if name not in info.trained_ranges:
            raise CalibrationFileError(f"error model: trained_ranges lacks feature {name!r}")
        lo, hi = (float(v) for v in info.trained_ranges[name])
        if unit == "mm":
            ranges[name] = {"min_m": lo / 1000.0, "max_m": hi / 1000.0}
        else:
            ranges[name] = {"min_rad": lo, "max_rad": hi}
    return {
        "file": MODEL_FILE,
        "sha256": sha,
        "format": "skops",
        "kind": info.kind,
        "name": info.name,
        "params": dict(info.params),
        "features": [{"name": n, "unit": u} for n, u in zip(FEATURE_NAMES, FEATURE_UNITS)],
        "targets": [{"name": n, "unit": "mm"} for n in TARGET_NAMES],
        "units_note": ("the model works in library units: features as listed (mm, rad) -> "
                       "targets in mm; trained_ranges are SI (m, rad)"),
        "trained_ranges": ranges,
        "policy": info.policy,
        "max_angle_rad": None if info.max_angle is None else float(info.max_angle),
        "support_policy": info.support_policy,
    }


def _table_yaml(table: Any, sha: str) -> dict:
    err = dict(table.info.get("error") or {})
    return {
        "file": TABLE_FILE,
        "sha256": sha,
        "format": "npz",
        "shape": [int(v) for v in table.shape],
        "targets": ["dz_s"] if table.ray else list(TARGET_NAMES),
        "interpolation": "multilinear, float32, clamped to the trained ranges",
        # cells near normal incidence the scan did not show: interpolated along the line
        "unseen_fill": dict(table.info["unseen_fill"]) if table.info.get("unseen_fill") else None,
        # SI in the file: the in-memory *_mm keys are written as *_m, in metres
        "error_vs_model": {(k[:-3] + "_m" if k.endswith("_mm") else k):
                           (float(v) / 1000.0 if k.endswith("_mm") else v)
                           for k, v in err.items()} if err else None,
    }


def save_calibration(out_dir: "str | os.PathLike", calib: Calibration, model: Any = None,
                     leaderboard: Any = None, overwrite: bool = False) -> Path:
    """Write a calibration directory atomically; returns its path.

    Args:
        out_dir: the directory to create.
        calib: the calibration (library units). ``calib.error_model`` must describe the
            model when there is one.
        model: the fitted error model (defaults to ``calib.model``); None = hand-eye only.
        leaderboard: an ``AutoMLResult`` or a list of leaderboard dicts (optional).
        overwrite: replace an existing directory.
    Raises:
        CalibrationFileError: out_dir exists (without overwrite), the model cannot be saved
            as a loadable skops file, or the write failed.
    """
    out = Path(out_dir).absolute()
    if out.exists() and not out.is_dir():
        raise CalibrationFileError(f"{out} exists and is not a directory")
    if out.exists() and not overwrite:
        raise CalibrationFileError(f"{out} already exists (use overwrite)")
    model = calib.model if model is None else model
    if model is not None and calib.error_model is None:
        raise CalibrationFileError("a model was given but calib.error_model does not describe it")
    if model is None and calib.error_model is not None:
        raise CalibrationFileError("calib.error_model is set but no model was given")
    if model is not None and not hasattr(model, "predict"):
        raise CalibrationFileError(f"the error model ({type(model).__name__}) has no predict()")

    rows = None
    if leaderboard is not None:
        rows = getattr(leaderboard, "leaderboard", None)  # an AutoMLResult, or the rows
        rows = list(leaderboard) if rows is None else list(rows)

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    except OSError as e:
        raise CalibrationFileError(f"cannot create {out}: {e}") from e
    try:
        model_info = None
        if model is not None:
            model_info = _model_yaml(calib.error_model, save_model(model, tmp / MODEL_FILE))
            table = calib.model_table
            if table is not None:
                tpath = tmp / TABLE_FILE
                table.save(tpath)
                model_info["table"] = _table_yaml(table, sha256_file(tpath))
            if calib.support is not None:
                spath = tmp / SUPPORT_FILE
                calib.support.save(spath)
                model_info["support"] = {"file": SUPPORT_FILE, "sha256": sha256_file(spath),
                                         "format": "npz (library units: mm, rad)",
                                         **calib.support.describe()}
        lb_name = None
        if rows is not None:
            write_leaderboard_csv(rows, tmp / LEADERBOARD_FILE, units="m")
            lb_name = LEADERBOARD_FILE
        created = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        doc = _to_yaml_dict(calib, created, model_info, lb_name)
        _write_yaml(tmp / CALIBRATION_YAML, doc)
        fsync_dir(tmp)
        if out.exists():
            old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(out, old)
            try:
                os.rename(tmp, out)
            except BaseException:
                os.rename(old, out)
                raise
            fsync_dir(out.parent)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
        fsync_dir(out.parent)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, OSError):
            raise CalibrationFileError(f"cannot write {out}: {e}") from e
        raise
    calib.created = created
    calib.software_version = __version__
    calib.path = str(out)
    if calib.error_model is not None and model_info is not None:
        calib.error_model.sha256 = model_info["sha256"]
        calib.error_model.file = MODEL_FILE
    calib.leaderboard_file = lb_name
    return out


def _write_yaml(path: Path, doc: dict) -> None:
    text = ("# iabc_ros calibration. Lengths in metres, angles in radians (SI); see the\n"
            "# project docs for the schema. Do not edit: the error model is bound by sha256.\n"
            + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100))
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


# --------------------------------------------------------------------------------------
# Load
# --------------------------------------------------------------------------------------
_MISSING = object()


def _get(d: Any, key: str, default: Any = _MISSING) -> Any:
    cur = d
    for part in key.split("."):
        if not isinstance(cur, dict) or part not in cur:
            if default is not _MISSING:
                return default
            raise CalibrationFileError(f"{CALIBRATION_YAML}: missing key '{key}'")
        cur = cur[part]
    return cur


def _num(d: Any, key: str, optional: bool = False) -> "float | None":
    v = _get(d, key, None if optional else _MISSING)
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CalibrationFileError(f"{CALIBRATION_YAML}: '{key}' must be a number, got {v!r}")
    return float(v)


def _vec(d: Any, key: str, n: int) -> np.ndarray:
    v = _get(d, key)
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (n,) or not np.all(np.isfinite(a)):
        raise CalibrationFileError(f"{CALIBRATION_YAML}: '{key}' must be {n} finite numbers")
    return a


def _parse_hand_eye(doc: dict, key: str) -> tuple[HandEye, "HandEye | None"]:
    t = _vec(doc, f"{key}.translation_m", 3) * 1000.0
    a = _vec(doc, f"{key}.euler_xyz_rad", 3)
    he = HandEye(t, a)
    R = euler_xyz_to_matrix(a)
    M = _get(doc, f"{key}.matrix", None)
    if M is not None:
        try:
            M = np.asarray(M, dtype=np.float64)
        except (TypeError, ValueError):
            M = None
        if M is None or M.shape != (4, 4):
            raise CalibrationFileError(f"{CALIBRATION_YAML}: '{key}.matrix' must be 4x4 numbers")
        if (np.max(np.abs(M[:3, :3] - R)) > 1e-9 or np.max(np.abs(M[:3, 3] - t / 1000.0)) > 1e-12
                or np.max(np.abs(M[3] - [0, 0, 0, 1])) > 0):
            raise CalibrationFileError(f"{CALIBRATION_YAML}: '{key}.matrix' disagrees with "
                                       "translation_m / euler_xyz_rad (edited by hand?)")
    q = _get(doc, f"{key}.quaternion_xyzw", None)
    if q is not None:
        qa = _vec(doc, f"{key}.quaternion_xyzw", 4)
        if np.linalg.norm(qa) == 0 or np.max(np.abs(quaternion_xyzw_to_matrix(qa) - R)) > 1e-9:
            raise CalibrationFileError(f"{CALIBRATION_YAML}: '{key}.quaternion_xyzw' disagrees "
                                       "with euler_xyz_rad (edited by hand?)")
    std = _get(doc, f"{key}.std_errors", None)
    he_std = None
    if std is not None:
        he_std = HandEye(_vec(doc, f"{key}.std_errors.translation_m", 3) * 1000.0,
                         _vec(doc, f"{key}.std_errors.euler_xyz_rad", 3))
    return he, he_std


def _mm(v: "float | None") -> "float | None":
    return None if v is None else v * 1000.0


def load_calibration(cal_dir: "str | os.PathLike", load_model: "bool | str" = True) -> Calibration:
    """Read a calibration directory (see module docstring).

    Args:
        cal_dir: the directory written by :func:`save_calibration`.
        load_model: True: also verify and load the error model; False: ``model`` is None
            but ``error_model`` still describes it; ``"lazy"``: check the model file's sha256
            and load the table now, deserialise the model only when ``get_model()`` is
            called (the tabulated compensation never calls it, so skops and scikit-learn
            are not imported).
    Raises:
        CalibrationFileError with a one-line reason.
    """
    d = Path(cal_dir)
    if not d.exists():
        raise CalibrationFileError(f"calibration directory not found: {d}")
    if not d.is_dir():
        raise CalibrationFileError(f"not a calibration directory: {d}")
    ypath = d / CALIBRATION_YAML
    if not ypath.is_file():
        raise CalibrationFileError(f"{ypath} is missing")
    try:
        text = ypath.read_text(encoding="utf-8")
        doc = yamlio.safe_load(text)
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationFileError(f"cannot read {ypath}: {e}") from e
    except yaml.YAMLError as e:
        where = getattr(e, "problem_mark", None)
        at = f" (line {where.line + 1})" if where is not None else ""
        raise CalibrationFileError(f"{ypath} is not valid YAML (truncated?){at}") from e
    if not isinstance(doc, dict):
        raise CalibrationFileError(f"{ypath} is empty or not a mapping (truncated?)")

    sv = _get(doc, "schema_version")
    if isinstance(sv, bool) or not isinstance(sv, int) or sv < 1:
        raise CalibrationFileError(f"{CALIBRATION_YAML}: invalid schema_version {sv!r}")
    if sv > SCHEMA_VERSION:
        raise CalibrationFileError(f"{CALIBRATION_YAML} was written by a newer iabc_ros "
                                   f"(schema_version {sv} > {SCHEMA_VERSION}); upgrade iabc_ros")

    he, he_std = _parse_hand_eye(doc, "hand_eye.final")
    trad, trad_std = _parse_hand_eye(doc, "hand_eye.traditional")
    radius = _num(doc, "artifact.radius_m") * 1000.0
    center = _vec(doc, "artifact.center_m", 3) * 1000.0
    emitter_z = _num(doc, "sensor.emitter_z_m") * 1000.0

    iters = []
    raw_iters = _get(doc, "iterations")
    if not isinstance(raw_iters, list):
        raise CalibrationFileError(f"{CALIBRATION_YAML}: 'iterations' must be a list")
    for i, it in enumerate(raw_iters):
        if not isinstance(it, dict):
            raise CalibrationFileError(f"{CALIBRATION_YAML}: iterations[{i}] must be a mapping")
        key = f"iterations[{i}]"
        try:
            ihe = HandEye(_vec(it, "hand_eye.translation_m", 3) * 1000.0,
                          _vec(it, "hand_eye.euler_xyz_rad", 3))
            iters.append(IterationRecord(
                iteration=int(_num(it, "iteration")), rmse=_num(it, "rmse_m") * 1000.0,
                hand_eye=ihe, model_name=it.get("model"),
                cv_rmse=_mm(_num(it, "cv_rmse_m", optional=True)),
                n_points=None if it.get("n_points") is None else int(it["n_points"]),
                time_s=_num(it, "time_s", optional=True), note=str(it.get("note") or ""),
                extra=dict(it.get("extra") or {})))
        except CalibrationFileError as e:
            raise CalibrationFileError(str(e).replace(f"{CALIBRATION_YAML}: '",
                                                      f"{CALIBRATION_YAML}: '{key}.")) from None

    src = _get(doc, "source", {}) or {}
    if not isinstance(src, dict):
        raise CalibrationFileError(f"{CALIBRATION_YAML}: 'source' must be a mapping")
    source = SourceInfo(
        bags=list(src.get("bags") or []),
        bag_metadata_sha256=list(src.get("bag_metadata_sha256") or []),
        profile_topic=src.get("profile_topic", "/lds/profile"),
        encoder_topic=src.get("encoder_topic", "/axes/joint_states"),
        axis_names=list(src.get("axis_names") or ["x", "y", "z"]),
        n_profiles=src.get("n_profiles"), n_points=src.get("n_points"),
        extra=dict(src.get("extra") or {}))

    em = _get(doc, "error_model")
    info = None
    if em is not None:
        info = _parse_model_info(em)

    calib = Calibration(
        hand_eye=he, traditional=trad, sphere_radius=radius, sphere_center=center,
        emitter_z=emitter_z, hand_eye_std=he_std, traditional_std=trad_std,
        rmse_traditional=_mm(_num(doc, "rmse.traditional_m", optional=True)),
        rmse_final=_mm(_num(doc, "rmse.final_m", optional=True)),
        iterations=iters, time_offset_s=_num(doc, "time_offset_s"), source=source,
        error_model=info, model=None, leaderboard_file=doc.get("leaderboard"),
        created=doc.get("created"), software_version=_get(doc, "software.version", None),
        path=str(d.absolute()))
    frames = doc.get("frames") if isinstance(doc.get("frames"), dict) else {}
    calib.frames = {k: str(frames.get(k) or v) for k, v in DEFAULT_FRAMES.items()}
    if info is not None and load_model == "lazy":
        path = _bound_file(d, info.file, info.sha256, "error_model.file", "model file")
        calib.model_loader = functools.partial(load_model_file, path, info.sha256)
    elif info is not None and load_model:
        calib.model = _load_model(d, info)
    if info is not None and load_model:
        tinfo = em.get("table") if isinstance(em, dict) else None
        if tinfo is not None:
            table = _load_table(d, tinfo)
            want = np.array([info.trained_ranges[n] for n in FEATURE_NAMES], dtype=np.float64)
            have = np.column_stack([table.lo, table.hi])
            widened = ~(want[:, 1] > want[:, 0])   # tabulate_model widens a degenerate range
            bad = np.abs(have - want) > 1e-9 * np.maximum(1.0, np.abs(want))
            bad[widened, 1] = False
            if np.any(bad):
                raise CalibrationFileError(f"model table {d / TABLE_FILE}: its grid does not span "
                                           "the trained ranges of calibration.yaml")
            calib.model_table = table
    if info is not None and isinstance(em, dict) and isinstance(em.get("support"), dict):
        sinfo = em["support"]
        spath = _bound_file(d, str(sinfo.get("file") or ""), str(sinfo.get("sha256") or ""),
                            "error_model.support.file", "feature support")
        try:
            calib.support = FeatureSupport.load(spath)
        except CalibrationError as e:
            raise CalibrationFileError(str(e)) from None
    return calib


def _parse_model_info(em: Any) -> ErrorModelInfo:
    if not isinstance(em, dict):
        raise CalibrationFileError(f"{CALIBRATION_YAML}: 'error_model' must be a mapping or null")
    fmt = _get(em, "format", "skops")
    if fmt != "skops":
        raise CalibrationFileError(f"{CALIBRATION_YAML}: unsupported error_model.format {fmt!r}")
    for k in ("file", "sha256", "kind"):
        if not isinstance(em.get(k), str) or not em.get(k):
            raise CalibrationFileError(f"{CALIBRATION_YAML}: missing key 'error_model.{k}'")
    feats = em.get("features")
    names = [f.get("name") if isinstance(f, dict) else f for f in (feats or [])]
    if names != list(FEATURE_NAMES):
        raise CalibrationFileError(f"{CALIBRATION_YAML}: error_model.features must be "
                                   f"{list(FEATURE_NAMES)}, got {names}")
    ranges = {}
    for name, unit in zip(FEATURE_NAMES, FEATURE_UNITS):
        r = _get(em, f"trained_ranges.{name}", None)
        if not isinstance(r, dict):
            raise CalibrationFileError(f"{CALIBRATION_YAML}: missing key "
                                       f"'error_model.trained_ranges.{name}'")
        if unit == "mm":
            lo, hi = _num(r, "min_m") * 1000.0, _num(r, "max_m") * 1000.0
        else:
            lo, hi = _num(r, "min_rad"), _num(r, "max_rad")
        ranges[name] = (lo, hi)
    return ErrorModelInfo(
        kind=em["kind"], name=str(em.get("name") or ""), trained_ranges=ranges,
        policy=str(em.get("policy", "clip")),
        support_policy=str(em.get("support_policy") or "profile"),
        max_angle=_num(em, "max_angle_rad", optional=True),
        file=em["file"], sha256=em["sha256"].lower(), format="skops",
        params=dict(em.get("params") or {}))


def _load_table(d: Path, tinfo: Any) -> Any:
    if not isinstance(tinfo, dict):
        raise CalibrationFileError(f"{CALIBRATION_YAML}: 'error_model.table' must be a mapping")
    name, sha = tinfo.get("file"), tinfo.get("sha256")
    if not isinstance(name, str) or not isinstance(sha, str) or not name or not sha:
        raise CalibrationFileError(f"{CALIBRATION_YAML}: 'error_model.table' needs file and sha256")
    tpath = _bound_file(d, name, sha, "error_model.table.file", "model table")
    try:
        table = ModelTable.load(tpath)
    except TableError as e:
        raise CalibrationFileError(str(e)) from None
    shape = tinfo.get("shape")
    if shape is not None and [int(v) for v in shape] != list(table.shape):
        raise CalibrationFileError(f"model table {tpath}: shape {list(table.shape)} differs from "
                                   f"calibration.yaml {shape}")
    err = tinfo.get("error_vs_model")
    if isinstance(err, dict):
        table.info["error"] = {(k[:-2] + "_mm" if k.endswith("_m") else k):
                               (float(v) * 1000.0 if k.endswith("_m") and v is not None else v)
                               for k, v in err.items()}
    return table


def _bound_file(d: Path, name: str, sha: str, key: str, what: str) -> Path:
    """``d / name`` after the checks that bind a file to calibration.yaml: a plain file name
    inside the directory, present, with the recorded sha256."""
    if os.path.basename(name) != name or name in ("", ".", ".."):
        raise CalibrationFileError(f"{key} must be a file name inside the calibration "
                                   f"directory, got {name!r}")
    path = d / name
    if not path.is_file():
        raise CalibrationFileError(f"{what} missing: {path}")
    actual = sha256_file(path)
    if actual != sha.lower():
        raise CalibrationFileError(f"{what} was modified (sha256 {actual[:12]}... does not "
                                   f"match calibration.yaml {sha.lower()[:12]}...): {path}")
    return path


def _load_model(d: Path, info: ErrorModelInfo) -> Any:
    return load_model_file(_bound_file(d, info.file, info.sha256, "error_model.file", "model file"),
                      info.sha256)
