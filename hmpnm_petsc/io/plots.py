"""Figures of one run, read from ``DIR/run.h5`` (``hmpnm plot``; docs/file-format.md).

Serial and free of PETSc/MPI: h5py, numpy and matplotlib only.  Figures are drawn on
:class:`matplotlib.figure.Figure` objects (no pyplot, no global backend), so importing this module
never changes the matplotlib backend of the caller; ``hmpnm plot`` selects Agg itself.

Pure helpers: :func:`deformed_nodes`, :func:`default_magnification`, :func:`relative_aperture_change`.
"""
from __future__ import annotations

import math
import os

import numpy as np

from .runfile import RunFileError, _config, _open, run_file, snapshot_groups

DPI = 100
PNG_NAMES = ("saturation.png", "aperture_change.png", "p_in.png")
PNG_NAMES_3D = ("midplanes.png", "p_in.png")       #: what ``hmpnm plot`` writes for a cubic lattice


def deformed_nodes(disp, a: float, magnify: float):
    """Node positions ``(X, Y)`` [m], each (N+1, N+1) indexed ``[j, i]``: X = 2a i + M u_x,
    Y = 2a j + M u_y, for ``disp`` of shape (N+1, N+1, 2) with last axis (u_x, u_y)."""
    disp = np.asarray(disp, dtype=float)
    if disp.ndim != 3 or disp.shape[2] != 2 or disp.shape[0] != disp.shape[1]:
        raise ValueError(f"displacement must have shape (N+1, N+1, 2), got {disp.shape}")
    n1 = disp.shape[0]
    l = 2.0 * a
    X = np.broadcast_to(l * np.arange(n1)[None, :], (n1, n1)) + magnify * disp[:, :, 0]
    Y = np.broadcast_to(l * np.arange(n1)[:, None], (n1, n1)) + magnify * disp[:, :, 1]
    return X, Y


def default_magnification(disp, a: float, fraction: float = 0.3) -> float:
    """A round factor M (1, 2, 2.5 or 5 times a power of ten) that makes the largest displacement
    about ``fraction`` grain spacings (2a); 1 when nothing moved."""
    disp = np.asarray(disp, dtype=float)
    umax = float(np.max(np.hypot(disp[..., 0], disp[..., 1]))) if disp.size else 0.0
    if not umax > 0.0 or not math.isfinite(umax):
        return 1.0
    raw = fraction * 2.0 * a / umax
    decade = 10.0 ** math.floor(math.log10(raw))
    nice = [m * decade for m in (1.0, 2.0, 2.5, 5.0, 10.0)]
    return min(nice, key=lambda m: abs(math.log(m / raw)))


def relative_aperture_change(r, r0):
    """(r - r0) / r0, elementwise."""
    r, r0 = np.asarray(r, dtype=float), np.asarray(r0, dtype=float)
    return (r - r0) / r0


# ------------------------------------------------------------------------------------- figures
def _figure(figsize):
    from matplotlib.figure import Figure
    return Figure(figsize=figsize, dpi=DPI, layout="constrained")


def _group_state(h5, group):
    """Step, time and lattice saturation of a snapshot group (from the series)."""
    s = h5["series"]
    steps = s["step"][:]
    if not len(steps):
        return None, None, None
    if group == "final":
        row = len(steps) - 1
    else:
        hit = np.nonzero(steps == int(group[5:]))[0]
        if not len(hit):
            return int(group[5:]), None, None
        row = int(hit[0])
    return int(steps[row]), float(s["time"][row]), float(s["saturation"][row])


def _title_state(step, t, sat):
    if step is None:
        return ""
    out = f"step {step}"
    if t is not None:
        out += f", t = {t:.4g} s, S = {sat:.3f}"
    return out


