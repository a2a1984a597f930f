"""The evidence of an identification: the fits as JSON; measured and fitted responses, hysteresis slopes as figures."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from afm.identification.actuator import Identification


def write_report(result: Identification, folder: str | Path) -> list[Path]:
    """``evidence.json``, ``frequency_responses.png`` (Bode, measured and fitted, per record) and ``hysteresis.png``."""
    out = Path(folder)
    paths = [out / "evidence.json"]
    paths[0].write_text(json.dumps(result.evidence(), indent=1) + "\n")
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for d in result.dynamics:
        f = d.response.frequency_hz
        line = ax_m.loglog(f, np.abs(d.response.response_m_per_v) * 1e9, ".", ms=2, label=f"{d.stage} measured")[0]
        ax_m.loglog(f, np.abs(d.fitted_m_per_v) * 1e9, "-", color=line.get_color(), lw=1, label=f"{d.stage} fitted")
        ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(d.response.response_m_per_v))), ".", ms=2,
                      color=line.get_color())  # fmt: skip
        ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(d.fitted_m_per_v))), "-", color=line.get_color(), lw=1)
    ax_m.set_ylabel("|z/U| (nm/V)")
    ax_p.set_ylabel("phase (deg)")
    ax_p.set_xlabel("frequency (Hz)")
    ax_m.legend(fontsize=7)
    ax_m.set_title("Frequency responses: measured (dots, coherent bins) and fitted")
    fig.tight_layout()
    paths.append(out / "frequency_responses.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    if result.hysteresis:
        fig, ax = plt.subplots(figsize=(8, 4))
        for h in result.hysteresis:
            ax.plot(h.window_u_v, h.slopes_m_per_v * 1e9, ".", ms=3, label=h.stage)
        g = result.actuator.static_gain_m_per_v
        for v in (g.min, g.max):
            ax.axhline(v * 1e9, color="k", lw=0.8, ls="--")
        ax.set_xlabel("voltage (V)")
        ax.set_ylabel("local slope dz/dU (nm/V)")
        ax.set_title("Hysteresis: local slopes of the quasi-static sweeps; dashed: the static-gain range")
        ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(out / "hysteresis.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
