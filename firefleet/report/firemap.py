"""The fire map: the raster at one moment with a colour legend, a scale bar and the time.

Colours: burning cells by normalised intensity (colour bar), unburnt vegetation green (darker
= more fuel left), burnt ground grey, ground that cannot burn (water, rock) blue-grey, drones
as white dots. North is up; axes are east/north in km from the raster's south-west corner.
"""

from __future__ import annotations

import matplotlib
import numpy as np
from matplotlib import cm, colors
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

from sim.fire.model import BURNING_THRESHOLD
from sim.timeline import FireSnapshot

_BURNT = (0.45, 0.45, 0.45)
_UNBURNABLE = (0.45, 0.6, 0.75)
_FIRE_CMAP = "inferno"


def nice_length_km(extent_km: float) -> float:
    """A round scale-bar length (1, 2 or 5 x 10^k km) close to a fifth of the map."""
    target = extent_km / 5.0
    k = np.floor(np.log10(target))
    for m in (5.0, 2.0, 1.0):
        if m * 10**k <= target:
            return float(m * 10**k)
    return float(10**k)


def format_sim_time(t_s: float) -> str:
    m, s = divmod(int(round(t_s)), 60)
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min {s:02d} s" if h else f"{m} min {s:02d} s"


def fire_rgb(snap: FireSnapshot) -> np.ndarray:
    """(rows, cols, 3) colours, row 0 = south (draw with origin="lower")."""
    inten = np.asarray(snap.intensity, float)
    fuel = np.clip(np.asarray(snap.fuel_fraction, float), 0.0, 1.0)
    rgb = np.empty(inten.shape + (3,))
    # vegetation: from pale (little fuel) to deep green (full fuel)
    rgb[...] = np.stack([0.75 - 0.6 * fuel, 0.85 - 0.35 * fuel, 0.6 - 0.5 * fuel], axis=-1)
    rgb[snap.burnt] = _BURNT
    rgb[~snap.burnable] = _UNBURNABLE
    burning = inten > BURNING_THRESHOLD
    rgb[burning] = matplotlib.colormaps[_FIRE_CMAP](_fire_norm()(inten[burning]))[:, :3]
    return rgb


def _fire_norm() -> colors.Normalize:
    # the bottom of the colormap is near-black: start the burning range a bit above it
    return colors.Normalize(vmin=BURNING_THRESHOLD - 0.25, vmax=1.0, clip=True)


def view_box(snap: FireSnapshot, pad: float = 0.35, min_frac: float = 0.3) -> tuple[float, float, float, float]:
    """(x0, y0, side, side) in km: the square around what burnt, burns and flies, padded, at
    least `min_frac` of the raster; the whole raster when that is most of it. A small fire on
    a large raster is otherwise a few pixels in a field of green."""
    rows, cols = snap.intensity.shape
    x0, y0 = snap.origin_en_m[0] / 1000.0, snap.origin_en_m[1] / 1000.0
    w, h = cols * snap.cell_m / 1000.0, rows * snap.cell_m / 1000.0
    r, c = np.nonzero((snap.intensity > BURNING_THRESHOLD) | snap.burnt)
    xs = list(x0 + (c + 0.5) * snap.cell_m / 1000.0) + list(snap.drones_en_m[:, 0] / 1000.0)
    ys = list(y0 + (r + 0.5) * snap.cell_m / 1000.0) + list(snap.drones_en_m[:, 1] / 1000.0)
    if not xs:
        return x0, y0, w, h
    side = max(max(xs) - min(xs), max(ys) - min(ys)) * (1 + 2 * pad)
    side = max(side, min_frac * max(w, h))
    if side >= 0.8 * max(w, h):
        return x0, y0, w, h
    cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    vx = min(max(cx - side / 2, x0), x0 + w - side)
    vy = min(max(cy - side / 2, y0), y0 + h - side)
    return vx, vy, side, side


def fire_map(snap: FireSnapshot, title: str = "fire map") -> Figure:
    rows, cols = snap.intensity.shape
    x0, y0 = snap.origin_en_m[0] / 1000.0, snap.origin_en_m[1] / 1000.0
    w, h = cols * snap.cell_m / 1000.0, rows * snap.cell_m / 1000.0
    vx, vy, vw, vh = view_box(snap)
    fig = Figure(figsize=(9.0, 7.2), dpi=100, layout="constrained")
    ax = fig.subplots()
    ax.imshow(fire_rgb(snap), origin="lower", extent=(x0, x0 + w, y0, y0 + h), interpolation="nearest")
    if len(snap.drones_en_m):
        ax.scatter(snap.drones_en_m[:, 0] / 1000.0, snap.drones_en_m[:, 1] / 1000.0, s=9, c="white",
                   edgecolors="black", linewidths=0.4, zorder=3)
    ax.set_xlim(vx, vx + vw)
    ax.set_ylim(vy, vy + vh)
    ax.set_xlabel("east, km")
    ax.set_ylabel("north, km")
    ax.set_aspect("equal")
    when = format_sim_time(snap.t_s)
    zoom = "" if (vw, vh) == (w, h) else f"\n(zoomed to {vw:.1f} km of the {w:.1f} km map)"
    ax.set_title(f"{title} at t = {when} (simulated){zoom}", fontsize=11)
    # the time on the map itself too, so a cropped screenshot still says when it is
    ax.text(0.02, 0.97, f"t = {when}", transform=ax.transAxes, ha="left", va="top", fontsize=10,
            bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.85})
    length = nice_length_km(vw)
    label = f"{length:g} km" if length >= 1 else f"{length * 1000:g} m"
    ax.add_artist(AnchoredSizeBar(ax.transData, length, label, "lower right", pad=0.6, sep=4, color="black",
                                  frameon=True, size_vertical=vh / 150.0))
    burning = int((snap.intensity > BURNING_THRESHOLD).sum())
    area_km2 = burning * snap.cell_m**2 / 1e6
    handles = [Patch(facecolor=(0.3, 0.55, 0.15), label="vegetation (darker: more fuel)"),
               Patch(facecolor=_BURNT, label="burnt / put out"),
               Patch(facecolor=_UNBURNABLE, label="cannot burn (water, rock)"),
               Patch(facecolor=cm.ScalarMappable(norm=_fire_norm(), cmap=_FIRE_CMAP).to_rgba(0.7),
                     label=f"burning: {area_km2:.2f} km²")]
    if len(snap.drones_en_m):
        handles.append(Line2D([], [], marker="o", linestyle="none", markerfacecolor="white", markeredgecolor="black",
                              label=f"drone ({len(snap.drones_en_m)})"))
    # below the map, so that it hides none of it
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncols=3, fontsize=8, frameon=False)
    bar = fig.colorbar(cm.ScalarMappable(norm=colors.Normalize(BURNING_THRESHOLD, 1.0),
                                         cmap=_truncated_cmap()), ax=ax, shrink=0.8)
    bar.set_label("fire intensity of burning cells (normalised, 0..1)")
    return fig


def _truncated_cmap() -> colors.Colormap:
    """The part of the fire colormap the map uses (the burning range), for the colour bar."""
    base = matplotlib.colormaps[_FIRE_CMAP]
    norm = _fire_norm()
    lo = float(norm(BURNING_THRESHOLD))
    return colors.ListedColormap(base(np.linspace(lo, 1.0, 256)))
