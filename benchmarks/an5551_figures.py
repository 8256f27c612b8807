"""Regenerate AN5551's figures as PNGs under docs/an5551/ (data: gatewayd.budget.figures).

    pip install -r benchmarks/requirements-an5551.txt
    python benchmarks/an5551_figures.py [--out docs/an5551]

Each plot marks the note's stated value where it states one; docs/an5551.md shows them.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from gatewayd.budget import figures as f


def _save(fig: plt.Figure, out: Path, name: str) -> None:
    fig.tight_layout()
    fig.savefig(out / name, dpi=90)
    plt.close(fig)
    print(f"wrote {out / name}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "docs" / "an5551"))
    out = Path(ap.parse_args().out)
    out.mkdir(parents=True, exist_ok=True)

    d = f.fig4_sensitivity()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k in ("asin", "acos", "atan"):
        ax.plot(d["deg"], d[k], label=k)
    ax.set(xlabel="tilt (deg)", ylabel="reading change (mg/deg)", title="Fig. 4: tilt sensitivity")
    ax.legend()
    _save(fig, out, "fig04_sensitivity.png")

    d6 = f.fig6_noise_vs_angle()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(d6["deg"], d6["rms_deg"], "o-", label="Monte Carlo RMS (1 mg noise, asin)")
    ax.semilogy(d6["deg"][:-1], d6["linear_deg"][:-1], "--", label="sigma / cos(phi)")
    ax.set(xlabel="tilt (deg)", ylabel="RMS error (deg)", title="Fig. 6: noise error vs angle (single axis)")
    ax.legend()
    _save(fig, out, "fig06_noise_vs_angle.png")

    d7 = f.fig7_noise_level()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(d7["sigma_mg"], d7["mean_abs_deg"], "o-")
    ax.set(xlabel="noise RMS (mg)", ylabel="mean |error| (deg)",
           title="Fig. 7: noise level and average error (30°)")
    _save(fig, out, "fig07_noise_level.png")

    d8 = f.fig8_offset()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k, lab in (("x", "50 mg on X"), ("y", "50 mg on Y"), ("both", "50 mg on both")):
        ax.plot(d8["deg"], d8[k], label=lab)
    ax.axhline(2.75, color="k", ls=":", label="note: ~2.75°")
    ax.axhline(-2.75, color="k", ls=":")
    ax.set(xlabel="tilt (deg)", ylabel="error (deg)", title="Fig. 8: tilt error due to bias (atan)")
    ax.legend(fontsize=8)
    _save(fig, out, "fig08_offset.png")

    d9 = f.fig9_total_bias()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(d9["bias_mg"], d9["max_deg"])
    ax.set(xlabel="total bias (mg)", ylabel="max error (deg)", title="Fig. 9: max error at 30° (atan)")
    _save(fig, out, "fig09_total_bias.png")

    d10 = f.fig10_offset_temperature()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(d10["temp_c"], d10["bias_mg"], label="offset (mg), 0.075 mg/°C")
    ax.plot(d10["temp_c"], d10["tilt_deg"] * 10, label="tilt error x10 (deg)")
    ax.axhline(6, color="k", ls=":"), ax.axhline(-6, color="k", ls=":")
    ax.set(xlabel="temperature (°C)", title="Fig. 10: offset vs temperature (±6 mg, ±0.34°)")
    ax.legend(fontsize=8)
    _save(fig, out, "fig10_offset_temperature.png")

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for s in (0.02, -0.02):
        d = f.single_axis_sensitivity(s)
        ax.plot(d["deg"], d["err"], label=f"{s:+.0%} (asin)")
    ax.set(xlabel="tilt (deg)", ylabel="error (deg)", title="Fig. 13: single axis, 2 % sensitivity error")
    ax.legend()
    _save(fig, out, "fig13_single_axis_sensitivity.png")

    d14 = f.fig14_two_axis_sensitivity()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(d14["deg"], d14["err"], label="+2 % on X, Y ideal (atan)")
    ax.axhline(0.6, color="k", ls=":", label="note: within 0.6°")
    ax.set(xlabel="tilt (deg)", ylabel="error (deg)", title="Fig. 14: 2-axis, 2 % sensitivity error")
    ax.legend()
    _save(fig, out, "fig14_two_axis_sensitivity.png")

    d15 = f.fig15_gyro_integration()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for run in d15["runs_deg"][:12]:
        ax.plot(d15["t_s"], run, lw=0.6, color="0.6")
    ax.plot(d15["t_s"], d15["std_deg"], "b", label="std over 48 runs")
    ax.plot(d15["t_s"], d15["predicted_deg"], "r--",
            label=f"density sqrt(0.8 t), {d15['density_dps'] * 1e3:g} mdps/√Hz")
    ax.set(xlabel="time (s)", ylabel="angle (deg)", title="Fig. 15: ISM330DHCX gyro white noise integrated")
    ax.legend(fontsize=8)
    _save(fig, out, "fig15_gyro_integration.png")
    print(f"eq. 13 at 50 Hz: {f.eq13_noise_ug():.2f} µg; Fig. 14 max {d14['max_abs']:.3f}°; "
          f"Fig. 15 std after 60 s {d15['std_deg'][-1]:.4f}° (predicted {d15['predicted_deg'][-1]:.4f}°)")
    assert math.isfinite(float(np.sum(d15["std_deg"])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
