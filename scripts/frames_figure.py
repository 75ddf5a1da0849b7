"""Draw docs/frames.svg: the cell's frames (base, tool, lds, workpiece), the laser plane, the
emission point and the direction of each transform, as README.md explains them.

    .venv/bin/python scripts/frames_figure.py [docs/frames.svg]

A side view (the base's XZ plane, Y into the page), schematic: lengths are not to scale.
The footer records the date, the commit and the machine it was drawn on.
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, FancyArrowPatch, Polygon, Rectangle  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
RED, BLUE, GREEN, GREY, ORANGE = "#c0392b", "#1f4e9c", "#2e7d32", "#555555", "#d35400"


def _commit() -> str:
    try:
        out = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--",
                                "scripts/frames_figure.py"],
                               capture_output=True, text=True).stdout.strip()
        return out + (" + uncommitted changes of this script" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()}"


def _frame(ax, o, name, colour, note, dx=(12, 0), dz=(0, 12), label_at=(2, -5), ha="left"):
    """Axes X (right) and Z (up) of a frame at ``o``; Y is into the page (a cross)."""
    for d, axis in ((dx, "X"), (dz, "Z")):
        ax.add_patch(FancyArrowPatch(o, (o[0] + d[0], o[1] + d[1]), arrowstyle="-|>",
                                     mutation_scale=12, lw=1.8, color=colour))
        ax.text(o[0] + d[0] * 1.12, o[1] + d[1] * 1.12, axis, color=colour, fontsize=8,
                ha="center", va="center")
    ax.plot(*o, marker="x", ms=6, color=colour, mew=1.5)  # Y into the page
    ax.text(o[0] + label_at[0], o[1] + label_at[1], f"{name}\n{note}", color=colour,
            fontsize=8.5, ha=ha, va="top", fontweight="bold", linespacing=1.25)


def _arrow(ax, a, b, text, colour, rad=0.0, text_at=None, style="-|>", ls="-"):
    ax.add_patch(FancyArrowPatch(a, b, arrowstyle=style, mutation_scale=14, lw=1.4,
                                 color=colour, linestyle=ls,
                                 connectionstyle=f"arc3,rad={rad}"))
    if text:
        x, y = text_at or ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)
        ax.text(x, y, text, color=colour, fontsize=8, ha="left", va="center",
                linespacing=1.3, bbox=dict(fc="white", ec="none", alpha=0.85, pad=1.5))


def draw(path: str) -> None:
    fig, ax = plt.subplots(figsize=(8.4, 9.4))
    ax.set_aspect("equal")
    ax.set_xlim(-78, 82)
    ax.set_ylim(-36, 138)
    ax.axis("off")
    r = 12.0  # calibration sphere
    base = np.array([0.0, 0.0])
    lds = np.array([-4.0, 26.0])   # the measuring range's middle: z_s = 0
    emit = lds + (0.0, 48.0)       # L_S = (0, 0, z_L) (schematic scale)
    tool = np.array([-4.0, 118.0])

    # the sphere, centred at sphere_center (default: the workpiece origin)
    ax.add_patch(Circle(base, r, fc="#ececec", ec=GREY, lw=1.2))
    ax.text(0, -r - 4, "calibration sphere: its centre is at sphere_center in base = "
            "workpiece\n(default: the origin; only t - c is observable from a sphere)",
            fontsize=7.5, color=GREY, ha="center", va="top")

    # sensor housing around the emission point, on the tool flange
    ax.add_patch(Rectangle((emit[0] - 10, emit[1] - 4), 20, 24, fc="#fdecea", ec=RED, lw=1))
    ax.plot([tool[0], tool[0]], [tool[1] - 2, emit[1] + 20], color=GREY, lw=4, alpha=0.4,
            solid_capstyle="butt")

    # laser fan in the sensor's XZ plane: rays from the emission point to the sphere
    hits = [base + r * np.array([np.cos(t), np.sin(t)]) for t in np.radians((132.0, 58.0))]
    ax.add_patch(Polygon([emit, *hits], closed=True, fc=RED, alpha=0.14, ec="none"))
    for h in hits:
        ax.plot([emit[0], h[0]], [emit[1], h[1]], color=RED, lw=0.8, alpha=0.8)
    a0, a1 = (np.arctan2(h[1], h[0]) for h in hits)
    ang = np.linspace(a0, a1, 40)
    ax.plot(r * np.cos(ang), r * np.sin(ang), color=RED, lw=3.2)  # the measured profile
    ax.text(12, 34, "laser plane = the X_S Z_S plane (y_S = 0)\nprofile points "
            "P_S = (x_s, 0, z_s), measured\naround z_s = 0 (d_SZ = z_L - z_s)",
            color=RED, fontsize=8, va="center")
    ax.plot(*emit, marker="*", ms=14, color=ORANGE, mec="black", mew=0.5, zorder=5)
    ax.text(12, emit[1] + 4, "virtual emission point of the fan\nL_S = (0, 0, z_L), "
            "z_L = 80 mm (LJ-V7060;\nparameter emitter_z)", color=ORANGE, fontsize=8,
            va="center", fontweight="bold")

    _frame(ax, base, "base = workpiece", BLUE,
           "W = B (DESIGN §1):\nbase -> workpiece is the\nidentity on /tf_static;\n"
           "/iabc/points are in workpiece", dx=(18, 0), dz=(0, 15), label_at=(22, 2))
    _frame(ax, tool, "tool", GREEN, "at the axis readings p_T,\nparallel to base",
           dx=(10, 0), dz=(0, 10), label_at=(-6, 5), ha="right")
    _frame(ax, lds, "lds (sensor frame S)", RED, "the profiles' frame_id;\n"
           "Z_S points to the window", dx=(9, 0), dz=(0, 9), label_at=(-10, 5), ha="right")

    # the transforms as TF names them: parent -> child maps child coordinates into parent
    _arrow(ax, base + (-12, 4), tool + (-6, -9), "base -> tool: p_T = (x, y, z),\n"
           "the axes' JointState: the\nmachine's TF (robot_state_\npublisher), not "
           "iabc_ros", GREY, rad=-0.35, text_at=(-77, 62), ls="--")
    _arrow(ax, tool + (3, -3), lds + (3, 2), "", GREEN, rad=-0.55)
    ax.text(24, 110, "tool -> lds: the hand-eye tool_T_lds,\np_tool = t + Rx(a) Ry(b) Rz(c) "
            "p_lds;\non /tf_static and ~/hand_eye: the\ntraditional hand-eye (valid for "
            "raw,\nuncompensated points)", color=GREEN, fontsize=8, va="center",
            fontweight="bold")
    ax.text(-77, -26, "A measured point in the workpiece frame: P_W = p_T + t + R (x_s, 0, z_s)."
            "\nEvery transform maps the child's coordinates into the parent's (TF: "
            "header.frame_id = parent,\nchild_frame_id = child). Frame names: the node "
            "parameters base_frame, tool_frame,\nsensor_frame, workpiece_frame. Side view, "
            "Y into the page (x marks); not to scale.", fontsize=7.5, va="top")
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")
    fig.text(0.01, 0.004, f"docs/frames.svg, drawn by scripts/frames_figure.py on {stamp}, "
             f"commit {_commit()}, {_machine()}", fontsize=6, color=GREY)
    plt.rcParams["svg.hashsalt"] = "iabc_ros"
    fig.savefig(path, format=os.path.splitext(path)[1][1:] or "svg", bbox_inches="tight",
                metadata={"Date": None} if path.endswith(".svg") else None)
    plt.close(fig)


if __name__ == "__main__":
    draw(sys.argv[1] if len(sys.argv) > 1 else os.path.join(ROOT, "docs", "frames.svg"))