def plot_saturation(S, disp, a, magnify, path, title=""):
    """Saturation map (pores as cells, mm) with the deformed grain lattice over it."""
    from matplotlib.collections import EllipseCollection, LineCollection
    n = S.shape[0]
    mm = 1e3
    L = 2.0 * a * n * mm
    fig = _figure((6, 5))
    ax = fig.add_subplot()
    from matplotlib.colors import ListedColormap
    import matplotlib
    cmap = ListedColormap(matplotlib.colormaps["Blues"](np.linspace(0.0, 0.75, 256)))  # lines stay visible
    im = ax.imshow(S, origin="lower", extent=(0, L, 0, L), cmap=cmap, vmin=0.0, vmax=1.0,
                   interpolation="nearest")
    X, Y = deformed_nodes(disp, a, magnify)
    X, Y = X * mm, Y * mm
    # Beyond 64 pores a side every k-th grain row and column, so that the lattice stays readable.
    k = max(1, n // 64)
    rows = [np.column_stack([X[j], Y[j]]) for j in range(0, n + 1, k)]
    cols = [np.column_stack([X[:, i], Y[:, i]]) for i in range(0, n + 1, k)]
    lw = 0.8 if n <= 20 else 0.5 if n <= 60 else 0.25
    ax.add_collection(LineCollection(rows + cols, colors="0.25", linewidths=lw))
    if n <= 20:     # grain outlines (radius a) at the magnified positions
        ax.add_collection(EllipseCollection(
            widths=2 * a * mm, heights=2 * a * mm, angles=0.0, units="xy",
            offsets=np.column_stack([X.ravel(), Y.ravel()]), offset_transform=ax.transData,
            facecolors="none", edgecolors="0.45", linewidths=0.4))
    pad = max(0.04 * L, 1.1 * a * mm) if n <= 20 else 0.04 * L
    ax.set_xlim(-pad, L + pad)
    ax.set_ylim(-pad, L + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, shrink=0.8, label="saturation S")
    fig.savefig(path, dpi=DPI)


def plot_aperture_change(rx, ry, rx0, ry0, a, path, title=""):
    """(r - r0)/r0 of the x- and y-throats, two panels, diverging colour map centred at 0."""
    n = rx.shape[0]
    mm = 1e3
    L = 2.0 * a * n * mm
    dx = 100.0 * relative_aperture_change(rx, rx0)
    dy = 100.0 * relative_aperture_change(ry, ry0)
    vmax = max(float(np.max(np.abs(dx), initial=0.0)), float(np.max(np.abs(dy), initial=0.0)))
    vmax = vmax if vmax > 0 else 1.0
    fig = _figure((8, 4))
    axes = fig.subplots(1, 2, sharex=True, sharey=True)
    # x-throat (i, j) sits at (2a (i+1), 2a (j+1/2)); y-throat (i, j) at (2a (i+1/2), 2a (j+1))
    extents = ((a * mm, L - a * mm, 0, L), (0, L, a * mm, L - a * mm))
    for ax, d, ext, name in zip(axes, (dx, dy), extents, ("x-throats", "y-throats")):
        im = ax.imshow(d, origin="lower", extent=ext, cmap="RdBu_r", vmin=-vmax, vmax=vmax,
                       interpolation="nearest")
        ax.set_xlim(0, L)
        ax.set_ylim(0, L)
        ax.set_aspect("equal")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("x [mm]")
    axes[0].set_ylabel("y [mm]")
    fig.colorbar(im, ax=list(axes), shrink=0.8, label="(r - r0) / r0 [%]")
    fig.suptitle(title, fontsize=9)
    fig.savefig(path, dpi=DPI)


def plot_p_in(t, p_in, q, percolated, path, title=""):
    """P_in against time and against injected volume q t (P_in holds over (t_{k-1}, t_k])."""
    t, p = np.asarray(t, dtype=float), np.asarray(p_in, dtype=float)
    if len(p):                                  # P_in[0] holds from t = 0
        t, p = np.concatenate([[0.0], t]), np.concatenate([p[:1], p])
    fig = _figure((6, 5))
    axes = fig.subplots(2, 1, sharey=True)
    for ax, x, label in zip(axes, (t, q * t), ("time [s]", "injected volume q t [m^3]")):
        ax.plot(x, p, drawstyle="steps-pre", lw=0.9, color="C0")
        if percolated and len(x) > 1:
            ax.axvline(x[-1], color="C3", ls=":", lw=1.0, label="percolation")
            ax.legend(loc="lower right", fontsize=8, frameon=False)
        ax.set_xlabel(label)
        ax.set_ylabel("P_in [Pa]")
        ax.set_xlim(left=0.0)
        ax.grid(alpha=0.3, lw=0.5)
    axes[0].set_title(title, fontsize=9)
    fig.savefig(path, dpi=DPI)


def plot_run(path, group: str | None = None, magnify: float | None = None, out: str | None = None):
    """Write ``saturation.png``, ``aperture_change.png`` and ``p_in.png`` for the run in ``path``
    (directory or run.h5) into ``out`` (default ``DIR/figures``). ``group`` is ``final`` or
    ``step_<k>`` (default: ``final``, else the newest snapshot); ``magnify`` the displacement
    factor (default :func:`default_magnification`). Returns ``(paths, info)``, ``info`` holding
    the group and the magnification used."""
    path = run_file(path)
    out = os.fspath(out) if out is not None else os.path.join(os.path.dirname(path) or ".", "figures")
    with _open(path) as h5:
        cfg = _config(h5)
        a, q = float(cfg["lattice"]["grain_radius"]), float(cfg["injection"]["rate"])
        groups = snapshot_groups(h5)
        if group is None:
            if not groups:
                raise RunFileError(f"{path}: no field snapshot (no /fields/final, no step_<k>)")
            group = groups[-1]
        elif group not in groups:
            raise RunFileError(f"{path}: no field group '{group}' (available: {', '.join(groups) or 'none'})")
        g = h5["fields"][group]
        if g["saturation"].ndim == 3:
            return _plot_run_3d(h5, path, group, out, cfg)
        S, disp = g["saturation"][:], g["displacement"][:]
        rx, ry = g["aperture_x"][:], g["aperture_y"][:]
        rx0, ry0 = h5["fields/initial/aperture_x"][:], h5["fields/initial/aperture_y"][:]
        step, t_g, sat_g = _group_state(h5, group)
        t, p_in = h5["series/time"][:], h5["series/p_in"][:]
        percolated = bool(h5.attrs["percolated"])
    if magnify is None:
        magnify = default_magnification(disp, a)
    os.makedirs(out, exist_ok=True)
    n = S.shape[0]
    state = _title_state(step, t_g, sat_g)
    label = f"{group}, {state}" if state and group == "final" else (state or group)
    umax = float(np.max(np.hypot(disp[..., 0], disp[..., 1])))
    mag = f"displacement x {magnify:g}" if umax > 0 else "no displacement (rigid lattice)"
    mech = "on" if cfg["mechanics"]["enabled"] else "off"
    dr = max(float(np.max(np.abs(rx - rx0), initial=0.0)), float(np.max(np.abs(ry - ry0), initial=0.0)))
    paths = [os.path.join(out, name) for name in PNG_NAMES]
    plot_saturation(S, disp, a, magnify, paths[0],
                    title=f"{n} x {n}, {label}\nsaturation; grain lattice, {mag}")
    plot_aperture_change(rx, ry, rx0, ry0, a, paths[1],
                         title=f"{n} x {n}, {label}\naperture change, mechanics {mech}, "
                               f"max |r - r0| = {dr:.3g} m")
    plot_p_in(t, p_in, q, percolated, paths[2],
              title=f"{n} x {n}: inlet pressure, {len(t)} steps" + (", percolated" if percolated else ""))
    return paths, {"group": group, "magnify": magnify}


# ------------------------------------------------------------------------------- cubic lattice
def face_aperture_change(r, r0):
    """Mean relative aperture change (r - r0) / r0 of the 6 (fewer at the boundary) throats of each
    pore of an N^3 lattice, from the per-axis grids ``r[d]`` (shapes (N, N, N-1), (N, N-1, N),
    (N-1, N, N)); returns (N, N, N)."""
    n = r[0].shape[0]
    total = np.zeros((n, n, n))
    count = np.zeros((n, n, n))
    for d in range(3):
        ax = 2 - d
        rel = relative_aperture_change(r[d], r0[d])
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax], hi[ax] = slice(0, n - 1), slice(1, n)
        for sl in (tuple(lo), tuple(hi)):          # the throat is on the upper face of one pore, the lower of the next
            total[sl] += rel
            count[sl] += 1
    return total / count


