"""The IMU figures of an autopilot-log report: ``imu.png`` (the sample intervals, the
accelerometer and the gyro per axis with units, the vibration, armed time shaded and the modes
marked) and ``allan.png`` (the Allan deviation at rest against the filter's ``imu:`` settings).
Drawn on :class:`matplotlib.figure.Figure` objects with the Agg canvas.
"""

import os

import numpy as np

from companion.logs import imu_stats
from companion.logs.report import GAP_FACTOR
from companion.logs.report import figure as _figure

T_LABEL = "t, s from the log's start"
AXES = ("x forward", "y right", "z down")


def shade_modes(ax, log, end, label=False):
    """Armed time shaded, each mode change a thin line with its name (on the top axis only)."""
    for i, m in enumerate(log.modes):
        t1 = log.modes[i + 1].t if i + 1 < len(log.modes) else end
        if m.armed:
            ax.axvspan(m.t, t1, color="C3", alpha=0.08, lw=0)
        ax.axvline(m.t, color="gray", lw=0.4, alpha=0.6)
        if label:
            ax.annotate(m.mode, (m.t, 1.0), xycoords=("data", "axes fraction"), fontsize=6,
                        rotation=90, va="top", ha="right", color="gray")


def imu_figure(log, timing, st):
    imu = log.imu
    rows = 4 if st.get("vibration") is not None and len(st["vibration"][0]) else 3
    fig, axes = _figure(rows, f"{os.path.basename(log.path)}: IMU {imu.source} (body axes FRD); "
                              "armed time shaded", fast=True)
    end = float(imu.t[-1])
    ax_dt = axes[0]
    dt = np.diff(imu.t)
    ax_dt.semilogy(imu.t[1:], np.where(dt > 0, dt, np.nan) * 1e3, ".", ms=2)
    ax_dt.axhline(GAP_FACTOR * timing.median_s * 1e3, color="r", lw=0.8,
                  label=f"gap: > {GAP_FACTOR:g} x median ({timing.rate_hz:.1f} Hz)")
    ax_dt.set_ylabel("sample interval, ms", fontsize=8)
    ax_dt.legend(loc="upper right", fontsize=7)
    w, f = imu_stats.rates(imu)
    step = max(1, len(imu.t) // 20000)  # a figure needs no more points than pixels
    for k, name in enumerate(AXES):
        axes[1].plot(imu.t[::step], f[::step, k], lw=0.4, label=name)
        axes[2].plot(imu.t[::step], np.degrees(w[::step, k]), lw=0.4, label=name)
    axes[1].set_ylabel("specific force, m/s^2", fontsize=8)
    axes[2].set_ylabel("angular rate, deg/s", fontsize=8)
    if st.get("still") is not None:
        for ax in axes[1:3]:
            ax.axvspan(*st["still"], color="C2", alpha=0.1, lw=0, label="stationary (Allan)")
    if rows == 4:
        vt, vib = st["vibration"]
        for k, name in enumerate(AXES):
            axes[3].plot(vt, vib[:, k], lw=0.8, label=name)
        if np.nanmax(vib, initial=0) >= imu_stats.VIBRATION_ATTENTION / 3:
            axes[3].axhline(imu_stats.VIBRATION_ATTENTION, color="orange", lw=0.8, label="30 m/s^2")
        axes[3].set_ylim(0, None)
        axes[3].set_ylabel("vibration, m/s^2\n(spread in 1 s)", fontsize=8)
    for k, ax in enumerate(axes):
        shade_modes(ax, log, end, label=k == 0)
        if k:
            ax.legend(loc="upper right", fontsize=6, ncol=4)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel(T_LABEL)
    return fig


def allan_figure(log, st, settings):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 4.2))
    fig.subplots_adjust(left=0.09, right=0.98, top=0.9, bottom=0.13, wspace=0.3)
    ax_g, ax_a = fig.subplots(1, 2)
    a, b = st["still"]
    fig.suptitle(f"{os.path.basename(log.path)}: overlapping Allan deviation at rest, t = {a:.0f}-{b:.0f} s",
                 fontsize=10)
    g, acc = st["gyro_allan"], st["accel_allan"]
    for k, name in enumerate(AXES):
        ax_g.loglog(g.tau, g.adev[:, k] / imu_stats.DEG_H, ".-", ms=3, label=name)
        ax_a.loglog(acc.tau, acc.adev[:, k], ".-", ms=3, label=name)
    tau = g.tau
    ax_g.loglog(tau, settings["gyro_noise_dph_rthz"] / np.sqrt(tau), "k--", lw=0.8,
                label=f"imu.gyro_noise_dph_rthz {settings['gyro_noise_dph_rthz']:g}")
    ax_g.axhline(settings["gyro_bias_dph"], color="C3", ls=":", lw=0.8,
                 label=f"imu.gyro_bias_dph {settings['gyro_bias_dph']:g}")
    ax_a.loglog(tau, settings["accel_noise_mps2_rthz"] / np.sqrt(tau), "k--", lw=0.8,
                label=f"imu.accel_noise_mps2_rthz {settings['accel_noise_mps2_rthz']:g}")
    ax_a.axhline(settings["accel_bias_mps2"], color="C3", ls=":", lw=0.8,
                 label=f"imu.accel_bias_mps2 {settings['accel_bias_mps2']:g}")
    ax_g.set_ylabel("Allan deviation, deg/h")
    ax_a.set_ylabel("Allan deviation, m/s^2")
    for ax in (ax_g, ax_a):
        ax.set_xlabel("cluster time tau, s")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    return fig
