"""Plain-text rendering of a `Budget` (the `gatewayd budget` default output)."""

from __future__ import annotations

from gatewayd.budget.model import Budget


def _deg(x: float | None) -> str:
    if x is None:
        return "NA"
    return f"{x:.3g}°" if x >= 1e-3 else f"{x:.2e}°"


def _fig(x: float | None, unit: str) -> str:
    return "NA" if x is None else f"{x:g} {unit}"


def render_text(b: Budget) -> str:
    c = b.conditions
    formula = "atan2(X, Y), 2 axes" if c.formula == "atan" else "asin(X), single axis"
    where = (f"at {c.angles_deg:g}°" if isinstance(c.angles_deg, float)
             else f"worst over {c.angles_deg[0]:g}..{c.angles_deg[1]:g}°")
    lines = [
        f"{b.sensor.name} error budget ({b.sensor.path}): tilt {formula}, {where}",
        f"ODR {c.odr_hz:g} Hz (BW {c.bandwidth_hz:g} Hz), full scale ±{c.full_scale_g:g} g "
        f"(LSB {c.lsb_g * 1e3:.3g} mg), average {c.average}, noise {c.noise_rms_g * 1e6:.3g} µg RMS, "
        f"temperature {c.temperature_range_c[0]:g}..{c.temperature_range_c[1]:g} °C "
        f"(worst {c.worst_temperature_c:g} °C), vibration {c.vibration_g_rms:g} g RMS",
        f"typical figures are 1 sigma; Monte Carlo: {c.samples} devices per row, seed {c.seed}",
        "",
    ]
    head = f"{'#':>2} {'source':<38} {'figure':>14} {'analytic':>10} {'MC':>10} {'at':>6}  removed by"
    lines += [head, "-" * len(head)]
    for i, r in enumerate(b.rows, 1):
        inf = " (inferred)" if r.inferred else ""
        at = "" if r.angle_deg is None else f"{r.angle_deg:g}°"
        mark = "" if r.agree in (None, True) else " *"
        lines.append(f"{i:>2} {r.label + inf:<38} {_fig(r.figure, r.unit):>14} {_deg(r.tilt_deg):>10} "
                     f"{_deg(r.mc_tilt_deg):>10}{mark:2}{at:>4}  {', '.join(r.removed_by) or '-'}")
    lines += ["", "combined (1-sigma contributions)   worst case: analytic / MC      RSS: analytic / MC"]
    for cal, e in b.combined.items():
        sel = "  <- --calibrated" if cal == b.settings.calibrated else ""
        name = "not calibrated" if cal == "none" else f"after {cal} calibration"
        lines.append(f"  {name:<32} {_deg(e['worst_case_deg']):>10} / {_deg(e['worst_case_mc_deg']):<10}"
                     f"    {_deg(e['rss_deg']):>8} / {_deg(e['rss_mc_deg']):<8}{sel}")
        if "unobservable" in e:
            lines.append(f"    ({e['unobservable']})")
    lines += ["", "methods (analytic | Monte Carlo):"]
    for i, r in enumerate(b.rows, 1):
        lines.append(f"{i:>2} {r.method}" + (f" | {r.mc_method}" if r.mc_method else ""))
        if r.max_tilt_deg is not None:
            lines.append(f"   at the datasheet maximum: {_deg(r.max_tilt_deg)}")
        if r.difference:
            lines.append(f"   * MC differs by more than 10 %: {r.difference}")
    for w in b.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines) + "\n"
