"""The project's one figure of episode voltages: each agent's GFM-bus phase voltages with the +-band."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxmg import outputs
from jaxmg.env.environment import GFM_SLOT, EnvParams, MicrogridEnv
from jaxmg.env.rollout import Trajectory


def gfm_bus_voltages(
    env: MicrogridEnv,
    params: EnvParams,
    series: list[tuple[str, Trajectory, str]],
    attack_s: float,
    bus_labels: list[str],
    path: Path,
    title: str | None = None,
) -> None:
    """One panel per agent: phases A, B, C of its GFM bus for each ``(label, trajectory, line style)``,
    starting from the pre-attack steady state, with the band around each phase and the attack instant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steady = np.asarray(params.v_steady)
    band = float(params.band)
    time = np.arange(env.config.episode_steps + 1) * env.config.control_interval_s
    fig, axes = plt.subplots(env.n_agents, 1, figsize=(8, 2.6 * env.n_agents), sharex=True)
    axes = np.atleast_1d(axes)
    for a, ax in enumerate(axes):
        for label, trajectory, style in series:
            voltage = np.concatenate([steady[None], np.asarray(trajectory.voltage)])[:, a, GFM_SLOT]
            for p, phase in enumerate("ABC"):
                name = f"phase {phase}" if len(series) == 1 else f"{phase}, {label}"
                ax.plot(time, voltage[:, p], style, color=f"C{p}", label=name)
        for p in range(3):
            for factor in (1 - band, 1 + band):
                ax.axhline(steady[a, GFM_SLOT, p] * factor, color=f"C{p}", linestyle="--", linewidth=0.7)
        ax.axvline(attack_s, color="k", linestyle=":", linewidth=1, label="attack")
        ax.set_ylabel(f"{bus_labels[a]}\n|V| [pu]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", ncol=2 if len(series) > 1 else 4, fontsize=7)
    if title:
        axes[0].set_title(title, fontsize=9)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    outputs.save_figure(fig, path)
    plt.close(fig)


__all__ = ["gfm_bus_voltages"]


def plot_histogram(controlled: np.ndarray, uncontrolled: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = np.linspace(min(controlled.min(), uncontrolled.min()), 0.0, 40).tolist()  # hist declares a Sequence
    ax.hist(uncontrolled, bins=bins, alpha=0.6, label="no controller")
    ax.hist(controlled, bins=bins, alpha=0.6, label="trained agents")
    ax.set_title("Episode rewards on the test attacks", fontsize=10)
    ax.set_xlabel("episode reward (sum over agents)")
    ax.set_ylabel("test cases")
    ax.legend()
    fig.tight_layout()
    outputs.save_figure(fig, path)
    plt.close(fig)
