"""One PNG with a labelled panel per picture and colour bars for the error panels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hnf_cli.errors import HnfError, HnfUsageError

RGB = tuple[float, float, float]


def parse_background(text: str) -> RGB | None:
    """A background colour: ``transparent`` (None), a matplotlib colour name, ``#rrggbb`` or ``r,g,b`` in [0, 1]."""
    raw = text.strip().lower()
    if raw in ("transparent", "none"):
        return None
    try:
        if "," in raw:
            rgb = tuple(float(v) for v in raw.split(","))
            if len(rgb) != 3 or not all(0.0 <= v <= 1.0 for v in rgb):
                raise ValueError
            return rgb  # type: ignore[return-value]
        from matplotlib.colors import to_rgb

        return tuple(float(v) for v in to_rgb(raw))  # type: ignore[return-value]
    except ValueError:
        raise HnfUsageError(f"--background {text!r} is not a colour; use transparent, a name (white, black), "
                            "#rrggbb or r,g,b in [0, 1]") from None


# --------------------------------------------------------------------------- figure


@dataclass
class Panel:
    """One picture of the figure.

    Attributes
    ----------
    title : str
        Label above the picture.
    image : np.ndarray, shape (H, W, 4)
        RGBA in [0, 1] (a shaded picture), or None for an error panel.
    errors : np.ndarray, shape (H, W)
        Per-pixel angle errors in degrees (NaN where not compared), for an error panel.
    mask : np.ndarray, shape (H, W), bool
        Error panels: pixels where the field shows a surface (the NaN errors among them
        are drawn grey, as not compared).
    vmax : float
        Top of the error colour scale, degrees.
    text : str
        A text-only panel (settings), when neither ``image`` nor ``errors`` is given.
    """

    title: str = ""
    image: np.ndarray | None = None
    errors: np.ndarray | None = None
    mask: np.ndarray | None = None
    vmax: float = 10.0
    text: str = ""


def error_image(panel: Panel, background: RGB | None, cmap: str = "inferno") -> np.ndarray:
    """RGBA ``(H, W, 4)`` of an error panel: colour-mapped errors, grey where the field hit but nothing was compared."""
    import matplotlib

    errors = np.asarray(panel.errors, dtype=np.float64)
    h, w = errors.shape
    img = np.zeros((h, w, 4))
    if background is not None:
        img[..., :3] = background
        img[..., 3] = 1
    mask = np.zeros((h, w), bool) if panel.mask is None else np.asarray(panel.mask, bool)
    img[mask] = (0.62, 0.62, 0.62, 1.0)
    finite = np.isfinite(errors)
    colours = matplotlib.colormaps[cmap](np.clip(np.where(finite, errors, 0) / panel.vmax, 0, 1))
    img[finite] = colours[finite]
    return img


def compose_figure(rows: Sequence[Sequence[Panel | None]], path: str | Path, *,
                   background: RGB | None = (1.0, 1.0, 1.0), dpi: int = 100, cmap: str = "inferno") -> None:
    """Draw panels in a grid, pixel for pixel, with titles and colour bars; save as PNG.

    Parameters
    ----------
    rows : sequence of sequences of Panel or None
        Grid of panels (None leaves a cell empty); every picture has the same size.
    path : str or Path
        PNG file to write (the format does not depend on the suffix).
    background : (r, g, b) or None
        Figure and picture background; None saves a transparent PNG.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    pictures = [p for row in rows for p in row if p is not None and (p.image is not None or p.errors is not None)]
    if not pictures:
        raise HnfError("internal error: a figure needs at least one picture")
    first = pictures[0].image if pictures[0].image is not None else pictures[0].errors
    ph, pw = first.shape[:2]
    ncols = max(len(row) for row in rows)
    font = float(np.clip(pw / 26, 7, 13))
    pad, title_h = 8, int(font * 2.4)
    cbar_h = int(font * 4.2)
    has_bar = [any(p is not None and p.errors is not None for p in row) for row in rows]
    row_h = [title_h + ph + (cbar_h if bar else 0) + pad for bar in has_bar]
    fig_w, fig_h = ncols * pw + (ncols + 1) * pad, sum(row_h) + pad
    colour = "none" if background is None else background
    text_colour = "black" if background is None or sum(background) > 1.5 else "white"
    fig = Figure(figsize=(fig_w / dpi, fig_h / dpi), dpi=dpi, facecolor=colour)
    FigureCanvasAgg(fig)
    top = fig_h - pad
    for row, height in zip(rows, row_h):
        for j, panel in enumerate(row):
            if panel is None:
                continue
            left = pad + j * (pw + pad)
            bottom = top - title_h - ph
            ax = fig.add_axes((left / fig_w, bottom / fig_h, pw / fig_w, ph / fig_h))
            ax.set_axis_off()
            if panel.image is None and panel.errors is None:
                ax.text(0.02, 0.98, panel.text, va="top", ha="left", fontsize=font * 0.85, color=text_colour,
                        family="monospace", transform=ax.transAxes)
                continue
            img = panel.image if panel.image is not None else error_image(panel, background, cmap)
            ax.imshow(img, interpolation="nearest", aspect="equal")
            ax.set_xlim(-0.5, pw - 0.5)
            ax.set_ylim(ph - 0.5, -0.5)
            # font sizes are in points (1/72 inch); a character is about 0.6 em wide
            fit = min(font, pw / (0.62 * max(len(panel.title), 1)) * 72 / dpi)
            fig.text((left + pw / 2) / fig_w, (bottom + ph + title_h * 0.35) / fig_h, panel.title, ha="center",
                     va="bottom", fontsize=fit, color=text_colour)
            if panel.errors is not None:
                cax = fig.add_axes(((left + 0.1 * pw) / fig_w, (bottom - cbar_h * 0.42) / fig_h, 0.8 * pw / fig_w,
                                    cbar_h * 0.2 / fig_h))
                bar_ = fig.colorbar(ScalarMappable(norm=Normalize(0, panel.vmax), cmap=cmap), cax=cax,
                                    orientation="horizontal", extend="max")
                bar_.ax.tick_params(labelsize=font * 0.75, colors=text_colour, length=2)
                bar_.outline.set_edgecolor(text_colour)
                bar_.set_label("angle error (deg)", fontsize=font * 0.75, color=text_colour, labelpad=1)
        top -= height
    fig.savefig(str(path), format="png", dpi=dpi, facecolor=colour, transparent=background is None)