def midplanes(field, n: int):
    """The z = N/2 ([k = N/2, j, i]) and y = N/2 ([k, j = N/2, i]) planes of a cell or node field."""
    m = field.shape[0] // 2 if field.shape[0] != n + 1 else n // 2
    return field[m], field[:, m]


def plot_midplanes(S, disp, dr, a, path, title=""):
    """Mid-planes z = N/2 and y = N/2 (rows) of saturation, displacement magnitude and mean aperture
    change (columns) of a cubic-lattice run."""
    n = S.shape[0]
    mm = 1e3
    L = 2.0 * a * n * mm
    umag = np.sqrt((np.asarray(disp) ** 2).sum(axis=-1)) * mm
    vmax_u = float(umag.max()) if umag.size and umag.max() > 0 else 1.0
    vmax_r = float(np.abs(dr).max()) * 100 if np.abs(dr).max() > 0 else 1.0
    fig = _figure((11, 7))
    axes = fig.subplots(2, 3)
    planes = (("z = N/2", "x [mm]", "y [mm]"), ("y = N/2", "x [mm]", "z [mm]"))
    for row, (name, xl, yl) in enumerate(planes):
        s_plane, u_plane, r_plane = (midplanes(f, n)[row] for f in (S, umag, 100 * dr))
        ext_c = (0, L, 0, L)
        ext_n = (-a * mm, L + a * mm, -a * mm, L + a * mm)       # node values at the grain centres
        for col, (data, ext, cmap, lim, label) in enumerate((
                (s_plane, ext_c, "Blues", (0.0, 1.0), "saturation S"),
                (u_plane, ext_n, "viridis", (0.0, vmax_u), "|u| [mm]"),
                (r_plane, ext_c, "RdBu_r", (-vmax_r, vmax_r), "mean (r - r0)/r0 of the faces [%]"))):
            ax = axes[row, col]
            im = ax.imshow(data, origin="lower", extent=ext, cmap=cmap, vmin=lim[0], vmax=lim[1],
                           interpolation="nearest")
            ax.set_aspect("equal")
            ax.set_title(f"{label}, {name}", fontsize=8)
            ax.set_xlabel(xl)
            ax.set_ylabel(yl)
            fig.colorbar(im, ax=ax, shrink=0.75)
    fig.suptitle(title, fontsize=9)
    fig.savefig(path, dpi=DPI)


