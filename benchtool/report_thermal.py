"""The report's bias-vs-temperature figure: per axis, the still blocks' mean gyro rate against the
temperature, the fitted bias(T) polynomial and its ±3σ band over the fitted range (never drawn
outside it), and the unit's saved thermal model if its profile has one."""

from __future__ import annotations

import numpy as np

from . import BenchtoolError
from .fit import thermal as fth

AXES = ("x", "y", "z")


def fit_for_report(batch, steps) -> tuple[fth.ThermalModel | None, str]:
    """(model, why not): the capture's own thermal fit, or the reason there is none. A session's
    fit takes its still steps only (:data:`benchtool.thermal.STILL_KINDS`), as replay's does, so
    the figure draws the model the profile gets (a track's still ends are not a warm-up's blocks)."""
    from .thermal import STILL_KINDS

    try:
        return fth.fit_batch(batch, steps=steps, kinds=STILL_KINDS if steps else None), ""
    except BenchtoolError as e:
        return None, str(e)
    except (np.linalg.LinAlgError, ValueError) as e:  # as replay's thermal.fit_own: the report still draws
        return None, f"the thermal fit failed: {type(e).__name__}: {e}"


def saved_model(profile: dict | None) -> fth.ThermalModel | None:
    sec = ((profile or {}).get("gyro") or {}).get("thermal")
    try:
        return fth.ThermalModel.from_section(sec, "gyro") if isinstance(sec, dict) else None
    except (KeyError, TypeError, ValueError):
        return None


def fig_bias_temperature(m: fth.ThermalModel, saved: fth.ThermalModel | None = None) -> bytes:
    from .report.figures import _figure, _layout, _png

    fig = _figure(7.4)
    axs = fig.subplots(3, 1, sharex=True)
    p = m.points
    T = np.linspace(m.t_min_c, m.t_max_c, 200)
    b, s = m.bias(T), m.sigma(T)
    for i, ax in enumerate(axs):
        if p is not None:
            ax.plot(p.temp_c, p.y[:, i], ".", color="#6a6a6a", ms=3.5, label="still block means")
        ax.fill_between(T, b[:, i] - 3 * s[:, i], b[:, i] + 3 * s[:, i], color="#9ec5f0", alpha=0.6, lw=0,
                        label="±3σ band")
        ax.plot(T, b[:, i], color="#1f4fa0", lw=1.6, label=f"fit (order {m.order})")
        if saved is not None:
            Ts = np.linspace(saved.t_min_c, saved.t_max_c, 100)
            # the saved model's shape at this capture's level (its own level is the profile's bias)
            off = float(np.median(m.bias(Ts)[:, i] - saved.bias(Ts)[:, i]))
            ax.plot(Ts, saved.bias(Ts)[:, i] + off, color="#b03a0c", lw=1.2, ls="--",
                    label=f"profile's model ({saved.t_min_c:.1f}..{saved.t_max_c:.1f} °C), shifted to this level")
        ax.set_ylabel(f"{AXES[i]} bias (°/s)")
        ax.axvline(m.reference_temp_c, color="#999999", lw=0.8, ls=":")
    axs[-1].set_xlabel(f"temperature (°C, reading + {m.lag_s:.0f} s × dT/dt)   [dotted: reference "
                       f"{m.reference_temp_c:.0f} °C]")
    axs[0].legend(loc="best", framealpha=0.95, fontsize=8)
    warn = "; ".join(m.warnings)
    _layout(fig, f"Gyro bias vs temperature: {m.t_min_c:.1f}..{m.t_max_c:.1f} °C, order {m.order} "
                 f"({m.order_reason})" + (f" — {warn}" if warn else ""), top_in=0.75, gap_in=0.3, n=3)
    return _png(fig)
