"""Draw the control diagram in the README (the paper's Fig. 2 for this codebase).

    python docs/control_diagram.py                       # writes docs/control_diagram.svg
    python docs/control_diagram.py --out /tmp/diagram.png

Only matplotlib; the SVG keeps its text as text and carries no date, so reruns give the same file.
"""

from __future__ import annotations

import argparse
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyBboxPatch  # noqa: E402

BLUE, MAGENTA, GREY, GREEN = "#2b6cb0", "#b83280", "#4a5568", "#2f855a"
LEARNED, VENDOR = "#ebf4ff", "#f7fafc"


def box(ax, x, y, w, h, text, face, edge=GREY, size=9.5):
    ax.add_patch(FancyBboxPatch((x - w / 2, y - h / 2), w, h, boxstyle="round,pad=0.02,rounding_size=0.08",
                                fc=face, ec=edge, lw=1.2))
    ax.text(x, y, text, ha="center", va="center", fontsize=size, color="#1a202c", linespacing=1.35)


def arrow(ax, xy0, xy1, text=None, color=GREY, text_xy=None, ha="center", va="bottom", ls="-"):
    ax.annotate("", xy=xy1, xytext=xy0,
                arrowprops=dict(arrowstyle="-|>", color=color, lw=1.3, ls=ls, shrinkA=0, shrinkB=0))
    if text:
        tx, ty = text_xy or ((xy0[0] + xy1[0]) / 2, (xy0[1] + xy1[1]) / 2 + 0.08)
        ax.text(tx, ty, text, ha=ha, va=va, fontsize=9.5, color=color)


def line(ax, pts, color=GREY, ls="-"):
    xs, ys = zip(*pts)
    ax.plot(xs, ys, color=color, lw=1.3, ls=ls, solid_capstyle="butt")


def draw(path: str) -> None:
    plt.rcParams.update({"svg.fonttype": "none", "svg.hashsalt": "srcp_jax", "font.family": "DejaVu Sans"})
    fig, ax = plt.subplots(figsize=(12.0, 3.6))
    ax.set_xlim(0, 12.0)
    ax.set_ylim(0, 3.6)
    ax.axis("off")

    y = 1.95
    # the two loops
    ax.add_patch(FancyBboxPatch((1.15, 0.95), 6.45, 2.2, boxstyle="round,pad=0,rounding_size=0.12",
                                fc="none", ec=BLUE, lw=1.0, ls=(0, (4, 3))))
    ax.text(1.25, 3.05, "learned outer loop, 20 Hz (srcp_jax.mdp, srcp_jax.policy)", fontsize=9, color=BLUE,
            va="top")
    ax.add_patch(FancyBboxPatch((8.55, 0.95), 3.4, 2.2, boxstyle="round,pad=0,rounding_size=0.12",
                                fc="none", ec=GREY, lw=1.0, ls=(0, (4, 3))))
    ax.text(8.65, 3.05, "vendor inner loop, 1 kHz", fontsize=9, color=GREY, va="top")

    ax.text(0.5, y + 0.02, "reference\n$q_r, \\dot q_r$", ha="center", va="center", fontsize=9.5, color=BLUE)
    box(ax, 1.95, y, 1.3, 0.95, "state $s(t)$\n(C) Eq. 1", LEARNED)
    box(ax, 3.55, y, 1.4, 0.95, "policy $\\pi(a|s)$\nBeta, SAC", LEARNED)
    box(ax, 5.2, y, 1.5, 0.95, "scale to $\\pm a_{max}$\n4 Hz low-pass", LEARNED)
    ax.add_patch(plt.Circle((6.35, y), 0.17, fc="white", ec=GREY, lw=1.2))
    ax.text(6.35, y - 0.01, "+", ha="center", va="center", fontsize=12, color=GREY)
    box(ax, 7.05, y, 0.8, 0.95, "clip to\nlimits", LEARNED, size=9)
    box(ax, 9.45, y, 1.45, 0.95, "ID feed-forward\n+ PD (vendor)", VENDOR)
    box(ax, 11.2, y, 1.3, 0.95, "flexible-joint\narm (SEAs)", VENDOR)

    arrow(ax, (0.9, y), (1.3, y))
    arrow(ax, (2.6, y), (2.85, y))
    arrow(ax, (4.25, y), (4.45, y), "$a$", text_xy=(4.35, y + 0.1))
    arrow(ax, (5.95, y), (6.18, y))
    arrow(ax, (6.52, y), (6.65, y))
    arrow(ax, (7.45, y), (8.725, y), "$q_f, \\dot q_f$", color=MAGENTA, text_xy=(8.07, y + 0.1))
    arrow(ax, (10.175, y), (10.55, y), "$u$", text_xy=(10.36, y + 0.1))
    # the next reference point into the sum
    line(ax, [(0.5, y + 0.42), (0.5, 3.3), (6.35, 3.3)], color=BLUE)
    arrow(ax, (6.35, 3.3), (6.35, y + 0.17), color=BLUE)
    ax.text(6.45, 2.62, "$q_r(t{+}1)$", fontsize=9.5, color=BLUE, va="center")
    # encoder feedback: to the state and to the vendor PD
    line(ax, [(11.2, y - 0.475), (11.2, 0.55), (1.95, 0.55)], color=GREEN)
    arrow(ax, (1.95, 0.55), (1.95, y - 0.475), color=GREEN)
    arrow(ax, (9.45, 0.55), (9.45, y - 0.475), color=GREEN)
    ax.text(6.0, 0.38, "encoders $p_o = [q, \\dot q]$ (feedback $e = p_o - p_r$)", ha="center", va="center",
            fontsize=9.5, color=GREEN)

    fig.savefig(path, bbox_inches="tight", pad_inches=0.05, metadata={"Date": None} if path.endswith(".svg") else None,
                dpi=150)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "control_diagram.svg"))
    draw(ap.parse_args().out)


if __name__ == "__main__":
    main()
