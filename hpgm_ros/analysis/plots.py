"""PNG figures of ``python -m hpgm_ros reproduce`` from its ``results.json`` dict.

matplotlib is in requirements.txt; it is still imported only
inside :func:`make_all`; without it :class:`PlotsUnavailable` is raised and the command says
the plots were skipped.  Figures are small (about 80 dpi, rasterised scatter) so they can be
committed under ``docs/figures/``.

Projections are ECI coordinates (km, km/s) of particle snapshots, relative to the truth (the
truth at the origin, a black X), so clouds 1e5 km wide and 100 km wide read the same way.
"""
from __future__ import annotations

import os

import numpy as np

__all__ = ["PlotsUnavailable", "make_all"]

_DPI = 80
_MAX_POINTS = 700    # scatter points per panel (snapshots are random draws, so the first ones are too)


class PlotsUnavailable(RuntimeError):
    """matplotlib is not installed."""



def _save(fig, path, dpi) -> None:
    """The figure as PNG through the one safe writer (:func:`hpgm_ros.fileio.safe_write_bytes`)."""
    import io

    from hpgm_ros.fileio import safe_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, pil_kwargs={"optimize": True})
    safe_write_bytes(path, buf.getvalue())

def _plt():
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise PlotsUnavailable("matplotlib is not installed (it is in requirements.txt: "
                               "pip install -r requirements.txt)") from exc
    return plt


def _first_seed_run(results: dict, group: str) -> dict | None:
    runs = [r for r in results.get("runs", {}).values() if r["spec"]["group"] == group
            and r["spec"].get("keep_particles")]
    return runs[0] if runs else None


_PAIRS = ((0, 1, "x", "y", "km"), (1, 2, "y", "z", "km"), (3, 4, "vx", "vy", "km/s"), (4, 5, "vy", "vz", "km/s"))


def _projection_rows(plt, rows: list[tuple[str, np.ndarray | None, np.ndarray]], title: str, path: str) -> str | None:
    """rows: (label, particles (M, 6) or None, truth (6,)); one row of 4 projections each."""
    rows = [r for r in rows if r[1] is not None and len(r[1])]
    if not rows:
        return None
    fig, axes = plt.subplots(len(rows), 4, figsize=(11, 2.5 * len(rows) + 0.6), squeeze=False)
    for i, (label, p, truth) in enumerate(rows):
        d = (np.asarray(p, dtype=float) - np.asarray(truth, dtype=float))[:_MAX_POINTS]
        for j, (a, b, na, nb, unit) in enumerate(_PAIRS):
            ax = axes[i, j]
            ax.scatter(d[:, a], d[:, b], s=1.5, alpha=0.5, color="tab:blue", rasterized=True, linewidths=0)
            ax.scatter([0.0], [0.0], marker="x", s=50, color="black", zorder=5)
            ax.set_xlabel(f"{na} - truth ({unit})", fontsize=7)
            ax.set_ylabel(f"{nb} - truth ({unit})", fontsize=7)
            ax.tick_params(labelsize=6)
            ax.ticklabel_format(style="sci", scilimits=(-2, 3))
            ax.xaxis.get_offset_text().set_fontsize(6)
            ax.yaxis.get_offset_text().set_fontsize(6)
            if j == 0:
                ax.set_title(label, fontsize=8, loc="left")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    # many rows: fewer dots per inch, so every figure stays < ~150 KB for docs/figures
    _save(fig, path, dpi=_DPI if len(rows) <= 3 else 66)
    plt.close(fig)
    return path


def _snap(run: dict | None, key) -> dict | None:
    if run is None:
        return None
    k = run["snapshot_steps"].get(str(key))
    return run["snapshots"].get(str(k)) if k is not None else None


def _rows_for(run: dict | None, title: str, markers, prior_for=()) -> list:
    rows: list = []
    if run is None:
        return rows
    for m in markers:
        s = _snap(run, m)
        if s is None:
            continue
        k = run["snapshot_steps"][str(m)]
        if m in prior_for and s.get("prior") is not None:
            rows.append((f"{title}: a priori at update {k} (t {s['t_s'] / 3600:.1f} h)", s["prior"], s["truth"]))
        rows.append((f"{title}: posterior after update {k} (t {s['t_s'] / 3600:.1f} h)", s["posterior"], s["truth"]))
    return rows


def _curve(ax, stats: list, label: str, color=None, x0: int = 1):
    x = [i + x0 for i, s in enumerate(stats) if s is not None]
    med = [s["median"] for s in stats if s is not None]
    lo = [s["p25"] for s in stats if s is not None]
    hi = [s["p75"] for s in stats if s is not None]
    if not x:
        return
    line, = ax.plot(x, med, marker="o", ms=3, label=label, color=color)
    ax.fill_between(x, lo, hi, alpha=0.2, color=line.get_color())


