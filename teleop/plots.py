"""x-direction profiles of a run, like the paper's Figs. 2–5, as PNGs in the run folder.

- `profile_arbitration.png`: X_ref, master fused X_mc, co-pilot X_cpf and the final command X_sc.
- `profile_restoration.png`: X_mc at the master, the delayed X_d and the restored X_mf at the slave.
- `weight.png`: the applied co-pilot weight (the x entry of W_m).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.assembly import task_path
from common.metrics import positions
from common.scenario import scenario_from_dict
from common.signals import read_signals
from common.viz_style import SCALAR_STYLES, command_style


def plot_run(run_dir: str | Path) -> list[Path]:
    """Write the three PNGs into `run_dir`; return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run_dir)
    st = read_signals(run)
    slave, master = st["slave"], st["master"]
    s = scenario_from_dict(slave.meta["scenario"])
    t0 = int(slave.meta["t0_ns"])

    def series(station, name: str) -> tuple[np.ndarray, np.ndarray] | None:
        if name not in station.signals:
            return None
        t, v = station.get(name)
        return (t - t0) * 1e-9, positions(v)[:, 0]

    task = task_path(s)
    tt = np.linspace(0.0, s.duration_s, 2000)
    tag = f"{s.name}: restoration {s.restoration.mode}, arbitration {s.arbitration.mode}"
    out = []

    def figure(name: str, curves: list[tuple[str, tuple | None, dict]], ylabel: str) -> None:
        fig, ax = plt.subplots(figsize=(8, 3.6))
        for label, data, style in curves:
            if data is not None:
                ax.plot(data[0], data[1], label=label, **style)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(tag, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
        fig.tight_layout()
        path = run / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(path)

    ref = (tt, task.position_m(tt)[:, 0])

    def color(name: str) -> str:  # the Rerun viewer's colour of that command (common.viz_style)
        return command_style(name).color

    figure(
        "profile_arbitration.png",
        [
            ("X_ref", ref, {"color": color("target"), "ls": "--", "lw": 1}),
            ("master X_mc", series(master, "master_fused"), {"color": color("master_fused"), "lw": 1}),
            ("co-pilot X_cpf", series(slave, "copilot_received"), {"color": color("copilot"), "lw": 1}),
            ("final X_sc", series(slave, "final"), {"color": color("final"), "lw": 1.6}),
        ],
        "x (m)",
    )
    figure(
        "profile_restoration.png",
        [
            ("master X_mc", series(master, "master_fused"), {"color": color("master_fused"), "lw": 1}),
            ("delayed X_d", series(slave, "delayed"), {"color": color("delayed"), "lw": 1}),
            ("restored X_mf", series(slave, "restored"), {"color": color("restored"), "lw": 1.4}),
        ],
        "x (m)",
    )
    t, w = slave.get("weight")
    style = {"color": SCALAR_STYLES["weights/copilot/x"].color, "lw": 1.4}
    figure("weight.png", [("co-pilot weight W_m (x)", ((t - t0) * 1e-9, w[:, 0]), style)], "weight")
    return out
