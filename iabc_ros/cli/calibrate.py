"""``iabc calibrate BAG ... --sphere-radius R --out DIR``: IABC on recorded sphere scans.

The flags are the settings schema's (:mod:`iabc_ros.app.settings`); the work is
:mod:`iabc_ros.app.calibrate`'s, the same as the calibration node's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..app.calibrate import run_calibration, save_outcome
from ..app.inputs import load_cell_points
from ..app.settings import CalibrationSettings, input_kwargs, values_from_args
from ..core.errors import IabcError
from ..quality.coverage import attach_coverage, coverage_summary_line
from ..quality.report import write_report
from ..quality.residuals import write_residuals_from_points

__all__ = ["cmd_calibrate", "calibrate_bags", "settings_from_args"]

M = 1000.0  # metres -> mm


def _check_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not overwrite:
        raise IabcError(f"{out} exists; choose another --out or pass --overwrite")


def calibrate_bags(bags, settings, *, input_kwargs: dict, out: Path, overwrite: bool = False,
                   progress=None, write_report: bool = True):
    """Read bags → IABC → calibration directory. Returns (outcome, path)."""
    settings.validate()
    _check_out_dir(out, overwrite)
    for b in bags:
        if not Path(b).exists():
            raise IabcError(f"bag {b} does not exist")
    bag_progress = getattr(progress, "bag", None)
    points, report = load_cell_points(bags, progress=bag_progress, **input_kwargs)
    if progress:
        progress("synchronise", 1.0, points.summary())
    settings.time_offset_s = input_kwargs.get("time_offset_s", 0.0)
    source = {"bags": [str(b) for b in bags], "profile_topic": input_kwargs["profile_topic"],
              "encoder_topic": input_kwargs["encoder_topic"], "axis_names": list(input_kwargs["axis_names"])}
    outcome = run_calibration(points, settings, progress=progress, source=source)
    attach_coverage(outcome, points)        # the verdict on its own points, into the YAML
    path = save_outcome(outcome, out, overwrite=overwrite)
    if write_report:
        _write_report_files(path, points, outcome, progress)
    return outcome, path


def _write_report_files(path: Path, points, outcome, progress) -> None:
    """Residual sample + HTML report beside the calibration; failures only warn."""
    try:
        write_residuals_from_points(path, points, outcome)
        write_report(path)
    except Exception as exc:  # the calibration itself is complete and saved
        print(f"iabc: warning: report not written: {exc}", file=sys.stderr)


def settings_from_args(args: argparse.Namespace) -> CalibrationSettings:
    """The :class:`CalibrationSettings` of ``iabc calibrate``'s flags."""
    return CalibrationSettings.from_values(values_from_args(args, "calibrate"))