def _plot_run_3d(h5, path, group, out, cfg):
    a, q = float(cfg["lattice"]["grain_radius"]), float(cfg["injection"]["rate"])
    g = h5["fields"][group]
    S, disp = g["saturation"][:], g["displacement"][:]
    r = [g[f"aperture_{c}"][:] for c in "xyz"]
    r0 = [h5[f"fields/initial/aperture_{c}"][:] for c in "xyz"]
    step, t_g, sat_g = _group_state(h5, group)
    t, p_in = h5["series/time"][:], h5["series/p_in"][:]
    percolated = bool(h5.attrs["percolated"])
    n = S.shape[0]
    state = _title_state(step, t_g, sat_g)
    label = f"{group}, {state}" if state and group == "final" else (state or group)
    mech = "on" if cfg["mechanics"]["enabled"] else "off"
    os.makedirs(out, exist_ok=True)
    paths = [os.path.join(out, name) for name in PNG_NAMES_3D]
    plot_midplanes(S, disp, face_aperture_change(r, r0), a, paths[0],
                   title=f"{n} x {n} x {n}, {label}, mechanics {mech}: mid-planes")
    plot_p_in(t, p_in, q, percolated, paths[1],
              title=f"{n} x {n} x {n}: inlet pressure, {len(t)} steps" + (", percolated" if percolated else ""))
    return paths, {"group": group, "magnify": None}