def _save_curves(plt, fig, ax, xlabel: str, ylabel: str, title: str, path: str) -> str:
    """Label, legend and grid a figure of :func:`_curve` lines, save it to ``path``, close it."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path, dpi=_DPI)
    plt.close(fig)
    return path


def make_all(results: dict, out_dir: str) -> dict[str, str]:
    """Make every figure whose data is in ``results``; returns {figure key: path}."""
    plt = _plt()
    os.makedirs(out_dir, exist_ok=True)
    made: dict[str, str] = {}
    st = results.get("analysis", {}).get("studies", {})
    groups = results.get("analysis", {}).get("groups", {})

    def keep(key, path):
        if path:
            made[key] = path

    if "example1" in st:
        keep("fig4", _projection_rows(plt, _rows_for(_first_seed_run(results, "nrho:hpgm"), "H-PGM", (2, -1)),
                                      "Fig. 4: H-PGM on the 9:2 NRHO first pass (first seed; ECI, truth = X)",
                                      os.path.join(out_dir, "fig4_nrho_hpgm.png")))
        keep("fig5", _projection_rows(plt, _rows_for(_first_seed_run(results, "nrho:kfpgm"), "KF-PGM", (8, -1)),
                                      "Fig. 5: KF-PGM (IOD through 8 observations) on the same pass",
                                      os.path.join(out_dir, "fig5_nrho_kfpgm.png")))
    if "example2" in st:
        rows = []
        for g, t in (("l2:hpgm", "H-PGM"), ("l2:pgm2", "PGM-II")):
            rows += _rows_for(_first_seed_run(results, g), t, ("after_gap",), prior_for=("after_gap",))
        keep("fig6_7", _projection_rows(plt, rows, "Figs. 6-7: L2 approach, before and after the first update "
                                        "after the multi-day gap", os.path.join(out_dir, "fig6_7_l2_gap.png")))
        rows = []
        for g, t in (("l2:hpgm", "H-PGM"), ("l2:pgm2", "PGM-II")):
            rows += _rows_for(_first_seed_run(results, g), t, (-1,))
        keep("fig8", _projection_rows(plt, rows, "Fig. 8: L2 approach, final estimates (~12 d after L2)",
                                      os.path.join(out_dir, "fig8_l2_final.png")))
    if "example3" in st:
        rows = []
        for g, t in (("butterfly:hpgm", "H-PGM"), ("butterfly:pgm2", "PGM-II")):
            rows += _rows_for(_first_seed_run(results, g), t, (-1,))
        keep("fig9", _projection_rows(plt, rows, "Fig. 9: southern butterfly after one orbit",
                                      os.path.join(out_dir, "fig9_butterfly.png")))
        fig, ax = plt.subplots(figsize=(6, 3.6))
        from hpgm_ros.analysis.reproduce import GROUPS

        for g in ("butterfly:hpgm", "butterfly:pgm2", "butterfly:hpgm-K6"):
            if g in groups:
                _curve(ax, [s["entropy"] for s in groups[g]["per_step"]], GROUPS[g]["title"])
        made["fig10"] = _save_curves(plt, fig, ax, "update", "entropy (nats)",
                                     "Fig. 10: butterfly entropy (median, 25-75 % over seeds)",
                                     os.path.join(out_dir, "fig10_butterfly_entropy.png"))
    if "limitations" in st:
        rows = _rows_for(_first_seed_run(results, "nrho:kfpgm-linear"), "KF-PGM linear", (3,), prior_for=(3,))
        rows += _rows_for(_first_seed_run(results, "nrho:pgm1"), "pure PGM-I", (4,))
        keep("fig11_12", _projection_rows(plt, rows, "Figs. 11-12: KF-PGM with a linear 2-observation fit; pure PGM-I",
                                          os.path.join(out_dir, "fig11_12_limitations.png")))
    if "fig13" in st:
        from hpgm_ros.analysis.reproduce import GROUPS
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for m, d in st["fig13"].items():
            _curve(ax, d["entropy"], GROUPS[f"nrho:{m}"]["title"])
        made["fig13"] = _save_curves(plt, fig, ax, "update (filter step)", "entropy (nats)",
                                     "Fig. 13: entropy per update, NRHO first pass (median, 25-75 %)",
                                     os.path.join(out_dir, "fig13_entropy_methods.png"))
    if "fig14" in st:
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for name, d in st["fig14"].items():
            lab = name + (f" ({d['n_failed']}/{d['n_runs']} runs failed)" if d["n_failed"] else "")
            _curve(ax, d["entropy_diff"], lab)
        failed = [f"{n}: {d['n_failed']}/{d['n_runs']} runs failed at update "
                  + ",".join(sorted({str(k) for k in d["failed_at_step"] if k is not None}))
                  for n, d in st["fig14"].items() if d["n_failed"] == d["n_runs"]]
        if failed:
            ax.text(0.98, 0.97, "\n".join(failed), transform=ax.transAxes, ha="right", va="top", fontsize=7)
        ax.axhline(0.0, color="black", lw=0.8)
        made["fig14"] = _save_curves(plt, fig, ax, "update", "entropy - baseline entropy (nats)",
                                     "Fig. 14: characteristics fused after update 1 (median, 25-75 %)",
                                     os.path.join(out_dir, "fig14_fusion_entropy_diff.png"))
    return made