def _print_calibration_summary(outcome, path: Path) -> None:
    s = outcome.summary
    f, t = s["final"], s["traditional"]
    print(f"calibration written to {path}")
    print(f"  points: {s['n_points']} ({s['n_points_used']} used), best iteration {s['best_iteration']}, "
          f"model {s['best_model'] or 'none'}, {s['stop_reason']}, {s['time_s']:.1f} s")
    print(f"  sphere RMSE: traditional {s['rmse_traditional_m'] * 1e6:.2f} um, "
          f"IABC {s['rmse_final_m'] * 1e6:.2f} um (ratio {s['rmse_ratio']:.3f})")
    for name, d in (("IABC", f), ("traditional", t)):
        tr = ", ".join(f"{v:.7f}" for v in d["translation_m"])
        an = ", ".join(f"{v:.6f}" for v in d["euler_xyz_rad"])
        print(f"  tool_T_lds ({name}): t = [{tr}] m, xyz euler = [{an}] rad")
    if "std_translation_m" in f:
        print("  std errors (IABC): t = [" + ", ".join(f"{v * 1e6:.3f}" for v in f["std_translation_m"])
              + "] um, angles = [" + ", ".join(f"{v * 1e6:.2f}" for v in f["std_euler_xyz_rad"]) + "] urad")
    if s.get("rmse_heldout_final_m") is not None:
        print(f"  held-out sphere RMSE (profile blocks not trained on): traditional "
              f"{s['rmse_heldout_traditional_m'] * 1e6:.2f} um, IABC {s['rmse_heldout_final_m'] * 1e6:.2f} um")
    if s.get("expected_uncertainty_m"):
        e = s["expected_uncertainty_m"]
        print(f"  expected compensation uncertainty: {e['rmse_m'] * 1e6:.2f} um RMS ({e['source']}; "
              f"spread over the CV folds ({e['folds']}) +-{e['spread_m'] * 1e6:.2f} um)"
              + (f"; {e['region_rmse_m'] * 1e6:.2f} um where the line's thirds are extrapolated"
                 if e.get("region_rmse_m") else ""))
    rh = s.get("region_holdout") or {}
    if rh.get("rule"):
        occ = rh.get("x_alpha_occupancy")
        why = (f" (x_s x alpha {100 * occ:.0f} % of the coverage bins: "
               + ("the region holdout decides among the CV's best" if rh["rule"] == "decide"
                  else "it only vetoes models that extrapolate badly") + ")") if occ is not None else ""
        print(f"  model choice: region holdout '{rh['rule']}'{why}")
    if s.get("support"):
        sp = s["support"]
        print(f"  model support: {100 * sp['occupied_fraction']:.0f} % of the {'x'.join(map(str, sp['bins']))} "
              f"feature cells (x_s, d_SZ, alpha, beta) hold its data; outside it: policy "
              f"'{sp['policy']}'; {s.get('n_trimmed', 0)} training targets trimmed as outliers")
    uf = s.get("unseen_fill")
    if uf and uf.get("of"):  # the line fill ran ('line' and 'layers')
        head = f"  table near normal incidence (|alpha| <= {uf['alpha_max']:g} rad): "
        if not uf["cells"]:
            print(head + f"the scan showed all {uf['of']} (x_s, alpha) cells")
        else:
            # more than a quarter unseen: arcs alone, the crown under a few places of the line
            hint = (" (sweeps along the line show them: iabc plan-path)"
                    if uf["cells"] > uf["of"] / 4 else "")
            print(head + f"{uf['cells']} of {uf['of']} (x_s, alpha) cells the scan did not show "
                         f"take their values along the line from the cells it showed{hint}")
        bl = uf.get("between_layers")
        if bl:
            print(f"  table between the scan's depth layers: {bl['nodes']} of {bl['of']} nodes "
                  f"interpolated along d_SZ (gaps up to {bl['max_gap_m'] * 1e3:g} mm)")
    cov = s.get("coverage")
    if cov:
        print(f"  {coverage_summary_line(cov)}")
        for r in cov["reasons"]:
            print(f"    - {r}")
    if s.get("time_offset_estimated"):
        print(f"  time offset: {s['time_offset_s'] * 1e3:+.4f} ms +- {s['time_offset_std_s'] * 1e6:.2f} us "
              "(estimated; tool position at profile stamp + offset, stored in calibration.yaml)")
    elif s.get("time_offset_warning"):
        print(f"  WARNING: {s['time_offset_warning']}; calibrated with the fixed time offset "
              f"{s['time_offset_s'] * 1e3:+.4f} ms", file=sys.stderr)
    if s.get("ill_conditioned"):
        print("  WARNING: the scan is ill-conditioned for Kernel 1; see calibration.yaml", file=sys.stderr)


def cmd_calibrate(args, progress) -> int:
    settings = settings_from_args(args)
    outcome, path = calibrate_bags(args.bags, settings, input_kwargs=input_kwargs(args), out=args.out,
                                   overwrite=args.overwrite, progress=progress)
    _print_calibration_summary(outcome, path)
    return 0
