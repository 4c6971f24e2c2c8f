"""The paper's Fig. 3 for ``prago bench --plot``: edge rotation errors before and after refinement
(linear and log counts) and the transfer matrix (log10 of the edge count per raw/refined bin)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_refinement(bench: dict, path: Path) -> Path:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        from prago_cli.errors import InputError

        raise InputError("plots need matplotlib: pip install prago[plot]") from None
    edges = bench.get("edge_errors_deg", {})
    raw = np.asarray(edges.get("raw", []))
    key = bench.get("refined_edges_from", "prago")
    ref = np.asarray(edges.get(key, []))
    bins = np.arange(0, 181, 5)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, log in zip(axes[:2], (False, True)):
        ax.hist(raw, bins=bins, alpha=0.6, color="tab:purple", label="raw (feature_5pt)")
        ax.hist(ref, bins=bins, alpha=0.6, color="tab:green", label=f"refined ({key})")
        ax.set_xlabel("edge rotation error (deg)")
        ax.set_ylabel("edges")
        if log:
            ax.set_yscale("log")
        ax.legend()
    tm = bench.get("transfer_matrix")
    if tm:
        M = np.asarray(tm["counts"], dtype=float)
        im = axes[2].imshow(np.log10(M + 1.0), origin="lower", extent=[0, 180, 0, 180], cmap="viridis")
        axes[2].set_xlabel("refined error (deg)")
        axes[2].set_ylabel("raw error (deg)")
        axes[2].plot([0, 180], [0, 180], "w--", lw=0.8)
        fig.colorbar(im, ax=axes[2], label="log10(edges + 1)")
    fig.suptitle(f"{bench.get('n_graphs', 0)} graphs: effect of the refinement on edge rotation errors")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
