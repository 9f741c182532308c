"""Figures of the semantic-4D evaluation: the refiner's accuracy/latency curve and APD by reference depth."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from genie4d_core.errors import ConfigError
from genie4d_core.semantic4d.evaluate import VARIANT_ROWS
from genie4d_core.semantic4d.metrics import DEPTH_BREAKDOWN_FIELDS, depth_breakdown
from genie4d_core.viz.mpl import save_figure


def refiner_curve_figure(result: dict, path: str | Path) -> Path | None:
    """PNG: Chamfer [cm] and APD@0.3 [%] vs K (left axes) and refiner ms per frame vs K (right), with the
    w/o-Diffusion level dashed. None when the result has no refiner curve."""
    info = result.get("refiner", {})
    if not info.get("used"):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = info["curve"]
    K = [p["K"] for p in pts]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
    a1.plot(K, [p["chamfer_cm"] for p in pts], "o-", label="Full (refined)")
    a1.axhline(info["chamfer_cm"]["w/o Diffusion"], ls="--", c="gray", label="w/o Diffusion")
    a1.set_xlabel("refiner steps K")
    a1.set_ylabel("Chamfer distance [cm]")
    a1.set_xscale("log")
    a1.set_xticks(K, [str(k) for k in K])
    a1.legend()
    a1b = a1.twinx()
    a1b.plot(K, [p["apd_0.3"] for p in pts], "s:", c="tab:green")
    a1b.set_ylabel("APD@0.3 [%]", color="tab:green")
    a2.plot(K, [p["refiner_ms_per_frame"] for p in pts], "o-", c="tab:red", label="refiner")
    a2.axhline(info["backbone_ms_per_frame"], ls="--", c="gray", label="backbone (features + forward)")
    a2.axhline(0.25 * info["backbone_ms_per_frame"], ls=":", c="gray", label="25 % of backbone")
    a2.set_xlabel("refiner steps K")
    a2.set_ylabel("ms per frame")
    a2.set_xscale("log")
    a2.set_xticks(K, [str(k) for k in K])
    a2.legend(fontsize=8)
    fig.suptitle("Diffusion refiner: accuracy and latency vs K (held-out synthetic clips)")
    return save_figure(fig, path)


def depth_breakdown_figure(result: dict, path: str | Path, field: str = "apd_0.3") -> Path | None:
    """PNG: ``field`` (APD@δ [%] or EPE [m]) of the static query tracks per reference-depth bin, one bar per variant,
    with each bin's share of the tracks in its label. None when the result has no breakdown."""
    bd = result.get("depth_breakdown") or depth_breakdown(result)
    if not bd["variants"]:
        return None
    if field not in DEPTH_BREAKDOWN_FIELDS or field == "share":
        raise ConfigError(f"depth breakdown figure: field must be one of {DEPTH_BREAKDOWN_FIELDS[1:]}, got {field!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n, _ in VARIANT_ROWS if n in bd["variants"]] + \
        [n for n in bd["variants"] if n not in dict(VARIANT_ROWS)]
    share = next(iter(bd["variants"].values()))["share"]
    x = np.arange(len(bd["bins"]))
    w = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(10, 3.6))
    for k, n in enumerate(names):
        vals = np.array(bd["variants"][n][field], float)
        ax.bar(x - 0.4 + (k + 0.5) * w, np.nan_to_num(vals), w, label=n,
               hatch="//" if n.startswith("classical") else None)
    ax.set_xticks(x, [f"{b}\n({s:.0f} % of tracks)" for b, s in zip(bd["bins"], share, strict=True)])
    ax.set_xlabel("ground-truth depth of the query point in the reference frame")
    ax.set_ylabel("EPE [m]" if field == "epe_m" else f"APD@{field[4:]} [%] (static tracks)")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    b = result["benchmark"]
    ax.set_title(f"Static-track accuracy by depth (synthetic {b['preset']}, seeds {', '.join(map(str, b['seeds']))})")
    return save_figure(fig, path)
