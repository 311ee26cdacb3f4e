"""Regenerate the README pictures: python docs/make_figures.py (needs matplotlib)."""

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from cordex_warp.hands import load_hand
from cordex_warp.objects import CATEGORIES, generate_object

HERE = os.path.dirname(os.path.abspath(__file__))
LIGHT = np.array([0.4, -0.6, 0.7]) / np.linalg.norm([0.4, -0.6, 0.7])


def draw_mesh(ax, v, f, colors, highlight=None):
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    shade = 0.45 + 0.55 * np.clip(n @ LIGHT, 0, 1)
    c = np.clip(colors * shade[:, None], 0, 1)
    if highlight is not None:
        c[highlight] = c[highlight] * 0.3 + np.array([0.1, 0.9, 0.2]) * 0.7
    ax.add_collection3d(Poly3DCollection(tri, facecolors=c, edgecolors="none"))
    lo, hi = v.min(0), v.max(0)
    mid, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(mid[0] - r, mid[0] + r)
    ax.set_ylim(mid[1] - r, mid[1] + r)
    ax.set_zlim(mid[2] - r, mid[2] + r)
    ax.set_box_aspect((1, 1, 1))
    ax.set_axis_off()


def objects_figure(path):
    fig = plt.figure(figsize=(15, 9))
    for k, c in enumerate(CATEGORIES):
        for j in range(2):
            a = generate_object(c, seed=0, index=j)
            ax = fig.add_subplot(3, 6, 2 * k + j + 1, projection="3d")
            ax.view_init(elev=18, azim=-60)
            draw_mesh(ax, a.vertices, a.faces, a.face_colors)
            if j == 0:
                ax.set_title(f"{c}: {', '.join(a.functional_regions + a.avoid_regions)}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


def hands_figure(path):
    fig = plt.figure(figsize=(10, 5))
    for k, name in enumerate(("shadow", "inspire")):
        h = load_hand(name)
        q = np.clip(h.open_pose + 0.5 * h.close_direction, h.lower, h.upper)[None]
        R, P = h.fk_numpy(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), q)
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.view_init(elev=12, azim=-50)
        for g in h.geoms:
            Rl, pl = R[0, g.link], P[0, g.link]
            c = Rl @ g.pose.p + pl
            if g.kind == "capsule":
                ax_ = Rl @ g.pose.R[:, 2]
                a, b = c - ax_ * g.size[1], c + ax_ * g.size[1]
                ax.plot(*np.stack([a, b]).T, lw=g.size[0] * 900, color="0.55", solid_capstyle="round")
            elif g.kind == "box":
                corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * g.size
                w = (corners @ g.pose.R.T + g.pose.p) @ Rl.T + pl
                quads = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
                ax.add_collection3d(Poly3DCollection([w[qd] for qd in quads], facecolors="0.7", edgecolors="0.4", alpha=0.5))
        x, _ = h.points_numpy(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), q, "contact")
        ax.scatter(*x[0].T, s=4, c="tab:red")
        t, _ = h.points_numpy(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), q, "fingertip")
        ax.scatter(*t[0].T, s=25, c="tab:blue")
        ax.set_xlim(-0.08, 0.12)
        ax.set_ylim(-0.15, 0.05)
        ax.set_zlim(0, 0.2)
        ax.set_box_aspect((1, 1, 1))
        ax.set_axis_off()
        ax.set_title(f"{name}: {h.dof} DoF, contact candidates (red), fingertips (blue)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


if __name__ == "__main__":
    objects_figure(os.path.join(HERE, "objects.png"))
    hands_figure(os.path.join(HERE, "hands.png"))
